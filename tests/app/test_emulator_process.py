"""``demo --realtime`` with the emulator in its own process (app/emulator_process.py, device/shm_bus.py).

These tests check the plumbing on the wall clock without asserting wall-clock timing: the loop's
frame/timing stops and the firmware's 20 ms watchdog are relaxed, because a shared 2-core host stalls
Python processes for tens of ms now and then, and that is what ``benchmarks/realtime_demo.py``
measures (next to an empty loop), not what these tests are about.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import warnings

import numpy as np
import pytest
from typer.testing import CliRunner

from anklebot_hil.app import emulator_process
from anklebot_hil.app.cli import app
from anklebot_hil.app.emulator_process import EmulatorProcess
from anklebot_hil.app.session import run_emulated
from anklebot_hil.core.record import COL
from anklebot_hil.device.profile import Profile, load_profile
from anklebot_hil.device.shm_bus import NAME_PREFIX, ShmBus, ShmLinkSpec, create_link
from anklebot_hil.device.shm_sim_link import NAME_PREFIX as SIM_PREFIX
from anklebot_hil.device.shm_sim_link import ShmSimLink, ShmSimLinkSpec, create_sim_link

PROFILE = load_profile()
#: wall-clock sessions on a shared host: the frame/timing stops are relaxed past their physical bounds
#: (a stall of a second is not what these tests are about), which only a test profile allows
TEST_RIG = PROFILE.model_copy(update={"unsafe_for_testing": True})
RELAXED = {
    "missing_after_cycles": 200,
    "fw_status_timeout_cycles": 1000,
    "clock_jump_periods": 1e6,
    "overrun_stop_cycles": 10_000,
}


def _our_shm() -> set[str]:
    return {n for n in os.listdir("/dev/shm") if n.startswith((NAME_PREFIX, SIM_PREFIX))}


@pytest.fixture
def made_links(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Names of the shared-memory blocks this test's EmulatorProcess creates, the CAN link and the sim
    link (other tests, e.g. on another pytest-xdist worker, may have links of their own in /dev/shm at
    the same time)."""
    names: list[str] = []

    def recording(
        capacity: int = emulator_process.DEFAULT_CAPACITY, rx_pool: int = 0
    ) -> tuple[ShmBus, ShmLinkSpec]:
        bus, spec = create_link(capacity, rx_pool=rx_pool)
        names.append(spec.name)
        return bus, spec

    def recording_sim() -> tuple[ShmSimLink, ShmSimLinkSpec]:
        link, spec = create_sim_link()
        names.append(spec.name)
        return link, spec

    monkeypatch.setattr(emulator_process, "create_link", recording)
    monkeypatch.setattr(emulator_process, "create_sim_link", recording_sim)
    return names


def _patient_firmware_profile() -> Profile:
    """The emulator's watchdog at 1 s instead of 20 ms, and its heartbeat timeout at 2 s instead of
    0.35 s: a host stall must not disable the motor here (CI under load once tripped the heartbeat)."""
    return PROFILE.model_copy(
        update={
            "emulator": PROFILE.emulator.model_copy(
                update={"watchdog_ms": 1000.0, "heartbeat_timeout_ms": 2000.0}
            )
        }
    )


