"""Firmware node on python-can ``virtual`` buses: commands, watchdog, status, truth, faults, malformed rx."""

from __future__ import annotations

import threading
import time
import uuid
from collections.abc import Iterator

import can
import pytest
from pydantic import ValidationError

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.profile import load_profile
from anklebot_hil.device.protocol import FaultBit, FwState, MalformedFrame, MalformedKind, Protocol
from firmware_sim.faults import FaultPlan
from firmware_sim.firmware import Firmware

PROFILE = load_profile()
PROTO = Protocol()
CMD = PROTO.packer("MOTOR_CMD")


class Rig:
    """A firmware and a stand-in daemon on fresh virtual channels (unique per test)."""

    def __init__(self, faults: str = "", seed: int = 0, sim: bool = True, **kw: object) -> None:
        tag = uuid.uuid4().hex
        self.buses = [can.Bus(interface="virtual", channel=f"ctl-{tag}") for _ in range(2)]
        if sim:
            self.buses += [can.Bus(interface="virtual", channel=f"sim-{tag}") for _ in range(2)]
        self.d, fwb = self.buses[0], self.buses[1]
        self.dsim, fwsim = (self.buses[2], self.buses[3]) if sim else (None, None)
        self.fw = Firmware(PROFILE, 1, fwb, fwsim, seed=seed, faults=FaultPlan.parse(faults, seed=seed), **kw)
        self.k = 0

    def close(self) -> None:
        for b in self.buses:
            b.shutdown()

    def cmd(self, tau: float, enable: int = 1, reset: int = 0) -> None:
        self.d.send(
            PROTO.encode(
                "MOTOR_CMD", torque_setpoint_nm=tau, enable=enable, reset_faults=reset, seq=self.k & 255
            )
        )

    def raw(self, fid: int, data: bytes, sim: bool = False) -> None:
        (self.dsim if sim else self.d).send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))

    def step(self, tau: float | None = None, **kw: int) -> list[tuple[str, dict]]:
        """Optionally send a command, tick the firmware once, return the decoded frames it sent."""
        if tau is not None:
            self.cmd(tau, **kw)
        self.fw.tick()
        self.k += 1
        out = []
        for bus in (self.d, self.dsim):
            while bus is not None and (m := bus.recv(0.0)) is not None:
                out.append(PROTO.decode(m))
        return out

    def step_raw(self, tau: float) -> list[can.Message]:
        """Send a command, tick once, return the raw control-bus frames (sim frames discarded)."""
        self.cmd(tau)
        self.fw.tick()
        self.k += 1
        out = []
        while (m := self.d.recv(0.0)) is not None:
            out.append(m)
        while self.dsim is not None and self.dsim.recv(0.0) is not None:
            pass
        return out


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def _by(frames: list[tuple[str, dict]], name: str) -> list[dict]:
    return [s for n, s in frames if n == name]


def test_answers_commands_with_sensor_frames_and_seq(rig: Rig) -> None:
    seqs = []
    for k in range(600):
        frames = rig.step(8.0)
        enc, cur, lc = _by(frames, "ENCODER"), _by(frames, "MOTOR_CURRENT"), _by(frames, "LOAD_CELL")
        assert len(enc) == len(cur) == len(lc) == 1
        assert enc[0]["seq"] == cur[0]["seq"] == lc[0]["seq"] == k & 0xFF
        ta, tb = _by(frames, "SIM_TRUTH_A"), _by(frames, "SIM_TRUTH_B")
        assert ta[0]["seq"] == tb[0]["seq"] == k & 0xFF
        seqs.append(enc[0]["seq"])
    assert cur[0]["enabled"] == 1 and cur[0]["fault"] == 0
    kn = PROFILE.actuator.joint_nm_per_a
    assert cur[0]["current_a"] == pytest.approx(8.0 / kn, abs=0.06)
    tr = rig.fw.truth
    assert tr.theta > 0.05 and tr.tau_motor == pytest.approx(8.0 * rig.fw.sensors.torque_gain)
    assert enc[0]["angle_counts"] == rig.fw.sensors.encoder_counts(tr.theta)
    assert ta[0]["theta_rad"] == pytest.approx(tr.theta, abs=1e-6)
    assert tb[0]["tau_int_nm"] == pytest.approx(tr.tau_int, abs=1e-6)
    assert rig.fw.state == FwState.ENABLED


