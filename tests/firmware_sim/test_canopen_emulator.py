"""Emulated CANopen devices (firmware_sim.canopen_devices): a CiA 402 drive and a CiA 404 force sensor.

Lockstep tests drive the nodes frame by frame over an in-process link and decode what they send with
the ``canopen`` package's own PDO maps read from the shipped EDS (deterministic physics). The
conformance test lets the ``canopen`` package's ``Network`` + ``BaseNode402`` + ``RemoteNode`` (their
threads, their SDO client, their state machine) drive the emulator over python-can's ``virtual`` bus;
there every wait is a generous timeout for something that comes.
"""

from __future__ import annotations

import json
import math
import re
import struct
import threading
import time
import uuid
from collections.abc import Callable

import can
import canopen
import pytest
from canopen.profiles.p402 import State402
from typer.testing import CliRunner

from anklebot_hil.device import resources
from anklebot_hil.device.busload import bus_load, max_rate_hz
from anklebot_hil.device.canopen_profile import (
    DEFAULT_CANOPEN_PROFILE,
    canopen_schedule,
    eds_file,
    load_canopen_profile,
)
from anklebot_hil.device.inproc_bus import inproc_pair
from anklebot_hil.device.profile import ProfileError, load_profile
from firmware_sim.__main__ import app
from firmware_sim.canopen_devices import DS402, CanopenEmulator, ds402_next, make_emulator
from firmware_sim.faults import FaultPlan
from firmware_sim.patient import PatientParams

PROFILE, SETTINGS = load_canopen_profile()
DRIVE_EDS = str(eds_file(SETTINGS.drive))
FORCE_EDS = str(eds_file(SETTINGS.force_sensor))
SW_MASK = State402.SW_MASK
ZERO = 0x6F72657A  # "zero"


def _state_of(statusword: int) -> str:
    return next(name for name, (mask, bits) in SW_MASK.items() if statusword & mask == bits)


class Lockstep:
    """The master end of an in-process link, frame by frame; what the nodes send is decoded by the
    ``canopen`` package's PDO maps (RemoteNodes on an unconnected Network fed with ``notify``)."""

    def __init__(self, faults: list[str] | None = None, rate_hz: float = 1000.0) -> None:
        self.bus, self.peer = inproc_pair("canopen-test")
        self.emu: CanopenEmulator = make_emulator(
            DEFAULT_CANOPEN_PROFILE,
            1,
            self.bus,
            rate_hz=rate_hz,
            faults=FaultPlan.parse(faults or [], seed=1),
        )
        self.net = canopen.Network()
        self.drive = canopen.RemoteNode(1, DRIVE_EDS)
        self.force = canopen.RemoteNode(2, FORCE_EDS)
        for n in (self.drive, self.force):
            self.net.add_node(n)
            n.tpdo.read(from_od=True)
        self.frames: list[tuple[int, bytes]] = []
        self.emu.start()
        self.collect()
        OPEN.append(self)

    def close(self) -> None:
        self.bus.shutdown()
        self.peer.shutdown()

    def send(self, cob_id: int, data: bytes = b"") -> None:
        self.peer.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))

    def collect(self) -> list[tuple[int, bytes]]:
        new = []
        while (m := self.peer.recv(0.0)) is not None:
            new.append((m.arbitration_id, bytes(m.data)))
            self.net.notify(m.arbitration_id, bytearray(m.data), 0.0)
        self.frames += new
        return new

    def sync(self, n: int = 1, cw: int | None = None, torque: int = 0) -> list[tuple[int, bytes]]:
        """``n`` cycles: RPDO1 (when ``cw`` is given), SYNC; returns the frames the nodes sent."""
        out = []
        for _ in range(n):
            if cw is not None:
                self.send(0x201, struct.pack("<Hh", cw, torque))
            self.send(0x80)
            assert self.emu.poll() == 1
            out += self.collect()
        return out

    def sdo_write(self, node: int, index: int, sub: int, value: int, size: int) -> bytes:
        """Expedited SDO download; returns the server's response."""
        cmd = 0x23 | ((4 - size) << 2)
        self.send(
            0x600 + node, struct.pack("<BHB", cmd, index, sub) + value.to_bytes(4, "little", signed=value < 0)
        )
        self.emu.poll()
        return next(d for c, d in self.collect() if c == 0x580 + node)

    def tpdo(self, name: str) -> int:
        return int(self.drive.tpdo[1][name].raw)

    def to_operation_enabled(self) -> None:
        self.send(0, bytes([1, 0]))  # NMT start, all nodes
        assert self.sdo_write(1, 0x6060, 0, 10, 1)[0] == 0x60
        for cw in (0x00, 0x06, 0x07, 0x0F):
            self.sync(2, cw)
        assert _state_of(self.tpdo("Statusword")) == "OPERATION ENABLED"


