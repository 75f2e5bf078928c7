"""Per-phase cost of ``Daemon.cycle``, lockstep against realtime (issue #11: where the realtime
cycle's extra time goes).

    .venv/bin/python benchmarks/cycle_phases.py [--seconds 8] [--pairs 2] [--rt-priority 10]

Wraps the cycle's phase methods (``_receive``, ``_sense``, ``_schedule``, ``_supervise``,
``_transmit``; ``sim rx`` / ``sim tx``: the sim bus's share of the first and the last, where the
sim channel is a bus, as the realtime arrangement's was before its sim link) in timers, so it needs
the pure-Python tree (a compiled ``Daemon`` cannot be wrapped: it says so and stops). Then runs
Experiment 1 in lockstep (in-process emulator, zero-copy bus) and realtime (the emulator process on a
shared-memory bus and sim link, the ``demo --realtime`` arrangement), taking turns, and prints each
phase's mean µs per cycle beside the records' compute p50. The timers add a little to every phase,
the same in both. Not a test.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout

import numpy as np  # noqa: E402

from anklebot_hil.app.session import run_emulated  # noqa: E402
from anklebot_hil.core.record import COL  # noqa: E402
from anklebot_hil.device.dbc_hardware import DbcHardware  # noqa: E402
from anklebot_hil.device.profile import load_profile  # noqa: E402
from anklebot_hil.loop import daemon as daemon_module  # noqa: E402

PHASES = ("_receive", "_sense", "_schedule", "_supervise", "_transmit")


def wrap_phases(acc: dict[str, float]) -> None:
    """Replace each phase method of ``Daemon`` by a timed call that adds its seconds to ``acc``."""
    from anklebot_hil.hot_path import hot_path_build

    compiled = hot_path_build().compiled
    if {"anklebot_hil.loop.daemon", "anklebot_hil.device.dbc_hardware"} & set(compiled):  # bypass wrappers
        raise SystemExit("cycle_phases.py: Daemon is compiled here; run it on the pure-Python tree")
    cls = daemon_module.Daemon
    pc = time.perf_counter
    for name in PHASES:
        f = getattr(cls, name)

        def timed(self: Any, *a: Any, _f: Callable[..., Any] = f, _n: str = name, **k: Any) -> Any:
            t0 = pc()
            r = _f(self, *a, **k)
            acc[_n] += pc() - t0
            return r

        setattr(cls, name, timed)

    # the sim channel's share of the two transport phases when it is a bus (the dbc hardware's; lockstep
    # calls the firmware object, the emulator process its sim link, inside _receive / _transmit instead)
    def on_sim_bus(f: Callable[..., Any], key: str) -> Callable[..., Any]:
        def timed(self: Any, bus: Any, *a: Any) -> Any:
            if bus is not self.sim_bus:
                return f(self, bus, *a)
            t0 = pc()
            r = f(self, bus, *a)
            acc[key] += pc() - t0
            return r

        return timed

    hw: Any = DbcHardware
    hw._drain = on_sim_bus(hw._drain, "sim rx")
    hw._send = on_sim_bus(hw._send, "sim tx")


def one_run(acc: dict[str, float], realtime: bool, seconds: float, rt: int | None) -> dict[str, float]:
    """One session; each phase's mean µs per cycle and the records' compute p50."""
    for k in acc:
        acc[k] = 0.0
    how: dict[str, Any] = {"realtime": realtime}
    if realtime:
        how.update(emulator="process", rt_priority=rt)
    res = run_emulated(load_profile(), experiment=1, duration_s=seconds, keep_records=True, **how)
    n = len(res.records)
    out = {k: v / n * 1e6 for k, v in acc.items()}
    out["compute p50"] = float(np.median(res.records[:, COL["compute_s"]])) * 1e6
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--rt-priority", type=int, default=None, help="SCHED_FIFO priority of the realtime loop")
    a = ap.parse_args()
    acc = dict.fromkeys((*PHASES, "sim rx", "sim tx"), 0.0)
    wrap_phases(acc)
    cols = ("compute p50", *PHASES, "sim rx", "sim tx")
    print(f"{'run':<9}" + "".join(f"{c:>13}" for c in cols) + "   (µs per cycle)")
    for _ in range(a.pairs):
        for realtime in (False, True):
            r = one_run(acc, realtime, a.seconds, a.rt_priority)
            print(
                f"{'realtime' if realtime else 'lockstep':<9}" + "".join(f"{r[c]:>13.1f}" for c in cols),
                flush=True,
            )


if __name__ == "__main__":
    main()
