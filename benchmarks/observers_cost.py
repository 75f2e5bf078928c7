"""Per-cycle cost of every default observer (the paper's six, the SAKF): fast path vs filterpy per step.

Prints medians and p99 in microseconds, measured in the same run on the same inputs, for the sine
(n_d = 1) and gait (n_d = 3) disturbance models. A script that prints figures, not a timed test::

    .venv/bin/python benchmarks/observers_cost.py [--cycles 20000]
"""

from __future__ import annotations

import argparse
import gc
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from loopunit import loop_unit  # noqa: E402

from anklebot_hil.device.profile import DEFAULT_PROFILE, Mode, load_profile  # noqa: E402
from anklebot_hil.observers import ObserverParams, default_observers  # noqa: E402

TS = 5e-4
CASES = {
    "sine (n_d=1)": (2.0 * math.pi * 0.25,),
    "gait (n_d=3)": tuple(2.0 * math.pi * f for f in (0.000027, 0.25, 0.5001)),
}


def _inputs(n: int) -> list[tuple[float, float, float]]:
    rng = np.random.default_rng(0)
    t = np.arange(n) * TS
    w = 2.0 * math.pi * 0.25
    th = 0.17 * np.sin(w * t) + rng.normal(0, 1e-4, n)
    dth = 0.17 * w * np.cos(w * t) + rng.normal(0, 2e-3, n)
    tr = 5.0 * np.sin(w * t + 0.3) + rng.normal(0, 0.03, n)
    return [(float(a), float(b), float(c)) for a, b, c in zip(th, dth, tr, strict=True)]


def _time(observers, samples) -> tuple[np.ndarray, np.ndarray]:
    """Per-observer and whole-set (all per cycle) times in microseconds."""
    n = len(samples)
    per = np.empty((len(observers), n))
    total = np.empty(n)
    ups = [o.update for o in observers]
    clock = time.perf_counter_ns
    gc.disable()
    try:
        for k, (a, b, c) in enumerate(samples):
            t_start = clock()
            for j, up in enumerate(ups):
                t0 = clock()
                up(a, b, c)
                per[j, k] = clock() - t0
            total[k] = clock() - t_start
    finally:
        gc.enable()
    return per / 1e3, total / 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=20000)
    args = ap.parse_args()
    profile = load_profile(DEFAULT_PROFILE)
    samples = _inputs(args.cycles)
    print(f"{args.cycles} cycles, ts = {TS * 1e3:g} ms; microseconds per call: median / p99")
    for label, omegas in CASES.items():
        fast = default_observers(profile, 1, Mode.PASSIVE, omegas, TS, ObserverParams(fast_path=True))
        full = default_observers(profile, 1, Mode.PASSIVE, omegas, TS, ObserverParams(fast_path=False))
        _time(fast, samples[:2000])  # warm-up
        _time(full, samples[:2000])
        pf, tf = _time(fast, samples)
        pn, tn = _time(full, samples)
        print(f"\n{label}")
        print(f"  {'observer':<16}{'fast path':>20}{'filterpy per step':>22}")
        for j, o in enumerate(fast):
            a = f"{np.median(pf[j]):7.2f} / {np.percentile(pf[j], 99):7.2f}"
            b = f"{np.median(pn[j]):7.2f} / {np.percentile(pn[j], 99):7.2f}"
            print(f"  {o.column:<16}{a:>20}{b:>22}")
        a = f"{np.median(tf):7.2f} / {np.percentile(tf, 99):7.2f}"
        b = f"{np.median(tn):7.2f} / {np.percentile(tn, 99):7.2f}"
        print(f"  {f'all {len(fast)} / cycle':<16}{a:>20}{b:>22}")
        share = np.median(tf) / (TS * 1e4)
        print(f"  budget per cycle at 2 kHz: {TS * 1e6:.0f} us; the fast path set uses {share:.2f} %")
    print(f"\nloop unit (10^6 x s += i) measured after the run: {loop_unit():.3f} s")
    print("(GMO and SAKF have no filterpy variant: both columns run the same code.)")


if __name__ == "__main__":
    main()