OPEN: list[Lockstep] = []


@pytest.fixture(autouse=True)
def _close_links():
    yield
    while OPEN:
        OPEN.pop().close()


def test_ds402_transitions_follow_the_standard_table() -> None:
    S = DS402
    assert ds402_next(S.NOT_READY_TO_SWITCH_ON, 0x0F, False) == S.SWITCH_ON_DISABLED  # 1: automatic
    assert ds402_next(S.SWITCH_ON_DISABLED, 0x0F, False) == S.SWITCH_ON_DISABLED  # needs shutdown first
    assert ds402_next(S.SWITCH_ON_DISABLED, 0x06, False) == S.READY_TO_SWITCH_ON  # 2
    assert ds402_next(S.READY_TO_SWITCH_ON, 0x07, False) == S.SWITCHED_ON  # 3
    assert ds402_next(S.SWITCHED_ON, 0x0F, False) == S.OPERATION_ENABLED  # 4
    assert ds402_next(S.OPERATION_ENABLED, 0x07, False) == S.SWITCHED_ON  # 5
    assert ds402_next(S.OPERATION_ENABLED, 0x06, False) == S.READY_TO_SWITCH_ON  # 8
    assert ds402_next(S.OPERATION_ENABLED, 0x00, False) == S.SWITCH_ON_DISABLED  # 9
    assert ds402_next(S.OPERATION_ENABLED, 0x02, False) == S.QUICK_STOP_ACTIVE  # 11
    assert ds402_next(S.QUICK_STOP_ACTIVE, 0x0F, False) == S.OPERATION_ENABLED  # 16
    assert ds402_next(S.QUICK_STOP_ACTIVE, 0x00, False) == S.SWITCH_ON_DISABLED  # 12
    assert ds402_next(S.FAULT, 0x80, False) == S.FAULT  # no edge, no reset
    assert ds402_next(S.FAULT, 0x80, True) == S.SWITCH_ON_DISABLED  # 15


def test_lockstep_torque_only_in_operation_enabled_and_moves_the_joint_its_way() -> None:
    m = Lockstep()
    assert (0x701, b"\x00") in m.frames and (0x702, b"\x00") in m.frames  # boot-up of both nodes
    m.send(0, bytes([1, 0]))
    assert m.sdo_write(1, 0x6060, 0, 10, 1)[0] == 0x60
    m.sync(2, 0x00)
    m.sync(2, 0x06)
    m.sync(2, 0x07)
    assert _state_of(m.tpdo("Statusword")) == "SWITCHED ON"
    pos0 = m.tpdo("Position actual value")
    m.sync(200, 0x07, 1600)  # 8 N m asked for, not operation enabled: refused
    assert m.emu.drive.tau_cmd == 0.0 and m.emu.plant.state.tau_motor == 0.0
    assert m.tpdo("Position actual value") == pos0
    assert abs(m.tpdo("Torque actual value")) < 40  # current-measurement noise only (0.2 N m)
    m.sync(300, 0x0F, 1600)  # +8 N m: against friction 3.8, gravity 0.8 and the 20 N m/rad foot
    assert _state_of(m.tpdo("Statusword")) == "OPERATION ENABLED"
    k = SETTINGS.drive.increments_per_rad
    pos = m.tpdo("Position actual value")
    assert pos > pos0 + 0.1 * k  # > 0.1 rad in the commanded direction
    assert pos == round(m.emu.plant.state.theta * k)  # the TPDO is the plant's angle, quantised
    assert abs(m.tpdo("Torque actual value") - 1600) < 40
    m.sync(400, 0x0F, -1600)
    assert m.tpdo("Position actual value") < pos0 - 0.1 * k
    assert m.emu.plant.state.theta < -0.1


