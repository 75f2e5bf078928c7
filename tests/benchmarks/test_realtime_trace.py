"""benchmarks/realtime_trace.py: reading ftrace's text and naming the cause of each realtime overrun.

The benchmark traces the kernel as root on the wall clock and is not a test; its parser and its
classes are checked here on synthetic traces of the loop thread (tid 4242, spin 150 us, 500 us period).
"""

from __future__ import annotations

from types import ModuleType

import pytest
from helpers.benchmark_import import import_benchmark

TID = 4242
SPIN = 150e-6
D = 100.0  # the late cycle's deadline (CLOCK_MONOTONIC s)
DUE = D - SPIN  # when its sleep timer should fire


@pytest.fixture(scope="module")
def rt() -> ModuleType:
    return import_benchmark("realtime_trace")


def _switch(t: float, prev: tuple[str, int], nxt: tuple[str, int]) -> str:
    return (
        f"          {prev[0]}-{prev[1]}     [001] d..2. {t:.6f}: sched_switch: prev_comm={prev[0]} "
        f"prev_pid={prev[1]} prev_prio=89 prev_state=S ==> next_comm={nxt[0]} next_pid={nxt[1]} "
        "next_prio=120\n"
    )


def _wake(t: float, pid: int = TID) -> str:
    return (
        f"          <idle>-0       [001] d.h2. {t:.6f}: sched_wakeup: comm=python pid={pid} "
        "prio=89 target_cpu=001\n"
    )


ME, IDLE = ("python", TID), ("swapper/1", 0)


def test_parse_keeps_the_loop_threads_events_in_order(rt: ModuleType):
    lines = [
        "# tracer: nop\n",
        _wake(D - 0.001, pid=42420),  # another task whose pid starts with ours
        _switch(D - 0.0009, ME, IDLE),
        _wake(DUE),
        _switch(DUE + 5e-6, ("kdamond.0", 344), ME),
        "          python-4242    [001] ..... 100.000100: sched_migrate_task: comm=python pid=4242\n",
    ]
    ev = rt.parse(lines, TID)
    assert [(e.kind, e.other) for e in ev] == [("out", "swapper/1"), ("wake", ""), ("in", "kdamond.0")]
    assert ev[1].t == pytest.approx(DUE, abs=1e-6)


def _classes(rt: ModuleType, lines: list[str], late: float, compute: float = 100e-6) -> list[str]:
    return rt.classify([(D, late, compute)], rt.parse(lines, TID), SPIN)


def test_a_late_sleep_timer_is_the_host(rt: ModuleType):
    asleep = [_switch(D - 0.0004, ME, IDLE)]
    lines = [*asleep, _wake(D + 0.002), _switch(D + 0.002 + 4e-6, IDLE, ME)]
    assert _classes(rt, lines, 0.002 + 20e-6) == ["timer late"]


def test_woken_on_time_but_the_cpu_ran_a_kernel_thread_first(rt: ModuleType):
    lines = [_switch(D - 0.0004, ME, IDLE), _wake(DUE + 4e-6), _switch(D + 0.0004, ("kdamond.0", 344), ME)]
    assert _classes(rt, lines, 0.00042) == ["held by kdamond.0"]


def test_blocked_in_the_spin_is_a_gil_wait(rt: ModuleType):
    lines = [
        _switch(D - 0.0004, ME, IDLE),
        _wake(DUE + 3e-6),
        _switch(DUE + 6e-6, IDLE, ME),  # on time: spinning
        _switch(D - 10e-6, ME, IDLE),  # time.sleep(0) gave the GIL away; blocked to get it back
        _wake(D + 0.00035),
        _switch(D + 0.00036, IDLE, ME),
    ]
    assert _classes(rt, lines, 0.00037) == ["GIL wait (CPU to swapper)"]


def test_a_gap_while_spinning_is_the_hypervisor(rt: ModuleType):
    spinning = [_wake(DUE - 0.0004), _switch(DUE - 0.00039, IDLE, ME)]  # ran late last cycle: no sleep
    assert _classes(rt, spinning, 0.0025) == ["stalled running"]


def test_a_cycle_that_started_on_time_is_its_compute(rt: ModuleType):
    assert _classes(rt, [], 20e-6, compute=0.0005) == ["compute"]


def test_blocked_for_most_of_the_cycle_is_a_gil_wait_in_it(rt: ModuleType):
    start = D + 20e-6
    blocked = [_switch(start + 40e-6, ME, ("python", 4250)), _switch(start + 0.00045, ("python", 4250), ME)]
    assert _classes(rt, blocked, 20e-6, compute=0.0005) == ["GIL wait in the cycle (CPU to python)"]


def _fault(t: float, pid: int = TID, address: str = "0x7f3a40200000") -> str:
    return (
        f"          python-{pid}    [001] d.... {t:.6f}: page_fault_user: address={address} "
        "ip=0x7f3a5c1d2e10 error_code=0x6\n"
    )


def test_parse_keeps_the_loop_threads_own_page_faults(rt: ModuleType):
    lines = [_fault(D - 0.0003, pid=4250), _fault(D - 0.0002), _wake(D - 0.0001)]
    ev = rt.parse(lines, TID)
    assert [(e.kind, e.other) for e in ev] == [("fault", "0x7f3a40200000"), ("wake", "")]
    assert ev[0].t == pytest.approx(D - 0.0002, abs=1e-6)


def test_a_stall_after_its_own_page_fault_is_the_fault_not_the_host(rt: ModuleType):
    # the cycle before wrote a record into an unmapped 2 MiB page, 3.2 ms in the kernel: no
    # scheduler event in the gap, as for the hypervisor, but the thread faulted at its start
    spinning = [_wake(DUE - 0.0004), _switch(DUE - 0.00039, IDLE, ME), _fault(D - 0.00039)]
    assert _classes(rt, spinning, 0.0032) == ["page fault"]
    another = [_wake(DUE - 0.0004), _switch(DUE - 0.00039, IDLE, ME), _fault(D - 0.00039, pid=4250)]
    assert _classes(rt, another, 0.0032) == ["stalled running"]  # another task's fault explains nothing


def test_a_fault_long_before_the_deadline_explains_nothing(rt: ModuleType):
    spinning = [_fault(D - 0.002), _wake(DUE - 0.0004), _switch(DUE - 0.00039, IDLE, ME)]
    assert _classes(rt, spinning, 0.0025) == ["stalled running"]


def test_a_cycle_on_time_that_faulted_ran_long_in_the_kernel(rt: ModuleType):
    start = D + 20e-6
    assert _classes(rt, [_fault(start + 50e-6)], 20e-6, compute=0.0005) == ["page fault in the cycle"]
