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


_MODULE_LOOP = compile("s = 0\nfor i in range(1_000_000):\n    s += i\n", "<module loop>", "exec")


def module_loop_unit() -> float:
    """Seconds for the same loop at module level (``python -c``'s or a script's top level): ``s`` and
    ``i`` are names in a dict, so it takes ~2.3x :func:`loop_unit`'s time on CPython 3.11."""
    ns: dict[str, object] = {}
    t0 = time.perf_counter()
    exec(_MODULE_LOOP, ns)  # noqa: S102 - a constant loop
    return time.perf_counter() - t0