def test_lockstep_rpdo_deadline_faults_with_emcy_and_bit7_edge_resets() -> None:
    m = Lockstep()
    m.to_operation_enabled()
    m.sync(50, 0x0F, 400)
    assert m.emu.drive.tau_cmd == pytest.approx(2.0)
    out = m.sync(19)  # SYNC goes on, RPDO1 stops: 20 ms deadline (0x1400 sub 5) at 1 kHz
    assert not [d for c, d in out if c == 0x81]
    out = m.sync(1)
    emcy = [d for c, d in out if c == 0x81]
    assert emcy and struct.unpack_from("<HB", emcy[0]) == (0x8250, 0x11)  # RPDO timeout, generic + comm
    assert m.emu.drive.tau_cmd == 0.0
    assert _state_of(m.tpdo("Statusword")) == "FAULT"
    m.sync(5, 0x0F, 400)  # commands again: still FAULT (latched)
    assert _state_of(m.tpdo("Statusword")) == "FAULT" and m.emu.drive.tau_cmd == 0.0
    out = m.sync(1, 0x8F, 400)  # bit 7 rising edge
    assert (0x81, bytes(8)) in out  # EMCY error reset
    assert _state_of(m.tpdo("Statusword")) == "SWITCH ON DISABLED"


def test_lockstep_sync_timeout_faults_with_emcy_8100() -> None:
    m = Lockstep()
    m.to_operation_enabled()
    assert m.sdo_write(1, 0x1006, 0, 2000, 4)[0] == 0x60  # SYNC every 2 ms expected: timeout 6 ms
    m.sync(10, 0x0F, 400)
    for _ in range(5):
        m.send(0x201, struct.pack("<Hh", 0x0F, 400))  # RPDOs go on, SYNC stops
        m.emu.poll()
        m.emu.tick()
    assert not [d for c, d in m.collect() if c == 0x81] and m.emu.drive.tau_cmd > 0
    m.emu.tick()
    emcy = [struct.unpack_from("<HB", d) for c, d in m.collect() if c == 0x81]
    assert emcy == [(0x8100, 0x11)] and m.emu.drive.state == DS402.FAULT and m.emu.drive.tau_cmd == 0.0


def test_lockstep_injected_drive_fault_refuses_reset_while_its_cause_lasts() -> None:
    m = Lockstep(["drivefault:overcurrent@0.1+0.1"])
    m.to_operation_enabled()
    m.sync(100 - m.emu.total_ticks, 0x0F, 400)
    out = m.sync(1, 0x0F, 400)
    emcy = [struct.unpack_from("<HB", d) for c, d in out if c == 0x81]
    assert emcy == [(0x2310, 0x03)]  # over-current: generic + current bits
    for cw in (0x00, 0x80):  # a reset edge while the cause lasts is refused
        m.sync(1, cw)
    assert _state_of(m.tpdo("Statusword")) == "FAULT"
    m.sync(205 - m.emu.total_ticks, 0x00)
    m.sync(1, 0x80)  # cause gone: the edge resets
    assert _state_of(m.tpdo("Statusword")) == "SWITCH ON DISABLED"


