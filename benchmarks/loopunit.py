"""The machine's speed in one number: the time of a plain 10^6-iteration ``s += i`` loop.

Benchmarks print it beside their figures (a "loop unit", lu) so that figures measured on a fast day
and a slow day of a shared host compare: seconds / lu.

Issue #11 gives two readings of its slow day: the loop took 0.21 s and filterpy's predict+update
68-80 µs. Their ratio, 324-381 µs of filterpy step per second of loop, tells which way of writing
the loop it timed: run this file (``.venv/bin/python benchmarks/loopunit.py``) and see which of the
two loops gives that ratio on this host in the same run.
"""

from __future__ import annotations

import time


def plain_loop(n: int) -> None:
    """``for i in range(n): s += i`` in a function (``s`` and ``i`` locals): a fixed amount of
    interpreter work, the loop unit's and the realtime control run's."""
    s = 0
    for i in range(n):
        s += i


def loop_unit() -> float:
    """Seconds for :func:`plain_loop` of 10^6 (measure in the same run as the figures)."""
    t0 = time.perf_counter()
    plain_loop(1_000_000)
    return time.perf_counter() - t0


_MODULE_LOOP = compile("s = 0\nfor i in range(1_000_000):\n    s += i\n", "<module loop>", "exec")


def module_loop_unit() -> float:
    """Seconds for the same loop at module level (``python -c``'s or a script's top level): ``s`` and
    ``i`` are names in a dict, so it takes ~2.3x :func:`loop_unit`'s time on CPython 3.11."""
    ns: dict[str, object] = {}
    t0 = time.perf_counter()
    exec(_MODULE_LOOP, ns)  # noqa: S102 - a constant loop
    return time.perf_counter() - t0


ISSUE_LOOP_S = 0.21  # issue #11's slow day: its 10^6-iteration loop ...
ISSUE_FILTERPY_US = (68.0, 80.0)  # ... and filterpy's predict+update on the same day


def filterpy_step_us(steps: int = 2000) -> float:
    """Microseconds per filterpy ``predict()`` + ``update(z)`` (4 states, 1 measurement: the KF's
    size; the cost hardly depends on it), best of 3 runs of ``steps``."""
    import numpy as np
    from filterpy.kalman import KalmanFilter

    best = float("inf")
    for _ in range(3):
        kf = KalmanFilter(dim_x=4, dim_z=1)
        kf.F = np.eye(4) + 1e-3 * np.ones((4, 4))
        kf.H[0, 0] = 1.0
        kf.Q *= 1e-4
        kf.R *= 1e-2
        z = np.zeros(1)
        t0 = time.perf_counter()
        for _ in range(steps):
            kf.predict()
            kf.update(z)
        best = min(best, (time.perf_counter() - t0) / steps * 1e6)
    return best


def issue_ratio_match(fn_s: float, mod_s: float, step_us: float) -> str:
    """Which loop gives the issue's filterpy-per-loop ratio on this host (one line)."""
    lo, hi = (f / ISSUE_LOOP_S for f in ISSUE_FILTERPY_US)
    fn, mod = step_us / fn_s, step_us / mod_s
    mid = (lo + hi) / 2
    closer = "module-level" if abs(mod - mid) < abs(fn - mid) else "in-function"
    return (
        f"filterpy step {step_us:.1f} µs per second of loop: in-function {fn:.0f}, module-level {mod:.0f};"
        f" the issue's day {lo:.0f}-{hi:.0f}: its loop was the {closer} one"
    )


def main() -> None:
    """Five rounds of the three timings taking turns, then each one's best (a preempted run reads slow:
    the host's speed changes within seconds)."""
    fns, mods, steps = [], [], []
    for _ in range(5):
        fns.append(loop_unit())
        mods.append(module_loop_unit())
        steps.append(filterpy_step_us())
        print(f"in-function loop {fns[-1]:.3f} s, module-level {mods[-1]:.3f} s, filterpy {steps[-1]:.1f} µs")
    fn, mod, step = min(fns), min(mods), min(steps)
    print(f"best: in-function loop {fn:.3f} s, module-level loop {mod:.3f} s")
    print(issue_ratio_match(fn, mod, step))


if __name__ == "__main__":
    main()
