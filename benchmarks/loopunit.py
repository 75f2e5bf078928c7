"""The machine's speed in one number: the time of a plain 10^6-iteration ``s += i`` loop.

Benchmarks print it beside their figures (a "loop unit", lu) so that figures measured on a fast day
and a slow day of a shared host compare: seconds / lu.
"""

from __future__ import annotations

import time


def loop_unit() -> float:
    """Seconds for ``for i in range(10**6): s += i`` (measure in the same run as the figures)."""
    t0 = time.perf_counter()
    s = 0
    for i in range(1_000_000):
        s += i
    return time.perf_counter() - t0