def test_lockstep_heartbeat_stop_nmt_reset_and_lost_tpdos() -> None:
    m = Lockstep(["hbstop:drive@0.2+0.3", "nmtreset:force@0.6", "drop:drive_tpdo@0.7+0.05"])
    m.to_operation_enabled()
    sent: dict[int, list[tuple[int, bytes]]] = {}
    while m.emu.total_ticks < 1000:
        k = m.emu.total_ticks
        sent[k] = m.sync(1, 0x0F)
    by_t = {k: [c for c, _ in fr] for k, fr in sent.items()}
    hb = [k for k, cs in by_t.items() if 0x701 in cs]
    assert [k for k in hb if k < 200] and [k for k in hb if k >= 500]  # every 100 ms (0x1017)...
    assert not [k for k in hb if 200 <= k < 500]  # ...but not while stopped
    assert [k for k, fr in sent.items() if (0x702, b"\x00") in fr] == [
        600
    ]  # the sensor's boot-up mid-session
    assert all(0x182 not in by_t[k] for k in by_t if k >= 600)  # after its reset: PRE-OPERATIONAL, no TPDO
    assert [k for k, fr in sent.items() if (0x702, bytes([127])) in fr]  # its heartbeat says so
    assert all(0x181 not in by_t[k] for k in range(700, 750)) and 0x181 in by_t[750]
    assert m.emu.force.nmt == 127 and m.emu.drive.counters["rx_rpdo"] > 0
    m.send(0, bytes([1, 2]))  # NMT start of node 2 only: TPDOs again
    assert 0x182 in [c for c, _ in m.sync(1, 0x0F)]


def test_lockstep_force_sensor_scaling_and_tare_by_sdo() -> None:
    m = Lockstep()
    m.send(0, bytes([1, 0]))
    m.sync(100)
    pv = m.force.tpdo[1][0]  # AI input PV 1, Factor 0.001 N from the EDS
    assert (pv.index, pv.subindex) == (0x6130, 1)
    assert abs(pv.phys - m.emu.force.force_n) <= 0.0005 + 1e-12  # within the 1 mN quantum
    assert abs(pv.phys) > 2.0  # the foot's weight and the tare error at rest
    bad = m.sdo_write(2, 0x6125, 1, 0x12345678, 4)
    assert bad[0] == 0x80 and struct.unpack_from("<I", bad, 4)[0] == 0x08000020
    assert m.sdo_write(2, 0x6125, 1, ZERO, 4)[0] == 0x60
    m.sync(20)
    assert abs(pv.phys) < 0.6  # 4 sigma of the 0.15 N load-cell noise
    assert abs(pv.phys - (m.emu.force.force_n - m.emu.force.values[0x6124, 1] * 1e-3)) <= 0.0005 + 1e-12


def test_lockstep_is_deterministic_and_carries_the_sim_channel() -> None:
    runs = []
    for _ in range(2):
        bus, peer = inproc_pair("det")
        sim, sim_peer = inproc_pair("det-sim")
        emu = make_emulator(DEFAULT_CANOPEN_PROFILE, 3, bus, sim_bus=sim, rate_hz=1000, seed=7)
        proto = emu.proto
        assert proto is not None
        sent, truth = [], []
        peer.send(can.Message(arbitration_id=0, data=bytes([1, 0]), is_extended_id=False))
        sim_peer.send(proto.encode("SIM_DISPLAY", theta_ref_rad=0.2, mode=2, seq=0))
        for i in range(400):
            cw = (0x00, 0x06, 0x07)[i] if i < 3 else 0x0F
            peer.send(
                can.Message(arbitration_id=0x201, data=struct.pack("<Hh", cw, 300), is_extended_id=False)
            )
            peer.send(can.Message(arbitration_id=0x80, is_extended_id=False))
            emu.poll()
            while (msg := peer.recv(0.0)) is not None:
                sent.append((msg.arbitration_id, bytes(msg.data)))
            while (msg := sim_peer.recv(0.0)) is not None:
                name, sig = proto.decode(msg)
                if name == "SIM_TRUTH_A":
                    truth.append(sig["theta_rad"])
        assert emu.theta_ref == pytest.approx(0.2) and emu.instructed_mode == 2  # SIM_DISPLAY reached it
        assert len(truth) == 400 and truth[-1] == pytest.approx(emu.plant.state.theta, abs=1e-6)
        runs.append((sent, truth))
        for b in (bus, peer, sim, sim_peer):
            b.shutdown()
    assert runs[0] == runs[1]  # same seed, same frames in: the same frames out, bit for bit


