"""rt.py: real-time setup warns instead of failing; SCHED_FIFO / mlockall in isolated threads/processes."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading

from anklebot_hil.loop import rt


def _in_thread(fn):
    out: list = []
    t = threading.Thread(target=lambda: out.append(fn()))
    t.start()
    t.join()
    return out[0]


def test_probe_fifo_leaves_caller_untouched():
    before = os.sched_getscheduler(0)
    ok, detail = rt.probe_fifo()
    assert isinstance(ok, bool) and detail
    assert os.sched_getscheduler(0) == before


def test_setup_without_rt_is_noop():
    rep = _in_thread(lambda: rt.setup_realtime(priority=None, cpu=None, lock=False))
    assert rep.ok and rep.sched == "SCHED_OTHER" and rep.memory_locked == "no"
    assert rep.cpus == tuple(sorted(os.sched_getaffinity(0)))


def test_fifo_in_a_thread_or_clear_warning():
    """Where permitted the thread becomes SCHED_FIFO; where not, a warning names the fix."""

    def body():
        rep = rt.setup_realtime(priority=10, cpu=None, lock=False)
        pol = rt.current_policy()
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))  # revert before the thread ends
        return rep, pol

    rep, pol = _in_thread(body)
    if rep.ok:
        assert pol == ("SCHED_FIFO", 10) and rep.summary().startswith("SCHED_FIFO prio 10")
    else:
        assert "SCHED_FIFO priority 10 not permitted" in rep.warnings[0] and "LimitRTPRIO" in rep.warnings[0]
    assert os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK == os.SCHED_OTHER


def test_unpermitted_fifo_warns(monkeypatch, caplog):
    def deny(*a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(rt.os, "sched_setscheduler", deny)
    rep = _in_thread(lambda: rt.setup_realtime(priority=80, cpu=None, lock=False))
    assert not rep.ok and "EPERM" in rep.warnings[0]
    assert any("real-time setup" in r.message for r in caplog.records)
    err = _in_thread(lambda: _raises(lambda: rt.setup_realtime(priority=80, lock=False, strict=True)))
    assert isinstance(err, rt.RealtimeError) and "SCHED_FIFO" in str(err)


def _raises(fn):
    try:
        fn()
    except rt.RealtimeError as exc:
        return exc
    return None


def test_bad_cpu_warns():
    rep = _in_thread(lambda: rt.setup_realtime(priority=None, cpu=4096, lock=False))
    assert not rep.ok and "cannot pin" in rep.warnings[0]


def test_pin_cpu_in_thread():
    cpu = min(os.sched_getaffinity(0))
    allowed = os.sched_getaffinity(0)

    def body():
        got = rt.pin_cpus(cpu)
        os.sched_setaffinity(0, allowed)
        return got

    assert _in_thread(body) == (cpu,)
    assert os.sched_getaffinity(0) == allowed


def test_split_cpus_gives_the_loop_the_last_cpu_and_the_emulator_the_rest():
    assert rt.split_cpus({0, 1}) == ({1}, {0})
    assert rt.split_cpus({0, 2, 5}) == ({5}, {0, 2})
    assert rt.split_cpus({3}) is None  # one CPU: nothing to split, nobody pinned


def test_pin_python_threads_moves_running_threads_and_restore_undoes_it():
    allowed = os.sched_getaffinity(0)
    target = {max(allowed)}
    ready, done = threading.Event(), threading.Event()
    helper = threading.Thread(target=lambda: (ready.set(), done.wait(10)), daemon=True)
    helper.start()
    ready.wait(5)
    seen: dict[str, set[int]] = {}

    def body():
        old = rt.pin_python_threads(target)
        try:
            seen["self"] = os.sched_getaffinity(0)
            seen["helper"] = os.sched_getaffinity(helper.native_id)
            late = threading.Thread(target=lambda: seen.setdefault("late", os.sched_getaffinity(0)))
            late.start()  # started after the pin: inherits the mask of the thread that starts it
            late.join()
        finally:
            rt.restore_affinity(old)
        return old

    old = _in_thread(body)
    assert seen == {"self": target, "helper": target, "late": target}
    assert helper.native_id in old and threading.get_native_id() in old
    assert os.sched_getaffinity(helper.native_id) == allowed and os.sched_getaffinity(0) == allowed
    done.set()
    helper.join(5)


def test_mlockall_in_subprocess():
    """mlockall affects the whole process: try it in a child, never in the test runner."""
    code = (
        "import logging,sys; from anklebot_hil.loop import rt; "
        "r = rt.setup_realtime(priority=None, lock=True); print(r.memory_locked); print(r.warnings)"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    locked, warnings = p.stdout.splitlines()[:2]
    assert locked in ("no", "current", "current+future")
    if locked == "no":
        assert "mlockall not permitted" in warnings


def test_tune_can_socket_sets_rcvbuf(caplog):
    # Any socket type shows the SO_RCVBUF mechanics (no AF_CAN on hosts without SocketCAN).
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        eff = rt.tune_can_socket(s, 65536)
        assert eff >= 65536  # the kernel reports double the request (bookkeeping)

    class NoSocketBus:
        pass

    assert rt.tune_can_socket(NoSocketBus()) == 0
