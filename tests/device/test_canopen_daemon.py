"""The daemon on the CANopen profile (device/canopen_hardware.py) against the emulated CiA 402 drive and
force sensor (firmware_sim/canopen_devices.py), lockstep: one emulator tick per SYNC the daemon sends."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import pytest

from anklebot_hil.app.session import run_emulated
from anklebot_hil.device.canopen_hardware import CanopenConfigError, CanopenHardware
from anklebot_hil.device.inproc_bus import inproc_pair
from anklebot_hil.device.profile import load_profile
from anklebot_hil.loop.clock import LockstepClock
from anklebot_hil.loop.daemon import Daemon
from firmware_sim.canopen_devices import DS402, CanopenEmulator
from firmware_sim.faults import FaultPlan

CANOPEN = "device_profiles/anklebot_canopen.toml"
DBC = "device_profiles/anklebot.toml"
RATE = 2000.0


class Rig:
    """Emulator + daemon on an in-process link, started up, stepped cycle by cycle."""

    def __init__(
        self, faults: list[str] | None = None, configure: bool = True, profile: str = CANOPEN
    ) -> None:
        prof = load_profile(profile)
        self.d_bus, self.f_bus = inproc_pair("canopen-daemon-test")
        self.emu = CanopenEmulator(
            prof, prof.can.canopen, 1, self.f_bus, seed=0, rate_hz=RATE, faults=FaultPlan.parse(faults or [])
        )
        self.daemon = Daemon(prof, self.d_bus, rate_hz=RATE, sim_link=self.emu, duration_s=30.0)
        self.hw = self.daemon.hw
        assert isinstance(self.hw, CanopenHardware)
        self.clock = LockstepClock(self.daemon.ts)
        if configure:
            self.hw.configure_lockstep(self.emu.poll)

    def step(self) -> None:
        self.emu.poll()
        t, late = self.clock.wait_next()
        self.daemon.cycle(t, late)

    def close(self) -> None:
        self.d_bus.shutdown()
        self.f_bus.shutdown()


@pytest.fixture
def rigs():
    made: list[Rig] = []
    yield lambda *a, **k: made.append(Rig(*a, **k)) or made[-1]
    for r in made:
        r.close()


def test_no_torque_before_operation_enabled(rigs) -> None:
    r = rigs()
    enabled_at = None
    for k in range(400):
        r.step()
        if r.emu.drive.state == DS402.OPERATION_ENABLED and enabled_at is None:
            enabled_at = k
        if enabled_at is None:
            assert r.hw.torque_pm == 0, f"cycle {k}: target torque {r.hw.torque_pm} before OPERATION ENABLED"
            assert r.emu.drive.tau_cmd == 0.0
    # shutdown -> switch on -> enable operation, one SYNC round trip each
    assert enabled_at is not None and enabled_at < 10
    sent = []
    for _ in range(200):
        r.step()
        sent.append(r.hw.torque_pm)
    assert sum(1 for pm in sent if pm != 0) > 150  # then the controller's torque goes out
    assert r.emu.drive.counters["rx_rpdo"] == 600


def _cycles_until_zero(r: Rig, observable: Callable[[], bool], limit: int = 2000) -> tuple[int, int]:
    """Cycles stepped until ``observable()`` and then until the torque sent is 0 (counted after it)."""
    for k in range(limit):
        r.step()
        if observable():
            for j in range(limit):
                if r.hw.torque_pm == 0 and r.daemon.tau_cmd == 0.0:
                    return k, j
                r.step()
    raise AssertionError("never observable / never zero")


@pytest.mark.parametrize(
    ("fault", "flag"),
    [
        ("drivefault:overcurrent@0.5", "FW_FAULT"),
        ("emcy:drive@0.5,code=0x3220", "FW_FAULT"),
        ("hbstop:drive@0.5", "FW_STATUS_LOST"),
        ("drop:drive_tpdo@0.5", "_MISSING"),
        ("nmtreset:force@0.5", "FW_REBOOT"),
    ],
)
def test_faults_zero_the_torque_within_two_cycles_and_latch(rigs, fault: str, flag: str) -> None:
    r = rigs([fault])
    for _ in range(900):  # 0.45 s: operation enabled, torque flowing
        r.step()
    assert r.emu.drive.state == DS402.OPERATION_ENABLED and r.hw.torque_pm != 0
    sup = r.daemon.supervisor
    _, after = _cycles_until_zero(r, lambda: bool(sup.latched))
    assert after <= 2
    names = sup.flag_names(sup.latched)
    assert any(flag in n for n in names), names
    for _ in range(200):  # latched: stays at zero
        r.step()
        assert r.hw.torque_pm == 0
    assert bool(sup.latched)


def test_emcy_code_is_kept_for_the_event_log(rigs) -> None:
    r = rigs(["emcy:drive@0.2,code=0x8611"])
    for _ in range(600):
        r.step()
    assert r.hw.last_emcy == (1, 0x8611)
    assert r.hw.emcy_log[0][1:] == (1, 0x8611)
    assert "FW_FAULT" in r.daemon.supervisor.flag_names(r.daemon.supervisor.latched)


def test_mapping_mismatch_at_configure_is_one_line(rigs) -> None:
    r = rigs(configure=False)
    # a drive whose stored TPDO1 mapping has velocity actual 0x606C where the EDS has torque actual 0x6077
    # (its power-on value: NMT reset communication does not restore the EDS's)
    r.emu.drive.od[0x1A00][3].default = 0x606C0020
    with pytest.raises(CanopenConfigError) as exc:
        r.hw.configure_lockstep(r.emu.poll)
    msg = str(exc.value)
    assert "\n" not in msg
    assert (
        "node 1" in msg
        and "0x1A00 sub 3" in msg
        and "expected 0x60770010" in msg
        and "found 0x606C0020" in msg
    )


# measured (60 s, seed 0, 2 kHz): every figure within 2 % of the DBC profile's except the SAKF in the
# passive segment (interaction 0.0729 vs 0.0685 = +6.5 %, active 0.3226 vs 0.3082 = +4.6 %)
WIDER = {("passive", "SAKF", "interaction"): 0.08, ("passive", "SAKF", "active"): 0.06}


def test_demo_tracks_like_the_dbc_profile() -> None:
    co = run_emulated(load_profile(CANOPEN), duration_s=60.0, seed=0, keep_records=False).summary
    dbc = run_emulated(load_profile(DBC), duration_s=60.0, seed=0, keep_records=False).summary
    assert co["safety"]["flags_seen"] == [] and co["frames"]["seq_gaps"] == dict.fromkeys(
        co["frames"]["seq_gaps"], 0
    )
    assert co["bus_load"]["frames"].keys() >= {"SYNC", "DRIVE_RPDO1", "DRIVE_TPDO1", "FORCE_TPDO1"}
    assert (
        co["tracking_rms_rad"].keys()
        == dbc["tracking_rms_rad"].keys()
        == {"passive", "resistive", "cooperative"}
    )
    for seg, v in dbc["tracking_rms_rad"].items():
        assert co["tracking_rms_rad"][seg]["rms_error_rad"] == pytest.approx(v["rms_error_rad"], rel=0.03), (
            seg
        )
    ref = {(e["mode"], e["estimator"], e["model"]): e["nrmse"] for e in dbc["estimators"]}
    got = {(e["mode"], e["estimator"], e["model"]): e["nrmse"] for e in co["estimators"]}
    assert got.keys() == ref.keys() and len(ref) == 24
    for key, v in ref.items():
        assert got[key] == pytest.approx(v, rel=WIDER.get(key, 0.03)), key


def test_configure_on_the_wall_clock_against_a_free_running_emulator() -> None:
    """``configure`` (the service's start-up) against the emulator in its own thread on python-can's
    ``virtual`` bus: NMT, SDO, tare and NMT start complete; a generous timeout, nothing timed tightly."""
    import threading
    import uuid

    import can

    prof = load_profile(CANOPEN)
    ch = f"co-{uuid.uuid4().hex[:8]}"
    d_bus, f_bus = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    emu = CanopenEmulator(prof, prof.can.canopen, 1, f_bus, seed=0, rate_hz=RATE)
    stop = threading.Event()
    th = threading.Thread(target=emu.run, args=(stop,), kwargs={"sync_wait_s": 0.05, "idle_hz": 200.0})
    th.start()
    try:
        daemon = Daemon(prof, d_bus, rate_hz=RATE, sim_link=emu, duration_s=1.0)
        assert daemon.wait_for_firmware(timeout_s=30.0, poll_s=0.001)
        assert daemon.hw.lifecycle.state.name == "ACTIVE"
        # the daemon's NMT start is on the bus; the emulator's thread takes it when it next runs (later
        # on a loaded host): wait for both nodes to be OPERATIONAL, generously
        deadline = time.monotonic() + 30.0
        while not (emu.drive.nmt == 5 and emu.force.nmt == 5) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert emu.drive.nmt == 5 and emu.force.nmt == 5  # OPERATIONAL
        assert emu.drive.value(0x6060) == 10
        assert emu.force.counters.get("autozero") == 1
    finally:
        stop.set()
        th.join(10.0)
        d_bus.shutdown()
        f_bus.shutdown()


@pytest.fixture(scope="module")
def emcy_session(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """3 s lockstep session on the CANopen profile, logged live by the I/O process, an over-current EMCY
    (0x2310) from the drive at 1.5 s."""
    from anklebot_hil.io.mcap_log import build_session_metadata
    from anklebot_hil.io.outputs import Outputs

    d = tmp_path_factory.mktemp("canopen-log")
    prof = load_profile(CANOPEN)
    md = build_session_metadata(prof, user=1, experiment=1, device_id="co")
    outputs = Outputs(device_id="co", log_dir=d, metadata=md)
    try:
        res = run_emulated(
            prof, experiment=1, duration_s=3.0, seed=2, outputs=outputs, faults=["emcy:drive@1.5,code=0x2310"]
        )
    finally:
        path = outputs.close()["mcap"]
    return {"records": res.records, "path": path}


def test_emcy_code_and_node_reach_the_mcap_safety_log(emcy_session: dict) -> None:
    from anklebot_hil.core.record import COL
    from anklebot_hil.io.mcap_recover import read_session_info

    info = read_session_info(emcy_session["path"], topics={"/safety"})
    events = info.topics["/safety"]
    with_emcy = [m for m in events if "emcy" in m]
    assert with_emcy, events
    first = with_emcy[0]
    assert first["emcy"] == {"code": 0x2310, "code_hex": "0x2310", "node": 1}
    assert "FW_FAULT" in first["active"] and first["severity_name"] == "stop"
    assert 1.5 <= first["t_s"] <= 1.51  # the EMCY's own cycle, not a later summary
    assert not any("emcy" in m for m in events if m["t_s"] < 1.5)
    rec = emcy_session["records"]  # the record columns it travelled through
    hit = rec[:, COL["emcy_code"]] == 0x2310
    assert hit.any() and (rec[hit, COL["emcy_node"]] == 1).all()
    assert rec[rec[:, COL["t_s"]] < 1.5, COL["emcy_code"]].max() == 0


def test_a_canopen_session_replays_bit_exact(emcy_session: dict) -> None:
    import numpy as np

    from anklebot_hil.core.record import COL
    from anklebot_hil.evaluation.replay import replay_file
    from anklebot_hil.observers import ESTIMATE_COLUMNS

    res = replay_file(emcy_session["path"])
    rec = emcy_session["records"]
    assert len(res.records) == len(rec) == 6000
    for j, c in enumerate(ESTIMATE_COLUMNS):
        assert np.array_equal(res.replayed[:, j], rec[:, COL[c]]), c
    assert all(res.identical.values())


def _with_consumer_ms(tmp_path, ms: int) -> str:
    """The CANopen profile with another ``heartbeat_consumer_ms`` (the EDS files from the package)."""
    text = Path(CANOPEN).read_text()
    assert "heartbeat_consumer_ms = 150" in text
    p = tmp_path / f"co_{ms}.toml"
    p.write_text(text.replace("heartbeat_consumer_ms = 150", f"heartbeat_consumer_ms = {ms}"))
    return str(p)


def _tap(r: Rig) -> tuple[list, list]:
    """Every frame the daemon sends / receives, with the daemon's cycle number at the time."""
    sent: list[tuple[int, int, bytes]] = []
    got: list[tuple[int, int, bytes]] = []
    send, recv = r.d_bus.send, r.d_bus.recv

    def tap_send(msg, timeout=None):  # noqa: ANN001, ANN202
        sent.append((r.daemon.cycle_no, msg.arbitration_id, bytes(msg.data)))
        return send(msg, timeout)

    def tap_recv(timeout=None):  # noqa: ANN001, ANN202
        msg = recv(timeout)
        if msg is not None:
            got.append((r.daemon.cycle_no, msg.arbitration_id, bytes(msg.data)))
        return msg

    r.d_bus.send, r.d_bus.recv = tap_send, tap_recv  # type: ignore[method-assign]
    r.hw._recv = lambda: tap_recv(0.0)  # the receive the hardware chose at construction (its poll)
    return sent, got


@pytest.mark.parametrize("consumer_ms", [150, 250])
def test_heartbeat_consumer_set_up_at_start_and_loss_latches_at_the_consumer_time(
    rigs, tmp_path, consumer_ms: int
) -> None:
    r = rigs(["hbstop:drive@0.5"], configure=False, profile=_with_consumer_ms(tmp_path, consumer_ms))
    sent, got = _tap(r)
    r.hw.configure_lockstep(r.emu.poll)
    # on the wire: SDO expedited download of 0x1017 = 100 ms to both nodes, each confirmed
    for node in (1, 2):
        assert (0x600 + node, bytes.fromhex("2b17100064000000")) in [(i, d) for _, i, d in sent]
        assert any(i == 0x580 + node and d[:4] == bytes.fromhex("60171000") for _, i, d in got)
        assert (r.emu.drive if node == 1 else r.emu.force).value(0x1017) == 100
    assert r.hw.hb_timeout == consumer_ms * 2  # cycles at 2 kHz
    sup = r.daemon.supervisor
    latched_at = None
    for _ in range(2400):
        r.step()
        if "FW_STATUS_LOST" in sup.flag_names(sup.latched):
            latched_at = r.daemon.cycle_no - 1
            break
    assert latched_at is not None
    beats = [c for c, i, _ in got if i == 0x701]
    assert beats[-1] < 1000 <= latched_at  # the last heartbeat before the stop at 0.5 s
    assert latched_at - beats[-1] == consumer_ms * 2  # exactly the configured consumer time
    assert sup.flag_names(sup.latched) == ["FW_STATUS_LOST"]  # nothing else on the way
    assert r.hw.torque_pm == 0 or r.daemon.tau_cmd == 0.0