def wait_until(cond: Callable[[], object], timeout: float = 20.0, what: str = "") -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


def test_canopen_master_drives_the_emulated_devices() -> None:
    """Conformance checked by someone else's code: canopen's Network, BaseNode402 and RemoteNode."""
    ch = f"canopen-{uuid.uuid4().hex}"
    emu_bus = can.Bus(interface="virtual", channel=ch)
    quiet = PatientParams.from_profile(PROFILE, effort_noise_nm=0.0)  # the load at rest: sensor noise only
    emu = make_emulator(DEFAULT_CANOPEN_PROFILE, 1, emu_bus, rate_hz=500, patient_params=quiet)
    stop = threading.Event()
    th = threading.Thread(
        target=emu.run, args=(stop,), kwargs={"sync_wait_s": 0.05, "idle_hz": 100}, daemon=True
    )
    net = canopen.Network(can.Bus(interface="virtual", channel=ch))
    drive = canopen.BaseNode402(1, DRIVE_EDS)
    force = canopen.RemoteNode(2, FORCE_EDS)
    net.add_node(drive)
    net.add_node(force)
    for attr in ("TIMEOUT_SWITCH_STATE_FINAL", "TIMEOUT_SWITCH_STATE_SINGLE", "TIMEOUT_CHECK_TPDO"):
        setattr(drive, attr, 10.0)  # generous on a busy host
    drive.TIMEOUT_SWITCH_OP_MODE = 10.0
    for n in (drive, force):
        n.sdo.RESPONSE_TIMEOUT = 5.0
    net.connect()
    th.start()
    try:
        wait_until(lambda: drive.nmt.state == "PRE-OPERATIONAL", what="boot-up of the drive")
        wait_until(lambda: force.nmt.state == "PRE-OPERATIONAL", what="boot-up of the sensor")
        assert drive.sdo[0x1008].raw == "anklebot-hil emulated CiA 402 drive"  # segmented upload
        assert drive.sdo[0x1000].raw == 0x00020192 and drive.sdo[0x6502].raw & 0x200
        drive.tpdo.read()
        drive.tpdo[2].enabled = True  # remap by SDO: TPDO2 (velocity actual + mode display) on
        drive.tpdo[2].save()
        with pytest.raises(canopen.SdoAbortedError, match="0x06040041"):  # 0x6072 is not mappable
            drive.sdo[0x1A01][1].raw = 0x60720010
        drive.setup_402_state_machine(read_pdos=True)  # the mapping read back from the drive by SDO
        force.tpdo.read()
        assert [v.index for v in drive.tpdo[1]] == [0x6041, 0x6064, 0x6077]
        assert [v.index for v in drive.tpdo[2]] == [0x606C, 0x6061] and drive.tpdo[2].enabled
        assert [v.index for v in drive.rpdo[1]] == [0x6040, 0x6071]
        net.nmt.state = "OPERATIONAL"
        drive.rpdo[1]["Controlword"].raw = 0
        drive.rpdo[1]["Target torque"].raw = 0
        drive.rpdo[1].start(0.01)
        net.sync.start(0.01)
        assert drive.tpdo[1].wait_for_reception(20) is not None
        assert drive.nmt.wait_for_heartbeat(20) == "OPERATIONAL"
        assert force.nmt.wait_for_heartbeat(20) == "OPERATIONAL"
        # force sensor: TPDO with the EDS scaling = the emulator's load cell within 1 mN
        assert force.tpdo[1].wait_for_reception(20) is not None
        net.sync.stop()
        time.sleep(0.2)  # the last TPDO in; free-running ticks send none
        pv = force.tpdo[1][0]
        assert abs(pv.phys - emu.force.sent_force_n) <= 0.0005 + 1e-12 and abs(pv.phys) > 2.0
        force.sdo[0x6125][1].raw = ZERO  # tare by SDO
        net.sync.start(0.01)
        force.tpdo[1].wait_for_reception(20)
        force.tpdo[1].wait_for_reception(20)
        assert abs(pv.phys) < 0.6  # 4 sigma of the 0.15 N load-cell noise
        # the drive: mode, state machine, SDO reads, torque refused until operation enabled
        drive.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        assert drive.sdo[0x6060].raw == 10 and drive.sdo[0x6061].raw == 10
        assert drive.op_mode == "CYCLIC SYNCHRONOUS TORQUE"  # 0x6061 from TPDO2 now
        drive.state = "SWITCHED ON"
        assert drive.state == "SWITCHED ON"
        drive.rpdo[1]["Target torque"].raw = 1600
        for _ in range(10):
            drive.check_statusword(20)
        assert emu.drive.tau_cmd == 0.0 and abs(drive.tpdo_values[0x6077]) < 40
        drive.state = "OPERATION ENABLED"
        assert drive.state == "OPERATION ENABLED"
        assert drive.sdo[0x6041].raw & 0x6F == 0x27
        k = SETTINGS.drive.increments_per_rad
        wait_until(lambda: drive.tpdo_values[0x6064] > 0.1 * k, what="the joint moving +")
        assert drive.sdo[0x6064].raw > 0.1 * k and abs(drive.sdo[0x6077].raw - 1600) < 60
        drive.rpdo[1]["Target torque"].raw = -1600
        wait_until(lambda: drive.tpdo_values[0x6064] < -0.1 * k, what="the joint moving -")
        assert emu.plant.state.theta < -0.1
        drive.rpdo[1]["Target torque"].raw = 1600
        wait_until(lambda: drive.tpdo_values[0x606C] > 0, what="TPDO2 velocity > 0 on the way back")
        # fault: RPDO1 stops while SYNC goes on -> EMCY 0x8250 to canopen's EMCY consumer; fault reset
        drive.rpdo[1].stop()
        wait_until(lambda: any(e.code == 0x8250 for e in drive.emcy.log), what="EMCY 0x8250")
        assert drive.emcy.active and drive.emcy.active[-1].register & 0x10
        drive.check_statusword(20)
        assert drive.state == "FAULT" and emu.drive.tau_cmd == 0.0
        drive.rpdo[1]["Target torque"].raw = 0
        drive.rpdo[1].start(0.01)
        drive.reset_from_fault()
        assert drive.state == "OPERATION ENABLED"
        assert drive.emcy.log[-1].code == 0 and drive.emcy.active == []
    finally:
        stop.set()
        th.join(10)
        net.sync.stop()
        net.disconnect()
        emu_bus.shutdown()
    assert not th.is_alive()