def test_torque_is_clipped_and_slew_limited(rig: Rig) -> None:
    rig.step(19.0)
    assert rig.fw.tau_cmd == pytest.approx(PROFILE.actuator.torque_rate_limit_nm_per_s / 2000.0)
    for _ in range(30):
        rig.step(19.0)
    assert rig.fw.tau_cmd == PROFILE.actuator.torque_limit_nm


def test_watchdog_disables_motor_within_20_ms_of_silence(rig: Rig) -> None:
    for _ in range(100):
        rig.step(1.0)
    assert rig.fw.enabled
    enabled_after = 0
    status = []
    for _ in range(200):  # silence
        frames = rig.step()
        cur = _by(frames, "MOTOR_CURRENT")[0]
        enabled_after += cur["enabled"]
        status += _by(frames, "FW_STATUS")
    # last command at tick k0 -> motor on for ticks k0 .. k0+39 only: 40 ticks = 20 ms at 2 kHz
    assert enabled_after == 39
    assert cur["watchdog_tripped"] == 1 and cur["fault"] == 1
    assert rig.fw.fault_word & FaultBit.WATCHDOG and rig.fw.state == FwState.FAULT
    assert any(s["fault_word"] & FaultBit.WATCHDOG for s in status)
    # commands again: still latched until a reset_faults rising edge
    rig.step(1.0)
    rig.step(1.0)
    assert not rig.fw.enabled
    rig.step(1.0, reset=1)
    rig.step(1.0, reset=1)
    assert rig.fw.fault_word == 0 and rig.fw.enabled


def test_heartbeat_silence_trips_the_watchdog_after_the_profiles_timeout() -> None:
    """Commands keep coming (the 20 ms watchdog is fed), heartbeats stop: the liveness timeout trips it
    after ``emulator.heartbeat_timeout_ms`` of emulator time, counted in ticks (50 ms = 100 at 2 kHz)."""
    prof = PROFILE.model_copy(
        update={"emulator": PROFILE.emulator.model_copy(update={"heartbeat_timeout_ms": 50.0})}
    )
    tag = uuid.uuid4().hex
    d, fwb = (can.Bus(interface="virtual", channel=f"hb-{tag}") for _ in range(2))
    try:
        fw = Firmware(prof, 1, fwb, None)
        assert fw.hb_timeout_ticks == 100
        hb = PROTO.encode("DAEMON_HEARTBEAT", counter=0, state=1)
        for k in range(100 + 5):
            if k == 0:
                d.send(hb)  # the only heartbeat: arms the timeout at tick 0
            d.send(PROTO.encode("MOTOR_CMD", torque_setpoint_nm=1.0, enable=1, reset_faults=0, seq=k & 255))
            fw.tick()
            tripped = bool(fw.fault_word & FaultBit.WATCHDOG)
            assert tripped == (k >= 100), k  # on for ticks 0..99, off from tick 100
            while d.recv(0.0) is not None:
                pass
        assert fw.counters["watchdog_trips_heartbeat"] == 1 and not fw.enabled
        assert "watchdog_trips_cmd" not in fw.counters
        assert Firmware(PROFILE, 1, fwb, None).hb_timeout_ticks == 700  # the default, 350 ms
    finally:
        d.shutdown()
        fwb.shutdown()


def test_a_profile_refuses_a_heartbeat_timeout_that_is_not_positive() -> None:
    with pytest.raises(ValidationError, match="heartbeat_timeout_ms"):
        PROFILE.emulator.model_validate({**PROFILE.emulator.model_dump(), "heartbeat_timeout_ms": 0.0})


def test_watchdog_counts_emulator_ticks_at_other_rates() -> None:
    r = Rig(rate_hz=1000.0)
    try:
        for _ in range(10):
            r.step(1.0)
        n = 0
        while r.fw.enabled:
            r.step()
            n += 1
        assert n == 20 - 1 + 1  # 20 ticks at 1 kHz = 20 ms, counted from the last command's tick
    finally:
        r.close()


