"""What idling between cycles costs the next cycle: the same lockstep cycle, the loop thread idle S us first.

    python benchmarks/idle_cost.py [--idle-us 100,200,350] [--seconds 5] [--rounds 2] [--cpu 1]

A realtime cycle is the lockstep cycle plus transport, run after the loop thread slept to its deadline
(~350 us of a 500 us period). This runs the lockstep session (Experiment 1, emulator inline on the
in-process bus, no log: no transport of the realtime kind) with a clock that idles ``S`` us before
each cycle, for each ``S`` in turn, ``--rounds`` times, and prints the daemon's compute p50/p99.
Each ``S`` is idled by sleeping (``time.sleep``: the CPU halts, on a VM the vCPU exits to the host)
and then, back to back, by spinning on the clock (the CPU stays busy), with their ratio: if a sleep
makes the next cycle slower and a spin of the same length does not, the cost is the idle CPU's (lost
caches, branch predictors, the host's core), not the passing time. Also in loop units
(1 lu = a 10^6-iteration ``s += i`` loop timed in this run). Not a test: docs/hot-path.md, "Measured".
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from loopunit import loop_unit  # noqa: E402
from realtime_demo import us_list  # noqa: E402

from anklebot_hil.app.session import make_bus_pair  # noqa: E402
from anklebot_hil.device.profile import load_profile  # noqa: E402
from anklebot_hil.loop.clock import LockstepClock  # noqa: E402
from anklebot_hil.loop.daemon import Daemon  # noqa: E402
from anklebot_hil.loop.driver import drive  # noqa: E402
from firmware_sim.firmware import Firmware  # noqa: E402


class IdleClock:
    """Lockstep time; the wall-clock idle of ``idle_s`` before each cycle, slept or spun."""

    realtime = False

    def __init__(self, ts: float, idle_s: float, spin: bool) -> None:
        self.lockstep = LockstepClock(ts)
        self.idle_s = idle_s
        self.spin = spin

    def wait_next(self) -> tuple[float, float]:
        if self.idle_s > 0:
            if self.spin:
                end = time.perf_counter() + self.idle_s
                while time.perf_counter() < end:
                    pass
            else:
                time.sleep(self.idle_s)
        return self.lockstep.wait_next()


def session(idle_s: float, spin: bool, seconds: float) -> dict:
    """One lockstep session on the idling clock: the daemon's compute figures (us)."""
    d_bus, f_bus, d_sim, f_sim, _ = make_bus_pair("inproc")
    prof = load_profile()
    fw = Firmware(prof, 1, f_bus, seed=0)
    daemon = Daemon(prof, d_bus, experiment=1, user=1, duration_s=seconds, sim_link=fw)
    try:
        clock = IdleClock(daemon.ts, idle_s, spin)
        drive(daemon, clock, n_cycles=int(seconds * daemon.rate_hz), tick=fw.tick)
        return daemon.timing.summary()["compute"]
    finally:
        daemon.close()
        for bus in (d_bus, f_bus, d_sim, f_sim):
            bus.shutdown()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--idle-us", type=us_list, default="100,200,350", help="idle before each cycle (us), comma-separated"
    )
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per session")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--cpu", type=int, default=None, help="pin this process to one CPU")
    a = ap.parse_args()
    if a.cpu is not None:
        os.sched_setaffinity(0, {a.cpu})
    lu = loop_unit()
    print(f"{a.seconds:g} s lockstep sessions, Experiment 1, no log; loop unit {lu:.3f} s")
    print("compute p50 (p99) in us; each idle slept, then spun, back to back; lu = loop units")
    cols = ("round", 5), ("idle", 6), ("slept", 13), ("spun", 13), ("slept/spun", 11), ("slept ulu", 10)
    print(" ".join(f"{name:>{w}}" for name, w in cols) + f" {'spun ulu':>9}")
    session(0.0, False, 0.5)  # warm-up: imports, the observers' first builds
    for r in range(1, a.rounds + 1):
        for us in [0.0, *a.idle_us]:
            slept = session(us * 1e-6, False, a.seconds)
            spun = session(us * 1e-6, True, a.seconds) if us else slept
            cells = [f"{c['p50_us']:.0f} ({c['p99_us']:.0f})" for c in (slept, spun)]
            ulu = [c["p50_us"] / lu for c in (slept, spun)]  # us / s = micro-lu
            ratio = slept["p50_us"] / spun["p50_us"]
            row = f"{r:>5} {us:>4.0f}us {cells[0]:>13} {cells[1]:>13} {ratio:>10.2f}x"
            print(row + f" {ulu[0]:>10.0f} {ulu[1]:>9.0f}", flush=True)
    print(f"loop unit at the end {loop_unit():.3f} s")


if __name__ == "__main__":
    main()