def test_canopen_profile_is_the_same_robot_and_agrees_with_its_eds() -> None:
    prof, s = load_canopen_profile()
    dbc = load_profile()
    keep = {"name", "description", "can"}
    assert prof.model_dump(exclude=keep) == dbc.model_dump(exclude=keep)
    d = canopen.import_od(DRIVE_EDS, s.drive.node_id)
    assert d[0x608F][1].default == s.drive.encoder_increments_per_rev
    assert (
        d[0x6091][1].default / d[0x6091][2].default == s.drive.gear_ratio == prof.actuator.transmission_ratio
    )
    assert d[0x6076].default == s.drive.rated_torque_mnm and d[0x6072].default == s.drive.max_torque_per_mille
    assert s.drive.max_torque_per_mille * s.drive.joint_nm_per_mille == pytest.approx(
        prof.actuator.torque_limit_nm
    )
    assert d[0x1400][5].default == s.drive.rpdo_timeout_ms == prof.emulator.watchdog_ms
    assert d[0x1017].default == s.heartbeat_ms
    f = canopen.import_od(FORCE_EDS, s.force_sensor.node_id)
    assert f[0x6130][1].factor == s.force_sensor.newton_per_count == 10.0 ** -f[0x6132][1].default
    for name in ("anklebot_drive.eds", "anklebot_force.eds", "anklebot_canopen.toml"):
        assert (resources.DATA_DIR / name).resolve() == (
            resources.DATA_DIR / ".." / ".." / "device_profiles" / name
        ).resolve()