def test_status_and_heartbeat_rates(rig: Rig) -> None:
    status, hb = [], []
    for _ in range(2000):  # 1 s, never enabled: no state changes
        frames = rig.step(0.0, enable=0)
        status += _by(frames, "FW_STATUS")
        hb += _by(frames, "FW_HEARTBEAT")
    assert len(status) == 100 and len(hb) == 10
    assert [s["counter"] for s in status] == list(range(100))
    assert {s["state"] for s in status} == {FwState.READY}
    assert status[-1]["uptime_s"] == 0 and hb[-1]["counter"] == 9


def test_status_sent_at_once_on_state_change(rig: Rig) -> None:
    for _ in range(5):
        rig.step(0.0, enable=0)
    frames = rig.step(1.0, enable=1)  # tick 5: not a 10 ms boundary
    assert _by(frames, "FW_STATUS")[0]["state"] == FwState.ENABLED


def test_malformed_frames_are_counted_never_raised(rig: Rig) -> None:
    rig.step(1.0)
    rig.raw(0x321, b"\x01\x02")  # unknown id
    rig.raw(PROTO.ids["DAEMON_HEARTBEAT"], b"\x01")  # wrong DLC
    rig.d.send(can.Message(arbitration_id=PROTO.ids["MOTOR_CMD"], data=b"\x00", is_remote_frame=True, dlc=4))
    rig.step()
    c = rig.fw.counters
    assert c["malformed_unknown_id"] == 1 and c["malformed_dlc"] == 1 and c["malformed_frame_type"] == 1
    assert rig.fw.fault_word & FaultBit.CMD_INVALID  # a bad MOTOR_CMD latches cmd_invalid
    rig.raw(PROTO.ids["MOTOR_CMD"], (30000).to_bytes(2, "little", signed=True) + b"\x01\x00")  # 30 N m
    rig.step()
    assert c["malformed_range"] == 1 and not rig.fw.enabled


def test_sim_display_drives_the_patient_and_truth(rig: Rig) -> None:
    disp = PROTO.packer("SIM_DISPLAY")
    for k in range(1000):
        rig.raw(PROTO.ids["SIM_DISPLAY"], disp(0.1, Mode.COOPERATIVE, k & 255), sim=True)
        rig.step(0.0, enable=0)
    fw = rig.fw
    assert fw.theta_ref == pytest.approx(0.1) and fw.instructed_mode == Mode.COOPERATIVE
    assert fw.truth.mode == Mode.COOPERATIVE  # after the muscle delay
    assert fw.truth.theta == pytest.approx(0.1, abs=0.03)  # patient moved the foot to the reference alone
    assert fw.counters["rx_sim_display"] == 1000


def test_estop_latches_and_needs_release_and_reset() -> None:
    r = Rig("estop@0.05+0.05")
    try:
        for _ in range(110):  # 55 ms
            frames = r.step(1.0)
        cur = _by(frames, "MOTOR_CURRENT")[0]
        assert cur["estop"] == 1 and cur["enabled"] == 0 and r.fw.fault_word & FaultBit.ESTOP
        r.step(1.0, reset=1)  # pressed: reset does not clear it
        assert r.fw.fault_word & FaultBit.ESTOP
        for _ in range(100):
            r.step(1.0)
        r.step(1.0, reset=0)
        r.step(1.0, reset=1)
        assert r.fw.fault_word == 0 and r.fw.enabled
    finally:
        r.close()


def test_reboot_goes_silent_then_restarts_seq_and_latches_reboot() -> None:
    r = Rig("reboot@0.01+0.005")
    try:
        counts = []
        for _ in range(60):
            counts.append(r.step(1.0))
        silent = [i for i, f in enumerate(counts) if not _by(f, "ENCODER")]
        assert silent == list(range(20, 30))
        after = counts[30]
        assert _by(after, "ENCODER")[0]["seq"] == 0
        st = _by(after, "FW_STATUS")[0]
        assert st["fault_word"] & FaultBit.REBOOT and st["state"] == FwState.FAULT and st["counter"] == 0
        assert r.fw.counters["rx_lost_in_reboot"] >= 10
    finally:
        r.close()


