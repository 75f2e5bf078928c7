"""The loop's clocks: realtime (absolute deadlines, sleep then spin), lockstep (simulated) and
firmware (a cycle per tick of the firmware, started by its last sensor frame on the bus)."""

from __future__ import annotations

import time
from collections.abc import Callable


class LockstepClock:
    """Simulated time: cycle k happens at exactly k * ts; never late."""

    realtime = False

    def __init__(self, ts: float) -> None:
        self.ts = ts
        self.k = 0

    def wait_next(self) -> tuple[float, float]:
        """(time of this cycle, lateness)."""
        t = self.k * self.ts
        self.k += 1
        return t, 0.0

    def now(self) -> float:
        return (self.k - 1) * self.ts if self.k else 0.0


class RealtimeClock:
    """Absolute deadlines t0 + k ts: sleep until shortly before, then spin (yielding the GIL).

    A cycle that starts more than ``resync_periods`` periods after its deadline (a host stall)
    re-anchors the schedule: the deadlines that already passed are skipped and counted
    (``skipped``), and the next cycle waits for the next deadline still ahead. The default, one
    period, never runs cycles back to back to catch up. A catch-up burst re-runs the controller on
    the one sample the stall left behind and sends a command per cycle within microseconds. Worse, it
    ages the sensor slots by a cycle each time although no time passed: after a 7 ms stall, 14 cycles
    in 0.3 ms (a 20 us cycle) count as 14 periods without a frame, and ``*_MISSING`` (10 cycles)
    stops the session. Slower cycles (300 us) drain a 9 ms backlog in 45 late cycles in a row:
    ``OVERRUN_STREAK`` (40). ``tests/loop/test_clock_stall.py`` shows both in simulated time. The
    firmware clock also drops missed ticks (:class:`FirmwareClock`).

    ``now`` and ``sleep`` (defaults ``time.perf_counter``, ``time.sleep``) are the time source, for
    tests that run the loop in simulated time.
    """

    realtime = True

    def __init__(
        self,
        ts: float,
        spin_s: float = 150e-6,
        resync_periods: float = 1.0,
        now: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.ts = ts
        self.spin_s = spin_s
        self.resync = resync_periods * ts
        self._clock = now
        self._sleep = sleep
        self.t0 = now()
        self.k = 0
        self.skipped = 0

    def start(self) -> None:
        self.t0 = self._clock()
        self.k = 0

    def now(self) -> float:
        return self._clock() - self.t0

    def wait_next(self) -> tuple[float, float]:
        clock, sleep = self._clock, self._sleep
        deadline = self.t0 + self.k * self.ts
        remaining = deadline - clock()
        if remaining > self.spin_s:
            sleep(remaining - self.spin_s)
        while clock() < deadline:
            sleep(0)
        now = clock()
        late = now - deadline
        if late > self.resync:  # skip the deadlines that passed: the next one is ahead of now
            missed = int(late / self.ts)
            self.skipped += missed
            self.k += missed
        self.k += 1
        return now - self.t0, late


class FirmwareClock:
    """The firmware is the time master: cycle k starts when its k-th sync frame is on the bus.

    ``wait(timeout_s)`` returns True when the frame arrived (see
    :class:`~anklebot_hil.device.frame_sync.FrameSync`); after ``timeout_s`` the cycle runs anyway
    (with stale inputs, which the supervisor flags) and the timeout is counted. Cycle time is
    ``k * ts``: device time, whatever the host's speed, so there are no deadlines to overrun. For a
    host too slow or too loaded to hold a wall-clock rate (e.g. CI's emulated SocketCAN guest,
    with ``python -m firmware_sim --paced``) and for firmware that streams on its own crystal.
    """

    realtime = False

    def __init__(self, ts: float, wait: Callable[[float], bool], timeout_s: float = 0.1) -> None:
        self.ts = ts
        self.wait = wait
        self.timeout_s = timeout_s
        self.k = 0
        self.timeouts = 0

    def wait_next(self) -> tuple[float, float]:
        if not self.wait(self.timeout_s):
            self.timeouts += 1
        t = self.k * self.ts
        self.k += 1
        return t, 0.0

    def now(self) -> float:
        return (self.k - 1) * self.ts if self.k else 0.0
