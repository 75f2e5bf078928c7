"""Realtime loop timing: the daemon's lateness next to an empty loop's, measured in the same run.

    python benchmarks/loop_timing.py [--seconds 10] [--rate 2000]

Three loops on the same RealtimeClock (absolute deadlines, sleep then spin):
  empty      - no work at all: what the host (VM stalls, scheduler) does to any Python loop;
  daemon+fw  - `anklebot-hil demo --realtime`: the daemon on this thread, the emulator in its own
               thread with its own deadlines, both sharing the GIL (python-can `virtual` bus);
  daemon|fw  - the same daemon with the emulator ticked inline before each cycle (no GIL sharing),
               which isolates the cost of hosting the emulator in a second thread.
Prints lateness p50/p99/p99.9/max, overruns and stalls for each. Not a test: figures to compare.
The emulator in its own process (the ``demo --realtime`` default since issue #11) is compared with
these in ``benchmarks/realtime_demo.py``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from anklebot_hil.app.session import run_emulated, virtual_buses  # noqa: E402
from anklebot_hil.core.timing import LoopTiming  # noqa: E402
from anklebot_hil.device.profile import load_profile  # noqa: E402
from anklebot_hil.loop.clock import RealtimeClock  # noqa: E402
from anklebot_hil.loop.daemon import Daemon  # noqa: E402
from firmware_sim.firmware import Firmware  # noqa: E402


def empty_loop(seconds: float, rate: float) -> dict:
    ts = 1.0 / rate
    clock = RealtimeClock(ts)
    timing = LoopTiming(ts)
    clock.start()
    for _ in range(int(seconds * rate)):
        _, late = clock.wait_next()
        timing.add(ts, late, 0.0)
    timing.skipped_deadlines = clock.skipped
    return timing.summary()


def daemon_threaded(seconds: float, rate: float) -> dict:
    res = run_emulated(
        load_profile(), experiment=1, duration_s=seconds, rate_hz=rate, realtime=True, emulator="thread"
    )
    return res.summary["timing"]


def daemon_inline(seconds: float, rate: float) -> dict:
    prof = load_profile()
    d_bus, f_bus, _, _, _ = virtual_buses()
    try:
        fw = Firmware(prof, 1, f_bus, rate_hz=rate)
        daemon = Daemon(prof, d_bus, rate_hz=rate, duration_s=seconds, sim_link=fw, realtime=True)
        clock = RealtimeClock(daemon.ts)
        clock.start()
        for _ in range(int(seconds * rate)):
            t, late = clock.wait_next()
            fw.tick()
            daemon.cycle(t, late)
        daemon.timing.skipped_deadlines = clock.skipped
        return daemon.timing.summary()
    finally:
        d_bus.shutdown()
        f_bus.shutdown()


def row(name: str, s: dict) -> str:
    lt, cp = s["lateness"], s["compute"]
    return (
        f"{name:<11} {lt['p50_us']:>8.0f} {lt['p99_us']:>8.0f} {lt['p99_9_us']:>9.0f} {lt['max_us']:>10.0f} "
        f"{cp['p50_us']:>8.0f} {cp['p99_us']:>8.0f} {s['overruns']:>8d} {s['stalls_over_10_periods']:>7d}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=2000.0)
    a = ap.parse_args()
    print(f"{a.seconds:g} s per loop at {a.rate:g} Hz, {time.strftime('%Y-%m-%d %H:%M:%S')}")
    results = {
        "empty": empty_loop(a.seconds, a.rate),
        "daemon+fw": daemon_threaded(a.seconds, a.rate),
        "daemon|fw": daemon_inline(a.seconds, a.rate),
    }
    print(
        f"{'loop':<11} {'late p50':>8} {'p99':>8} {'p99.9':>9} {'max (us)':>10} "
        f"{'cpu p50':>8} {'p99':>8} {'overruns':>8} {'stalls':>7}"
    )
    for name, s in results.items():
        print(row(name, s))
    base = results["empty"]["lateness"]["p99_us"] or 1.0
    for name in ("daemon+fw", "daemon|fw"):
        print(f"{name}: lateness p99 = {results[name]['lateness']['p99_us'] / base:.2f} x the empty loop's")


if __name__ == "__main__":
    main()
