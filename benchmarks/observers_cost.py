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

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.profile import DEFAULT_PROFILE, load_profile  # noqa: E402
from anklebot_hil.observers import ObserverParams, default_observers  # noqa: E402

TS = 5e-4
CASES = {  # label: (trajectory frequencies, mode); the SAKF fits friction under passive models and
    # follows the reference under cooperative ones, so both are timed
    "sine (n_d=1), passive": ((2.0 * math.pi * 0.25,), Mode.PASSIVE),
    "gait (n_d=3), passive": (tuple(2.0 * math.pi * f for f in (0.000027, 0.25, 0.5001)), Mode.PASSIVE),
    "sine (n_d=1), cooperative": ((2.0 * math.pi * 0.25,), Mode.COOPERATIVE),
}


def _inputs(n: int) -> list[tuple[float, float, float, float, float]]:
    """(theta, dtheta, tau_r, theta_ref, dtheta_ref) per cycle."""
    rng = np.random.default_rng(0)
    t = np.arange(n) * TS
    w = 2.0 * math.pi * 0.25
    ref, dref = 0.17 * np.sin(w * t), 0.17 * w * np.cos(w * t)
    th = ref + rng.normal(0, 1e-4, n)
    dth = dref + rng.normal(0, 2e-3, n)
    tr = 5.0 * np.sin(w * t + 0.3) + rng.normal(0, 0.03, n)
    cols = (th, dth, tr, ref, dref)
    return [tuple(float(x) for x in row) for row in zip(*cols, strict=True)]  # type: ignore[misc]


def _time(observers, samples) -> tuple[np.ndarray, np.ndarray]:
    """Per-observer and whole-set (all per cycle) times in microseconds."""
    n = len(samples)
    per = np.empty((len(observers), n))
    total = np.empty(n)
    ups = [o.update for o in observers]
    # the reference hook, for the observers that read it (timed with their update), else None
    refs = [o.reference if o.reads_reference else None for o in observers]
    clock = time.perf_counter_ns
    gc.disable()
    try:
        for k, (a, b, c, r, dr) in enumerate(samples):
            t_start = clock()
            for j, up in enumerate(ups):
                t0 = clock()
                ref = refs[j]
                if ref is not None:
                    ref(r, dr)
                up(a, b, c)
                per[j, k] = clock() - t0
            total[k] = clock() - t_start
    finally:
        gc.enable()
    return per / 1e3, total / 1e3


def _fig(x: np.ndarray) -> str:
    return f"{np.median(x):7.2f} / {np.percentile(x, 99):7.2f} / {np.mean(x):7.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=20000)
    args = ap.parse_args()
    profile = load_profile(DEFAULT_PROFILE)
    samples = _inputs(args.cycles)
    print(f"{args.cycles} cycles, ts = {TS * 1e3:g} ms; microseconds per call: median / p99 / mean")
    for label, (omegas, mode) in CASES.items():
        fast = default_observers(profile, 1, mode, omegas, TS, ObserverParams(fast_path=True))
        full = default_observers(profile, 1, mode, omegas, TS, ObserverParams(fast_path=False))
        _time(fast, samples[:2000])  # warm-up
        _time(full, samples[:2000])
        pf, tf = _time(fast, samples)
        pn, tn = _time(full, samples)
        print(f"\n{label}")
        print(f"  {'observer':<16}{'fast path':>30}{'filterpy per step':>32}")
        for j, o in enumerate(fast):
            print(f"  {o.column:<16}{_fig(pf[j]):>30}{_fig(pn[j]):>32}")
        print(f"  {f'all {len(fast)} / cycle':<16}{_fig(tf):>30}{_fig(tn):>32}")
        share = np.median(tf) / (TS * 1e4)
        print(f"  budget per cycle at 2 kHz: {TS * 1e6:.0f} us; the fast path set uses {share:.2f} %")
    print(f"\nloop unit (10^6 x s += i) measured after the run: {loop_unit():.3f} s")
    print("(GMO and SAKF have no filterpy variant: both columns run the same code.)")


if __name__ == "__main__":
    main()
