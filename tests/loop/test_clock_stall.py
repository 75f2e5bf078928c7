"""A host stall of the realtime loop, in simulated time: the clock skips the deadlines it missed.

The daemon runs on :class:`~anklebot_hil.loop.clock.RealtimeClock` with a simulated time source; the
emulator ticks once per period of that time whatever the daemon does (its own process, or the
robot's firmware, on the lab PC). At cycle ``K_STALL`` the daemon's thread stops for a few ms (a
host stall that an empty loop also shows). The emulator's frames kept coming: nothing is missing.

With the clock's old catch-up policy (``resync_periods=20``: run the missed cycles back to back) the
loop latches stops by itself: a fast cycle (20 us) ages every sensor slot by one per burst cycle,
with no time passing, and ``*_MISSING`` latches; a slow one (300 us) runs 40+ late cycles in a row
and ``OVERRUN_STREAK`` latches. The default clock skips the missed deadlines (counted) and runs the
next cycle at the next deadline: nothing latched. No wall-clock assertion: every time is simulated.
"""

from __future__ import annotations

import numpy as np
import pytest

from anklebot_hil.app.session import make_bus_pair
from anklebot_hil.device.profile import load_profile
from anklebot_hil.loop.clock import RealtimeClock
from anklebot_hil.loop.daemon import Daemon
from anklebot_hil.loop.driver import drive
from anklebot_hil.safety import flags as F
from firmware_sim.firmware import Firmware

PROFILE = load_profile()
TS = 5e-4
K_STALL = 400  # the stall comes after this cycle (0.2 s: the experiment is running)
N_CYCLES = 800
#: ends 10 us after an emulator tick (at (j + 1/4) ts): the burst that follows has 490 us without a
#: frame, and 11 cycles of 20 us without one are enough (missing_after_cycles = 10). About half of
#: all phases do it: any with the next tick more than 220 us after the stall.
FAST_STALL_S = 14.25 * TS - 20e-6 + 10e-6
STOPS = ("ENC_MISSING", "CUR_MISSING", "LC_MISSING", "OVERRUN_STREAK")


class SimHost:
    """Simulated time; the emulator ticks at (j + 1/4) ts, a quarter period before the daemon's deadline."""

    def __init__(self, fw: Firmware) -> None:
        self.fw = fw
        self.t = 0.0
        self.j = 0  # the next emulator tick
        fw.tick()  # the first samples are on the bus before the loop starts (the handshake)

    def advance(self, dt: float) -> None:
        end = self.t + dt
        while (self.j + 0.25) * TS <= end:
            self.t = (self.j + 0.25) * TS
            self.fw.tick()
            self.j += 1
        self.t = end

    def now(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.advance(max(dt, 1e-6))  # sleep(0) in the clock's spin: a microsecond passes


def run_stalled(
    stall_s: float, cycle_s: float, resync_periods: float | None
) -> tuple[Daemon, np.ndarray, np.ndarray, int]:
    """Daemon + emulator on in-process buses; each cycle takes ``cycle_s`` of simulated time.

    Returns ``(daemon, lateness per cycle, latched flags after each cycle, skipped deadlines)``."""
    d_bus, f_bus, d_sim, f_sim, _ = make_bus_pair("inproc")
    fw = Firmware(PROFILE, 1, f_bus, seed=0)
    host = SimHost(fw)
    daemon = Daemon(PROFILE, d_bus, sim_link=fw, realtime=True, experiment=1, user=1, duration_s=1.0)
    kw = {} if resync_periods is None else {"resync_periods": resync_periods}
    clock = RealtimeClock(daemon.ts, now=host.now, sleep=host.sleep, **kw)
    clock.start()
    latched: list[int] = []
    lates: list[float] = []

    class Noting:  # the loop's Clock protocol, noting each cycle's lateness
        def wait_next(self) -> tuple[float, float]:
            t, late = clock.wait_next()
            lates.append(late)
            return t, late

    def after(k: int) -> bool:
        latched.append(int(daemon.supervisor.latched))
        host.advance(cycle_s + (stall_s if k == K_STALL else 0.0))
        return False

    try:
        assert daemon.wait_for_firmware(1.0)
        drive(daemon, Noting(), n_cycles=N_CYCLES, after_cycle=after)
    finally:
        daemon.close()
        for b in (d_bus, f_bus, d_sim, f_sim):
            b.shutdown()
    return daemon, np.array(lates), np.array(latched, dtype=np.int64), clock.skipped


def latched_names(daemon: Daemon) -> set[str]:
    return set(daemon.supervisor.flag_names(daemon.supervisor.latched)) & set(STOPS)


#: (stall, simulated time per cycle, what the old catch-up policy latched)
STALLS = pytest.mark.parametrize(
    ("stall_s", "cycle_s", "old_latch"),
    [(FAST_STALL_S, 20e-6, "ENC_MISSING"), (9e-3, 300e-6, "OVERRUN_STREAK")],
    ids=["fast-cycle-7ms", "slow-cycle-9ms"],
)


@STALLS
def test_a_host_stall_latches_nothing_and_its_deadlines_are_skipped(
    stall_s: float, cycle_s: float, old_latch: str
) -> None:
    daemon, late, _, skipped = run_stalled(stall_s, cycle_s, None)
    assert latched_names(daemon) == set(), daemon.supervisor.flag_names(daemon.supervisor.latched)
    assert daemon.running and not daemon.finished
    # the cycle after the stall starts that late; the deadlines it spans are skipped, not run
    assert late[K_STALL] == pytest.approx(stall_s + cycle_s - TS, abs=TS / 2)  # from the next deadline
    assert skipped == int(late[K_STALL] / TS) > 10
    assert late[K_STALL + 1 :].max() < TS  # the next cycle is on time: no burst
    # the stall itself is reported: one cycle later than 10 periods
    assert daemon.timing.stalls == 1


@STALLS
def test_the_old_catch_up_policy_latched_a_stop_on_the_same_stall(
    stall_s: float, cycle_s: float, old_latch: str
) -> None:
    daemon, late, latched, skipped = run_stalled(stall_s, cycle_s, 20)
    assert skipped == 0  # below 20 periods it ran every missed cycle
    assert (late[K_STALL : K_STALL + 10] > TS).all()  # back to back, each still a period late
    assert old_latch in latched_names(daemon)
    k_latch = int(np.argmax(latched & F.MASK[old_latch] != 0))
    assert K_STALL < k_latch < K_STALL + 60  # in the burst right after the stall