def test_realtime_session_with_emulator_process_tracks_and_reports_firmware_stats(made_links: list[str]):
    rate, duration = 500.0, 4.0
    cpus_before, t_before = os.sched_getaffinity(0), time.perf_counter()
    res = run_emulated(
        TEST_RIG,
        experiment=2,  # gait, passive throughout
        duration_s=duration,
        rate_hz=rate,
        realtime=True,
        emulator="process",
        safety=RELAXED,
        emulator_profile=_patient_firmware_profile(),
    )
    rec, s = res.records, res.summary
    n = int(rate * duration)
    assert len(rec) == n
    fw = s["firmware"]
    assert "error" not in fw, fw
    # the child's final stats came back: it ticked on its own clock and heard the daemon
    assert fw["process"] == "spawn" and fw["timing"]["ticks"] >= 0.5 * n
    counters = fw["counters"]
    assert counters["rx_motor_cmd"] >= 0.9 * n and counters["rx_sim_display"] >= 0.9 * n
    assert not any(k.startswith("watchdog_trips") for k in counters), counters
    assert fw["tx_ring_full"] == 0
    assert s["frames"]["malformed"] == 0 and s["frames"]["send_failures"] == 0
    # ground truth crossed over the sim link: it agrees with the encoder (quantisation + lag)
    half = slice(n // 2, n)
    theta, truth, ref = (rec[half, COL[c]] for c in ("theta_rad", "true_theta_rad", "theta_ref_rad"))
    assert np.all(np.isfinite(truth))
    assert float(np.max(np.abs(theta - truth))) < 0.05
    # passive mode: the ankle follows theta_ref (Eq. 1) across the process boundary
    assert float(np.std(ref)) > 0.01
    # no tracking figure here: on the wall clock a starved host stalls the loop while the emulator ticks
    # on (the theta/theta_ref correlation was 0.77 and 0.497 under two hogs, -0.43 in one CI run with two
    # hogs beside CI's other worker): tracking is asserted in lockstep (test_core_closed_loop.py); what
    # this test holds is the process boundary (frames, stats, the truth over the sim link, cleanup)
    assert s["safety"]["latched_now"] == [], s["safety"]
    assert len(made_links) == 2 and not set(made_links) & _our_shm()  # CAN and sim links unlinked
    # the loop ran on this thread, its schedule anchored on CLOCK_MONOTONIC (for kernel traces)
    assert s["timing"]["loop_tid"] == threading.get_native_id()
    assert t_before <= s["timing"]["clock_t0_monotonic_s"] <= time.perf_counter()
    # SCHED_OTHER: nobody pinned (the CPU split is for SCHED_FIFO, next test)
    assert fw["cpus"] == sorted(cpus_before) and os.sched_getaffinity(0) == cpus_before


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="the CPU split needs two CPUs")
def test_fifo_session_puts_the_emulator_on_its_own_cpus_and_restores_the_loops(made_links: list[str]):
    """``rt_priority`` (FIFO where permitted, else a warning): the emulator process ticks away from the
    loop's CPU, on which the loop and this process's Python threads ran; every mask is back after."""
    cpus_before = os.sched_getaffinity(0)
    seen: dict[str, set[int]] = {}
    helper_done = threading.Event()
    helper = threading.Thread(target=helper_done.wait, args=(30,), daemon=True)
    helper.start()

    def progress(_t: float, _total: float) -> None:  # on the loop thread, once a second
        seen.setdefault("loop", os.sched_getaffinity(0))
        seen.setdefault("helper", os.sched_getaffinity(helper.native_id))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # SCHED_FIFO not permitted: the split happens all the same
        res = run_emulated(
            TEST_RIG, experiment=2, duration_s=2.0, rate_hz=500.0, realtime=True, emulator="process",
            safety=RELAXED, emulator_profile=_patient_firmware_profile(), rt_priority=1, progress=progress,
        )  # fmt: skip
    fw = res.summary["firmware"]
    assert "error" not in fw, fw
    last = max(cpus_before)
    assert fw["cpus"] == sorted(cpus_before - {last})
    assert seen == {"loop": {last}, "helper": {last}}
    assert os.sched_getaffinity(0) == cpus_before and os.sched_getaffinity(helper.native_id) == cpus_before
    helper_done.set()
    helper.join(5)


