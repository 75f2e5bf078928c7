"""Daemon death and shutdown: the firmware watchdog after an abrupt stop (SIGKILL), and the SIGTERM ramp.

SIGKILL: the emulator runs in its own real-time thread (``Firmware.run_realtime``), the daemon loop in a
second thread on real-time deadlines; "kill" stops the daemon thread between two cycles with no ramp and
no disabling command, which is what a SIGKILLed daemon process looks like from the bus. (python-can
``virtual`` buses do not cross processes and this host has no vcan; a process-level kill needs vcan0.)

SIGTERM: ``Daemon.begin_shutdown()`` (what the service's SIGTERM handler calls) in lockstep: the torque
fades linearly to zero over ``shutdown_ramp_s``, the motor is disabled in the ramp's last cycle, and the
MCAP log written by the logger is complete.
"""

from __future__ import annotations

import sys
import threading
import time

from helpers.faultlib import PROFILE, TS, Rig

from anklebot_hil.app.session import virtual_buses
from anklebot_hil.core.record import COL
from anklebot_hil.device.frame_sync import FrameSync
from anklebot_hil.io.mcap_recover import read_session_info
from anklebot_hil.loop.clock import RealtimeClock
from anklebot_hil.loop.daemon import Daemon
from firmware_sim.firmware import Firmware

PACE_TIMEOUT_S = 0.05  # paced emulator: longest wait for a MOTOR_CMD before a command-less tick


class _HostStalled(Exception):
    """This attempt was spoiled by the shared host (a stall longer than the watchdog while running)."""


def test_sigkill_firmware_watchdog_disables_motor_within_20ms():
    """Emulator time: exactly watchdog_ms (20 ms) after the last command, motor off and zero torque.

    Two real-time Python threads on a shared 2-core VM. The emulator runs paced (``--paced``: once
    commanded, each tick also waits up to 50 ms for the next MOTOR_CMD), so a host stall of the daemon
    *before* the kill cannot trip the watchdog, and after the kill it trips after exactly
    ``watchdog_ticks`` command-less ticks: the assertion is in emulator time, which is what the
    firmware's watchdog counts. The wall-clock delay is printed, not asserted (a busy host stretches
    it; on real firmware the tick is a hardware timer). An attempt spoiled anyway is repeated (up to 5).
    """
    errors = []
    for _ in range(5):
        try:
            _sigkill_attempt()
            return
        except _HostStalled as exc:
            errors.append(str(exc))
    raise AssertionError(f"host too loaded in every attempt: {errors}")