def test_tx_faults_drop_duplicate_delay_dlc_range_unknown_silence() -> None:
    spec = (
        "drop:encoder@0.001+0.002; duplicate:current@0.001+0.001; delay:load_cell@0.005+0.002,ms=1;"
        "dlc:encoder@0.010+0.001; range:load_cell@0.012+0.001; unknown@0.014+0.001,id=0x555;"
        "silence@0.016+0.001; stuck:encoder@0.018+0.001,value=0.25; drop:truth@0.001+0.001"
    )
    r = Rig(spec)
    try:
        ticks = []
        for _ in range(40):
            ticks.append(r.step_raw(1.0))
        names = [[PROTO.names.get(m.arbitration_id, hex(m.arbitration_id)) for m in t] for t in ticks]
        assert "ENCODER" not in names[2] + names[3] + names[4] + names[5] and "ENCODER" in names[6]
        assert names[2].count("MOTOR_CURRENT") == 2 and names[4].count("MOTOR_CURRENT") == 1
        lc_id = PROTO.ids["LOAD_CELL"]
        lc_seq = [[PROTO.decode(m)[1]["seq"] for m in t if m.arbitration_id == lc_id] for t in ticks[:20]]
        # 2 ticks late, released after the tick's own frame: out of order at the end of the window
        assert lc_seq[9:17] == [[9], [], [], [10], [11], [14, 12], [15, 13], [16]]  # fmt: skip
        enc_bad = [m for m in ticks[20] if m.arbitration_id == PROTO.ids["ENCODER"]][0]
        assert enc_bad.dlc == 2
        with pytest.raises(MalformedFrame) as e:
            PROTO.decode(enc_bad)
        assert e.value.kind == MalformedKind.DLC
        lc_bad = [m for m in ticks[24] if m.arbitration_id == PROTO.ids["LOAD_CELL"]][0]
        with pytest.raises(MalformedFrame) as e:
            PROTO.decode(lc_bad)
        assert e.value.kind == MalformedKind.RANGE
        assert "0x555" in names[28] and ticks[32] == []
        enc = [PROTO.decode(m)[1] for m in ticks[36] if m.arbitration_id == PROTO.ids["ENCODER"]][0]
        assert enc["angle_counts"] == r.fw.sensors.encoder_counts(0.25)
        assert r.fw.counters["fault_drop_tx_SIM_TRUTH_A"] == 2
    finally:
        r.close()


def test_drop_cmd_fault_trips_watchdog() -> None:
    r = Rig("drop:cmd@0.05+0.1")
    try:
        for _ in range(400):
            r.step(1.0)
        assert r.fw.counters["watchdog_trips_cmd"] == 1 and r.fw.fault_word & FaultBit.WATCHDOG
        assert r.fw.counters["fault_drop_rx_MOTOR_CMD"] == 200
    finally:
        r.close()


def test_same_seed_same_bytes() -> None:
    def run(seed: int) -> list[bytes]:
        r = Rig("noise:load_cell@0.01+0.02,sigma=3; drop:current@0+1,p=0.3", seed=seed)
        try:
            out = []
            for k in range(200):
                out += [bytes(m.data) for m in r.step_raw(6.0 if k < 100 else -6.0)]
            return out
        finally:
            r.close()

    a = run(4)
    assert a == run(4) and a != run(5)


def test_run_realtime_ticks_at_rate() -> None:
    r = Rig()
    try:
        stop = threading.Event()
        timer = threading.Timer(0.2, stop.set)
        t0 = time.perf_counter()
        timer.start()
        stats = r.fw.run_realtime(stop)
        elapsed = time.perf_counter() - t0  # the timer thread itself may fire late on a loaded host
        # never ahead of wall time (absolute deadlines); a loaded machine may lose ticks (re-based)
        assert 20 <= stats["ticks"] <= elapsed * r.fw.rate_hz + 2
        assert r.fw.total_ticks == stats["ticks"] and stats["late_max_s"] >= 0.0
        # when the worst tick came, in emulator time: one of the ticks run
        assert 0.0 <= stats["late_max_at_s"] < stats["ticks"] / r.fw.rate_hz
    finally:
        r.close()