def test_emulator_child_ignores_sigterm_and_is_stopped_in_order(made_links: list[str]):
    emu = EmulatorProcess(PROFILE, rate_hz=500.0)
    try:
        emu.start()
        emu.wait_ready()
        assert emu.proc.pid is not None
        os.kill(emu.proc.pid, signal.SIGTERM)  # as from `kill -TERM -PGID` or a Ctrl-C to the group
        os.kill(emu.proc.pid, signal.SIGINT)
        emu.go()
        deadline = time.monotonic() + 15.0
        got = 0
        while got < 50 and time.monotonic() < deadline:
            if emu.bus.recv(timeout=0.1) is not None:
                got += 1
        assert got == 50  # it kept ticking: sensor frames arrive after the signals
        assert emu.proc.is_alive()
        stats = emu.stop()
        assert emu.proc.exitcode == 0
        assert stats["ticks"] > 0 and stats["state"] == "READY"  # never commanded: motor off
    finally:
        emu.close()
    assert made_links and not set(made_links) & _our_shm()


def test_stop_during_emulator_start_up_kills_the_child_before_its_first_tick(made_links: list[str]):
    """A SIGTERM while the child still imports (demo start-up, #16): no waiting for it to finish
    starting; it is killed, never ticked (no sensor frame on the link), and its links are unlinked."""
    emu = EmulatorProcess(PROFILE, rate_hz=500.0)
    try:
        emu.start()
        assert emu.proc.is_alive()  # spawned: importing
        assert emu.wait_ready(stop=lambda: True) is False
        assert not emu.proc.is_alive() and emu.proc.exitcode == -signal.SIGKILL
        assert emu.bus.recv(timeout=0.05) is None
        assert emu.stats == {"aborted": "stopped before the emulator started"}
    finally:
        emu.close()
    assert made_links and not set(made_links) & _our_shm()


def test_realtime_session_stopped_before_start_spawns_no_emulator(made_links: list[str]):
    res = run_emulated(PROFILE, experiment=2, duration_s=4.0, rate_hz=500.0, realtime=True, stop=lambda: True)
    assert res.extras["firmware"].proc.pid is None  # never started
    assert res.extras["daemon"].cycle_no == 0 and len(res.records) == 0
    assert not set(made_links) & _our_shm()


def test_demo_emulator_option_is_for_realtime_only(tmp_path):
    runner = CliRunner()
    res = runner.invoke(app, ["demo", "--emulator", "process", "--no-log", "-o", str(tmp_path)])
    assert res.exit_code == 2 and "--realtime only" in res.output
    res = runner.invoke(app, ["demo", "--realtime", "--emulator", "fork", "--no-log", "-o", str(tmp_path)])
    assert res.exit_code == 2 and "expected 'process' or 'thread'" in res.output


_ORPHAN_PARENT = """
import sys, time
from anklebot_hil.app import emulator_process
from anklebot_hil.app.emulator_process import EmulatorProcess
from anklebot_hil.device.profile import load_profile
emu = EmulatorProcess(load_profile(), rate_hz=500.0)
emu.start()
emu.wait_ready()
emu.go()
print(emu.proc.pid, emu.bus.channel, flush=True)
time.sleep(60)
"""


def test_emulator_child_exits_when_its_parent_is_killed():
    """SIGKILL to the daemon: nobody sets the stop event, and the child ignores SIGTERM; it must notice
    that its parent is gone and exit (and the shared memory is released after it)."""
    parent = subprocess.Popen(
        [sys.executable, "-c", _ORPHAN_PARENT], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    try:
        assert parent.stdout is not None
        pid_s, name = parent.stdout.readline().split()
        child = int(pid_s)
        parent.kill()
        parent.wait(10)
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline and _alive(child):
            time.sleep(0.05)
        assert not _alive(child), "the emulator child outlived its killed parent"
        deadline = time.monotonic() + 15.0  # the resource tracker unlinks the blocks after the child
        while time.monotonic() < deadline and name in _our_shm():
            time.sleep(0.05)
        assert name not in _our_shm()
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(10)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not reaped yet) counts as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"
    except FileNotFoundError:
        return False
