"""The one loop driver: wait for the clock's next deadline, (lockstep) tick the emulator, run a cycle.

Used by the service (``anklebot-hil run``), ``demo``, ``study`` and the tests (through
:mod:`anklebot_hil.app.session`). What differs between them is a hook, never the loop: ``tick``
advances an in-process emulator one period before each cycle (lockstep), ``after_cycle(k)`` runs
after cycle ``k`` (1-based count) and returns True to stop (the service's shutdown ramp, signal
and duration checks, status lines), ``every`` / ``on_every(t)`` drain collectors or report progress.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol


class Clock(Protocol):
    def wait_next(self) -> tuple[float, float]: ...


class Cycler(Protocol):
    def cycle(self, t: float, lateness: float = 0.0) -> None: ...


def drive(
    daemon: Cycler,
    clock: Clock,
    *,
    n_cycles: int | None = None,
    tick: Callable[[], None] | None = None,
    after_cycle: Callable[[int], bool] | None = None,
    every: int = 0,
    on_every: Callable[[float], None] | None = None,
) -> int:
    """Run cycles until ``n_cycles`` are done or ``after_cycle`` returns True; returns the count."""
    k = 0
    while n_cycles is None or k < n_cycles:
        if tick is not None:
            tick()
        t, late = clock.wait_next()
        daemon.cycle(t, late)
        k += 1
        if on_every is not None and every and k % every == 0:
            on_every(t)
        if after_cycle is not None and after_cycle(k):
            break
    return k
