"""benchmarks/idle_cost.py: its idling clock keeps lockstep time, idles before each cycle, and the session
it runs is the lockstep session it claims (every cycle timed). Figures are the benchmark's, not asserted."""

from __future__ import annotations

import time

import pytest
from helpers.benchmark_import import import_benchmark

idle_cost = import_benchmark("idle_cost")


@pytest.mark.parametrize("spin", [False, True])
def test_the_idle_clock_keeps_lockstep_time_and_idles_first(spin: bool) -> None:
    clock = idle_cost.IdleClock(5e-4, 2e-3, spin)
    t0 = time.perf_counter()
    ticks = [clock.wait_next() for _ in range(3)]
    assert ticks == [(0.0, 0.0), (5e-4, 0.0), (1e-3, 0.0)]  # simulated time, never late
    assert time.perf_counter() - t0 >= 3 * 2e-3  # at least the idle (a lower bound: a busy host only adds)
    assert clock.realtime is False


def test_a_session_times_every_cycle_of_its_lockstep_run() -> None:
    compute = idle_cost.session(0.0, False, 0.1)  # 200 cycles at 2 kHz
    assert compute["n"] == 200
    assert 0.0 < compute["p50_us"] <= compute["max_us"]