def test_canopen_bus_load_classic_can_carries_the_default_rate() -> None:
    sched = canopen_schedule(SETTINGS)
    load = bus_load(SETTINGS.default_rate_hz, 1_000_000, schedule=sched)
    assert load.fraction == pytest.approx((390 * 2000 + 2 * 65 * 10) / 1e6)  # 78.1 %
    assert load.fraction <= PROFILE.can.max_bus_load
    top = max_rate_hz(1_000_000, schedule=sched, limit=PROFILE.can.max_bus_load)
    assert math.floor(top) == 2047 and SETTINGS.default_rate_hz <= top


def test_canopen_profile_errors_are_one_line(tmp_path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(DEFAULT_CANOPEN_PROFILE.read_text().replace("node_id = 2", "node_id = 200"))
    with pytest.raises(ProfileError) as e:
        load_canopen_profile(bad)
    assert str(e.value).count("\n") == 0 and "can.force_sensor.node_id" in str(e.value)
    for old, new, field in (
        (
            "max_torque_per_mille = 2400",
            "max_torque_per_mille = 3000",
            "can.drive.max_torque_per_mille: 3000 = 15",
        ),
        ("gear_ratio = 20.0", "gear_ratio = 25.0", "can.drive.gear_ratio: 25 differs"),
        ("rpdo_timeout_ms = 20.0", "rpdo_timeout_ms = 0.0", "can.drive.rpdo_timeout_ms"),
    ):
        bad.write_text(DEFAULT_CANOPEN_PROFILE.read_text().replace(old, new))
        with pytest.raises(ProfileError, match=re.escape(field)) as e:
            load_canopen_profile(bad)
        assert str(e.value).count("\n") == 0
    with pytest.raises(ProfileError, match=r"can\.protocol: expected \"canopen\""):
        load_canopen_profile(resources.DEFAULT_PROFILE)


def test_cli_runs_the_canopen_devices_and_rejects_dbc_only_faults() -> None:
    ch = f"cli-co-{uuid.uuid4().hex}"
    args = ["--protocol", "canopen", "--interface", "virtual", "--channel", ch, "--duration", "0.3"]
    res = CliRunner().invoke(app, [*args, "--idle-hz", "200", "--fault", "hbstop:force@0+1"])
    assert res.exit_code == 0, res.output
    stats = json.loads(res.output.strip().splitlines()[-1])
    assert stats["counters"]["drive_tx_bootup"] == 1 and stats["nmt"] == {"drive": 127, "force": 127}
    assert stats["timing"]["free_ticks"] > 0 and stats["faults"] == ["hbstop:force@0+1"]
    res = CliRunner().invoke(app, [*args, "--fault", "drop:encoder@1"])
    assert res.exit_code == 2 and "not implemented by the canopen emulator" in res.output
    res = CliRunner().invoke(app, ["--interface", "virtual", "--channel", ch, "--fault", "nmtreset:drive@1"])
    assert res.exit_code == 2 and "not implemented by the dbc emulator" in res.output
