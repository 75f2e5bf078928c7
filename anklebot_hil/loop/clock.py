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

    A cycle later than ``resync_periods`` periods (a host stall) re-anchors the schedule instead of
    bursting to catch up; the skipped deadlines are counted, not hidden.
    """

    realtime = True

    def __init__(self, ts: float, spin_s: float = 150e-6, resync_periods: int = 20) -> None:
        self.ts = ts
        self.spin_s = spin_s
        self.resync = resync_periods * ts
        self.t0 = time.perf_counter()
        self.k = 0
        self.skipped = 0

    def start(self) -> None:
        self.t0 = time.perf_counter()
        self.k = 0

    def now(self) -> float:
        return time.perf_counter() - self.t0

    def wait_next(self) -> tuple[float, float]:
        deadline = self.t0 + self.k * self.ts
        now = time.perf_counter()
        remaining = deadline - now
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.perf_counter() < deadline:
            time.sleep(0)
        now = time.perf_counter()
        late = now - deadline
        if late > self.resync:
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