def _sigkill_attempt() -> None:
    d_bus, f_bus, _, _, channel = virtual_buses()
    fw = Firmware(PROFILE, 1, f_bus, seed=0)
    cmd_sync = FrameSync("virtual", channel, fw.proto.ids["MOTOR_CMD"])
    # The supervisor's frame/timing stops are relaxed: two real-time Python threads sharing the GIL on a
    # loaded host stall for several ms now and then, and this test is about the firmware's watchdog.
    relaxed = {"missing_after_cycles": 200, "clock_jump_periods": 1e6, "overrun_stop_cycles": 10_000}
    relaxed["fw_status_timeout_cycles"] = 10_000  # a paced emulator slower than the loop sends fewer
    test_rig = PROFILE.model_copy(update={"unsafe_for_testing": True})  # lifts [safety]'s bounds
    daemon = Daemon(
        test_rig, d_bus, experiment=1, user=1, duration_s=30.0, sim_link=fw, realtime=True, safety=relaxed
    )
    last_cmd = {"wall": 0.0, "tick": -1}
    trips: list[dict] = []
    real_send = d_bus.send
    cmd_id = fw.proto.id.MOTOR_CMD

    def send(msg, timeout=None):  # noqa: ANN001, ANN202
        real_send(msg, timeout)
        if msg.arbitration_id == cmd_id:
            last_cmd["wall"] = time.perf_counter()

    d_bus.send = send
    real_trip = fw._trip_watchdog

    def on_trip(why: str) -> None:
        trips.append(
            {"wall": time.perf_counter(), "tick": fw.tick_count, "cmd_tick": fw.cmd_tick, "why": why}
        )
        real_trip(why)

    fw._trip_watchdog = on_trip
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(50e-6)
    stop_fw, kill = threading.Event(), threading.Event()
    fw_thread = threading.Thread(
        target=fw.run_realtime,
        args=(stop_fw,),
        kwargs={"wait_command": cmd_sync.wait, "pace_timeout_s": PACE_TIMEOUT_S},
        daemon=True,
    )

    def daemon_loop() -> None:
        clock = RealtimeClock(daemon.ts)
        clock.start()
        while not kill.is_set():  # SIGKILL: no ramp, no disabling command, nothing after this cycle
            t, late = clock.wait_next()
            daemon.cycle(t, late)

    d_thread = threading.Thread(target=daemon_loop, daemon=True)
    try:
        fw_thread.start()
        time.sleep(0.02)
        d_thread.start()
        time.sleep(0.6)
        if trips:
            raise _HostStalled(f"watchdog tripped while the daemon ran: {trips}")
        latched = daemon.supervisor.flag_names(daemon.supervisor.latched)
        assert fw.enabled and fw.tau_cmd != 0.0, f"the motor was not running with torque: {latched}"
        kill.set()
        d_thread.join(2)
        t_kill = time.perf_counter()
        while not trips and time.perf_counter() - t_kill < 10 * fw.watchdog_ticks * PACE_TIMEOUT_S:
            time.sleep(0.001)
        assert trips, "the firmware watchdog never tripped"
        time.sleep(0.005)
        assert not fw.enabled and fw.tau_cmd == 0.0
    finally:
        kill.set()
        stop_fw.set()
        fw_thread.join(2)
        sys.setswitchinterval(old_switch)
        daemon.close()
        d_bus.shutdown()
        f_bus.shutdown()
        cmd_sync.close()
    trip = trips[0]
    assert trip["why"] == "cmd"
    # emulator time: exactly watchdog_ms after the last MOTOR_CMD it received
    assert trip["tick"] - trip["cmd_tick"] == fw.watchdog_ticks == round(PROFILE.emulator.watchdog_ms * 2)
    assert trip["wall"] > last_cmd["wall"]
    print(
        f"watchdog trip {(trip['wall'] - last_cmd['wall']) * 1e3:.0f} ms (wall, paced) after the last command"
    )


def test_sigterm_ramp_fades_torque_disables_motor_and_log_is_complete(tmp_path):
    rig = Rig(tmp_path, [])
    d = rig.daemon
    n_ramp = d.ramp.n_ramp
    assert n_ramp == round(d.supervisor.config.shutdown_ramp_s / TS)
    k_term = 3000
    rig.step(k_term)
    d.begin_shutdown()  # what the service does on SIGTERM, between two cycles
    d.begin_shutdown()  # idempotent (a second SIGTERM does not restart the ramp)
    rig.cycles_until(lambda: d.shutdown_done, n_ramp + 5)
    k_done = rig.k - 1
    rig.step(5)  # the service breaks out after shutdown_done; a few extra cycles stay disabled
    rec = rig.rec
    tau = rec[:, COL["tau_cmd_nm"]]
    en = rec[:, COL["motor_enabled"]]
    assert k_done == k_term + n_ramp - 1  # the N-th ramp cycle
    before = abs(tau[k_term - 200 : k_term]).max()
    assert before > 0.5  # there was torque to fade
    for n in range(1, n_ramp):
        k = k_term + n - 1
        f = 1.0 - n / n_ramp
        assert abs(tau[k]) <= f * 12.0 + 1e-9, (n, tau[k])  # within the fading authority
        assert en[k] == 1.0
        assert rig.cmds[k]["enable"] == 1
    assert abs(tau[k_term + n_ramp // 2]) <= 0.5 * before + 1.5  # faded, not frozen
    assert tau[k_done] == 0.0 and en[k_done] == 0.0
    assert rig.cmds[k_done]["enable"] == 0 and rig.cmds[k_done]["torque_setpoint_nm"] == 0.0
    assert (tau[k_done:] == 0.0).all() and (en[k_done:] == 0.0).all()
    assert not (rec[:, COL["severity"]] == 3).any()  # an orderly stop, not a fault
    rig.close()
    info = read_session_info(rig.logger.path)
    assert info.complete and info.error is None
    cycles = [m["cycle"] for m in info.topics["/state"]]
    assert cycles == list(range(rig.k))  # every cycle up to the last, nothing lost
    assert info.topics["/commands"][-1]["tau_cmd_nm"] == 0.0
    rig.fw.tick()
    assert not rig.fw.enabled
