"""The ``canopen`` hardware: a CiA 402 drive and a CiA 404-style force sensor behind
:class:`~anklebot_hil.device.hardware.Hardware` (``[can] protocol = "canopen"``, docs/architecture.md).

The daemon is NMT master and SYNC producer at the loop rate. Start-up (:meth:`CanopenHardware.configure`,
or :meth:`~CanopenHardware.configure_lockstep` beside a lockstep emulator) is a short sequence of frames:
NMT reset communication, both boot-ups, SDO: producer heartbeat time 0x1017 = ``[can] heartbeat_ms`` on
both nodes, mode of operation 0x6060 = 10, the drive's and sensor's PDO mapping read back and compared
with the EDS (``canopen.import_od``), the sensor tared (0x6125 sub 1 = "zero"), NMT start. The daemon is
the heartbeat consumer of both nodes with ``[can] heartbeat_consumer_ms`` (its own 0x1016 entry: it
has no object dictionary of its own, the time is the profile's): a node whose last heartbeat is older
than that is lost, from the cycle it becomes so.

The start-up SDO transfers are this module's own expedited frames, not ``canopen``'s ``SdoClient``: the
client waits for each answer on the ``Network``'s notifier thread with a wall-clock timeout, which a
lockstep run cannot give (the emulator answers only when the loop ticks it, in simulated time); one
step per call (:meth:`~CanopenHardware.bring_up_step`) runs the same sequence both ways.
Per cycle nothing goes through the ``canopen`` package: the
RPDO (controlword 0x6040 + target torque 0x6071) and the TPDOs (statusword 0x6041, position 0x6064,
torque actual 0x6077; force 0x6130 sub 1 + status 0x6150 sub 1) use :class:`struct.Struct` codecs
compiled from the EDS mapping, packed into preallocated messages.

Mapping onto the supervisor's vocabulary (:class:`~anklebot_hil.device.hardware.Sensors`): statusword
fault -> ``state`` FAULT (FW_STATE_FAULT); EMCY codes -> ``fault_word`` bits (:data:`EMCY_BITS`, FW_FAULT,
latched until ``reset_faults``); heartbeat loss of either node -> ``status_age`` past any timeout
(FW_STATUS_LOST); a boot-up mid-session -> ``reboots`` (FW_REBOOT); another unexpected NMT state ->
:data:`NMT_STATE_BIT`; a TPDO missing after a SYNC -> the sensor's freshness (stale / gap flags).
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable
from typing import Any

import can
import canopen
from canopen.objectdictionary import ODVariable

from anklebot_hil.device.canopen_profile import CanopenSettings, eds_file
from anklebot_hil.device.hardware import HardwareSetup, Lifecycle, Sensors, receiver, register
from anklebot_hil.device.protocol import FaultBit, FwState
from anklebot_hil.device.units import Units

SYNC_ID, NMT_ID = 0x80, 0x000
NMT_OPERATIONAL, NMT_START, NMT_RESET_COMM = 5, 0x01, 0x82
MODE_CST = 10
AUTOZERO = 0x6F72657A  # "zero" (0x6125 sub 1)
# CANopen-specific fault-word bits above FaultBit's (fault_stop_mask covers all 32 bits)
UNDERVOLTAGE_BIT, FOLLOWING_ERROR_BIT, DRIVE_FAULT_BIT, NMT_STATE_BIT = 1 << 16, 1 << 17, 1 << 18, 1 << 19
EMCY_BITS = {
    0x2310: int(FaultBit.OVERCURRENT),
    0x3220: UNDERVOLTAGE_BIT,
    0x8611: FOLLOWING_ERROR_BIT,
    0x8250: int(FaultBit.WATCHDOG),  # RPDO timeout
    0x8100: int(FaultBit.WATCHDOG),  # SYNC / communication timeout
}
HB_LOST_AGE = 1 << 30  # status_age while a heartbeat is overdue (beyond any fw_status_timeout)
CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OP, CW_QUICK_STOP, CW_DISABLE_VOLTAGE, CW_FAULT_RESET = (
    0x06, 0x07, 0x0F, 0x02, 0x00, 0x80,
)  # fmt: skip
SW_FAULT = 0x0008


class CanopenConfigError(RuntimeError):
    """Start-up failed; the message is one line naming node, object, expected vs found, or what to fix."""


def ds402_state(sw: int) -> str:
    """CiA 402 state name of a statusword (masks of CiA 402-2)."""
    if sw & 0x4F == 0x08:
        return "FAULT"
    if sw & 0x4F == 0x0F:
        return "FAULT_REACTION_ACTIVE"
    if sw & 0x4F == 0x40:
        return "SWITCH_ON_DISABLED"
    if sw & 0x4F == 0x00:
        return "NOT_READY_TO_SWITCH_ON"
    return {
        0x21: "READY_TO_SWITCH_ON",
        0x23: "SWITCHED_ON",
        0x27: "OPERATION_ENABLED",
        0x07: "QUICK_STOP_ACTIVE",
    }.get(sw & 0x6F, "UNKNOWN")


def _od_value(od: canopen.ObjectDictionary, index: int, sub: int) -> int:
    obj = od[index]
    var = obj if isinstance(obj, ODVariable) else obj[sub]
    return int(var.default or 0)


def _od_var(od: canopen.ObjectDictionary, index: int, sub: int) -> ODVariable:
    obj = od[index]
    return obj if isinstance(obj, ODVariable) else obj[sub]


def pdo_mapping(od: canopen.ObjectDictionary, map_index: int) -> tuple[int, ...]:
    """The mapping entries (0xIIIISSLL) of a PDO mapping object, as the EDS defines them."""
    return tuple(_od_value(od, map_index, s) for s in range(1, _od_value(od, map_index, 0) + 1))


def pdo_codec(
    od: canopen.ObjectDictionary, entries: tuple[int, ...]
) -> tuple[struct.Struct, tuple[tuple[int, int], ...]]:
    """``struct.Struct`` of a PDO payload and its ``(index, subindex)`` keys, from mapping entries."""
    fmt, keys = "<", []
    for e in entries:
        key = (e >> 16, (e >> 8) & 0xFF)
        var = _od_var(od, *key)
        fmt += var.STRUCT_TYPES[var.data_type or 0].format.lstrip("<")
        keys.append(key)
    return struct.Struct(fmt), tuple(keys)


def _field(keys: tuple[tuple[int, int], ...], key: tuple[int, int], what: str) -> int:
    if key not in keys:
        raise CanopenConfigError(f"{what}: object 0x{key[0]:04X} sub {key[1]} not mapped in the EDS")
    return keys.index(key)


class CanopenHardware:
    """The CANopen robot on ``bus`` (the emulator's truth comes through the daemon's sim link)."""

    def __init__(self, setup: HardwareSetup) -> None:
        self.name = "canopen"
        co = getattr(setup.profile.can, "canopen", None)
        if not isinstance(co, CanopenSettings):
            raise ValueError(
                'the canopen hardware needs a profile with [can] protocol = "canopen" (load_profile)'
            )
        if setup.bus is None:
            raise ValueError("the canopen hardware needs a CAN bus")
        self.settings = co
        self.bus: can.BusABC = setup.bus
        self._recv = receiver(self.bus)  # non-blocking receive, chosen once (hardware.receiver)
        self.rate_hz = setup.rate_hz
        self.can_log = setup.can_log
        self.units = Units.of(setup.profile)
        self.sensors = Sensors()
        self.counters = self.sensors.counters
        self.lifecycle = Lifecycle(on_reset=self._request_reset)
        d, f = co.drive, co.force_sensor
        self.drive_id, self.force_id = d.node_id, f.node_id
        try:
            self.drive_od = canopen.import_od(str(eds_file(d)), d.node_id)
            self.force_od = canopen.import_od(str(eds_file(f)), f.node_id)
        except (OSError, ValueError, KeyError) as exc:
            raise CanopenConfigError(
                f"EDS: cannot read ({exc}); fix [can.drive]/[can.force_sensor] eds"
            ) from None
        self.drive_tpdo_map = pdo_mapping(self.drive_od, 0x1A00)
        self.drive_rpdo_map = pdo_mapping(self.drive_od, 0x1600)
        self.force_tpdo_map = pdo_mapping(self.force_od, 0x1A00)
        self._tpdo_d, keys = pdo_codec(self.drive_od, self.drive_tpdo_map)
        self._i_sw = _field(keys, (0x6041, 0), "drive TPDO1")
        self._i_pos = _field(keys, (0x6064, 0), "drive TPDO1")
        self._i_tq = _field(keys, (0x6077, 0), "drive TPDO1")
        self._tpdo_f, keys = pdo_codec(self.force_od, self.force_tpdo_map)
        self._i_force = _field(keys, (0x6130, 1), "force TPDO1")
        self._i_fstat = keys.index((0x6150, 1)) if (0x6150, 1) in keys else -1
        self._rpdo, keys = pdo_codec(self.drive_od, self.drive_rpdo_map)
        if keys != ((0x6040, 0), (0x6071, 0)):
            raise CanopenConfigError(
                f"drive RPDO1: mapped {keys}, expected controlword 0x6040 + target torque 0x6071"
            )
        self.id_drive_tpdo = (_od_value(self.drive_od, 0x1800, 1) & 0x7FF) or 0x180 + self.drive_id
        self.id_force_tpdo = (_od_value(self.force_od, 0x1800, 1) & 0x7FF) or 0x180 + self.force_id
        self.id_rpdo = (_od_value(self.drive_od, 0x1400, 1) & 0x7FF) or 0x200 + self.drive_id
        self.inc_per_rad = d.increments_per_rad
        self.nm_per_mille = d.joint_nm_per_mille
        self.max_pm = d.max_torque_per_mille
        self.newton_per_count = f.newton_per_count
        self.lc_nm_per_n = self.units.lc_nm_per_n
        self.nm_per_a = self.units.nm_per_a
        # the consumer heartbeat time in cycles (0: none): lost when a node's last heartbeat is this old
        self.hb_timeout = int(math.ceil(co.consumer_ms * 1e-3 * setup.rate_hz - 1e-9))
        # preallocated frames, rewritten in place (a zero-copy peer drains every cycle)
        self._sync = can.Message(arbitration_id=SYNC_ID, data=bytearray(), is_extended_id=False)
        self._rpdo_msgs = [
            can.Message(arbitration_id=self.id_rpdo, data=bytearray(self._rpdo.size), is_extended_id=False)
            for _ in range(4)
        ]
        self._rpdo_k = 0
        self.syncs = 0
        self.drive_sw = 0
        self.drive_state = "NOT_READY_TO_SWITCH_ON"
        self.controlword = 0
        self.reset_pending = False
        self.last_emcy: tuple[int, int] | None = None  # (node id, error code) of the last EMCY
        self.emcy_log: list[tuple[float, int, int]] = []  # (t, node, code): rare, for the event log
        self.torque_pm = 0  # target torque sent (per mille)
        self._hb_age = [0, 0]
        self._nmt_started = False
        # start-up sequence (frames to send, responses expected)
        self._steps = self._startup_steps()
        self._step = 0
        self._sent = False
        self._waited = 0
        self._booted: set[int] = set()
        self.config_error: str | None = None

    # ----------------------------------------------------------------- start-up
    def _startup_steps(self) -> list[tuple[Any, ...]]:
        """``("nmt", cmd)``, ``("boot",)``, ``("w", node, index, sub, value, size)``, ``("r", node, index,
        sub, expected)``, ``("sync",)``: the start-up of module doc."""
        d, f = self.drive_id, self.force_id
        hb = self.settings.heartbeat_ms
        steps: list[tuple[Any, ...]] = [("nmt", NMT_RESET_COMM), ("boot",)]
        steps += [("w", d, 0x1017, 0, hb, 2), ("w", f, 0x1017, 0, hb, 2), ("w", d, 0x6060, 0, MODE_CST, 1)]
        maps = (
            (d, 0x1A00, self.drive_tpdo_map),
            (d, 0x1600, self.drive_rpdo_map),
            (f, 0x1A00, self.force_tpdo_map),
        )
        for node, idx, entries in maps:
            steps.append(("r", node, idx, 0, len(entries)))
            steps += [("r", node, idx, s + 1, e) for s, e in enumerate(entries)]
        if self.settings.force_sensor.tare_at_start:
            steps.append(("w", f, 0x6125, 1, AUTOZERO, 4))
        steps += [("r", d, 0x6060, 0, MODE_CST), ("nmt", NMT_START), ("sync",)]
        return steps

    @property
    def configured(self) -> bool:
        return self._step >= len(self._steps)

    def bring_up_step(self, timeout_cycles: int = 500) -> bool:
        """One start-up step per call (send, or look at the answer); True when done. A failure sets
        :attr:`config_error` (one line) and raises :class:`CanopenConfigError`."""
        if self.configured:
            return True
        step = self._steps[self._step]
        kind = step[0]
        if not self._sent:
            self._sent, self._waited = True, 0
            if kind == "nmt":
                self._tx(can.Message(arbitration_id=NMT_ID, data=bytes((step[1], 0)), is_extended_id=False))
            elif kind == "w":
                _, node, idx, sub, value, size = step
                cmd = 0x23 | ((4 - size) << 2)
                data = struct.pack("<BHB", cmd, idx, sub) + int(value).to_bytes(4, "little", signed=value < 0)
                self._tx(can.Message(arbitration_id=0x600 + node, data=data, is_extended_id=False))
            elif kind == "r":
                data = struct.pack("<BHB4x", 0x40, step[2], step[3])
                self._tx(can.Message(arbitration_id=0x600 + step[1], data=data, is_extended_id=False))
            elif kind == "sync":
                self._send_rpdo_and_sync(CW_SHUTDOWN, 0)
                self._advance()
                self._nmt_started = True
                self.lifecycle.configured()
                return True
            if kind == "nmt":
                self._advance()
            return self.configured
        self._waited += 1
        while (msg := self._recv()) is not None:
            self._check_answer(step, msg)
            if not self._sent:
                break
        if self._sent and self._waited > timeout_cycles:
            what = (
                "boot-up of both nodes"
                if kind == "boot"
                else f"SDO answer of node {step[1]} 0x{step[2]:04X} sub {step[3]}"
            )
            self._fail(f"timeout waiting for the {what}: check wiring, node ids and bitrate")
        return self.configured

    def _advance(self) -> None:
        self._step += 1
        self._sent = False

    def _fail(self, why: str) -> None:
        self.config_error = f"canopen start-up: {why}"
        raise CanopenConfigError(self.config_error)

    def _check_answer(self, step: tuple[Any, ...], msg: can.Message) -> None:
        cid, data = msg.arbitration_id, bytes(msg.data)
        kind = step[0]
        if kind == "boot":
            if cid in (0x700 + self.drive_id, 0x700 + self.force_id) and data[:1] == b"\x00":
                self._booted.add(cid - 0x700)
                if len(self._booted) == 2:
                    self._advance()
            return
        if kind not in ("w", "r") or cid != 0x580 + step[1] or len(data) < 8:
            return
        node, idx, sub = step[1], step[2], step[3]
        if data[0] == 0x80:
            code = struct.unpack_from("<I", data, 4)[0]
            self._fail(f"node {node} refused SDO 0x{idx:04X} sub {sub} (abort 0x{code:08X})")
        if kind == "w":
            if data[0] != 0x60:
                self._fail(f"node {node} SDO 0x{idx:04X} sub {sub}: unexpected answer {data.hex()}")
        else:
            n = 4 - ((data[0] >> 2) & 3) if data[0] & 0x01 else 4
            found = int.from_bytes(data[4 : 4 + n], "little")
            if found != step[4]:
                obj = "mode of operation" if idx == 0x6060 else "PDO mapping"
                self._fail(
                    f"node {node} {obj} 0x{idx:04X} sub {sub}: expected 0x{step[4]:X} (EDS/profile), "
                    f"found 0x{found:X}"
                )
        self._advance()

    def configure(self, timeout_s: float, poll_s: float, stop: Callable[[], bool] | None) -> bool:
        """The start-up sequence against a device running on its own (wall clock); False on timeout or
        ``stop()``, :class:`CanopenConfigError` on a refusal or mismatch."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not (stop is not None and stop()):
            if self.bring_up_step(timeout_cycles=1 << 30):
                self.sensors.freshness.restart_ages()
                return True
            time.sleep(poll_s)
        return False

    def configure_lockstep(self, tick: Callable[[], object], max_cycles: int = 2000) -> None:
        """The start-up beside a lockstep emulator: ``tick()`` (the emulator's poll) between steps."""
        for _ in range(max_cycles):
            tick()
            if self.bring_up_step():
                return
        self._fail(f"not done after {max_cycles} steps")

    def _request_reset(self) -> None:
        self.reset_pending = True
        s = self.sensors
        s.fault_word = 0
        s.watchdog = False

    # ----------------------------------------------------------------- Hardware
    def read(self, t: float) -> Sensors:
        """Drain the bus: TPDOs, EMCY, heartbeats; then freshness and heartbeat ages."""
        s = self.sensors
        s.freshness.begin_cycle()
        if self._nmt_started:
            self._drain(t)
            s.status_age += 1
            ages = self._hb_age
            ages[0] += 1
            ages[1] += 1
            if self.hb_timeout and (ages[0] > self.hb_timeout or ages[1] > self.hb_timeout):
                s.status_age = HB_LOST_AGE
        s.freshness.end_drain()
        return s

    def _drain(self, t: float) -> None:
        s = self.sensors
        counters = self.counters
        log = self.can_log
        seq = self.syncs & 0xFF
        while True:
            msg = self._recv()
            if msg is None:
                return
            counters.received += 1
            cid = msg.arbitration_id
            data = msg.data
            if log is not None:
                log.log_rx(t, cid, data)
            if msg.is_error_frame:
                s.error_frames += 1
                continue
            if cid == self.id_drive_tpdo:
                if len(data) < self._tpdo_d.size:
                    counters.malformed += 1
                    s.malformed += 1
                    continue
                v = self._tpdo_d.unpack_from(data)
                sw = v[self._i_sw]
                self.drive_sw = sw
                s.status_age = -1
                s.drive_enabled = sw & 0x6F == 0x27
                if sw & SW_FAULT:
                    s.state = FwState.FAULT
                    s.fault_word |= DRIVE_FAULT_BIT
                else:
                    s.state = FwState.ENABLED if s.drive_enabled else FwState.READY
                if s.freshness.accept("encoder", seq):
                    s.theta = v[self._i_pos] / self.inc_per_rad
                if s.freshness.accept("current", seq):
                    tau = v[self._i_tq] * self.nm_per_mille
                    s.tau_motor_nm = tau
                    s.current_a = tau / self.nm_per_a
            elif cid == self.id_force_tpdo:
                if len(data) < self._tpdo_f.size:
                    counters.malformed += 1
                    s.malformed += 1
                    continue
                v = self._tpdo_f.unpack_from(data)
                if s.freshness.accept("load_cell", seq):
                    force = v[self._i_force] * self.newton_per_count
                    s.force_n = force
                    s.tau_lc_nm = force * self.lc_nm_per_n  # tared by the sensor at start-up
                    s.force_saturated = self._i_fstat >= 0 and bool(v[self._i_fstat] & 0x06)
            elif cid == 0x700 + self.drive_id or cid == 0x700 + self.force_id:
                self._hb_age[0 if cid == 0x700 + self.drive_id else 1] = 0
                state = data[0] if len(data) else -1
                if state == 0:
                    s.reboots += 1  # a boot-up mid-session: FW_REBOOT
                elif state != NMT_OPERATIONAL:
                    s.fault_word |= NMT_STATE_BIT
            elif cid == 0x80 + self.drive_id or cid == 0x80 + self.force_id:
                if len(data) >= 2:
                    code = data[0] | (data[1] << 8)
                    if code:
                        self._on_emcy(t, cid - 0x80, code)
                    elif s.emcy_node == cid - 0x80:  # "error reset / no error" of that node
                        s.emcy_code = s.emcy_node = 0
            else:
                counters.unknown += 1

    def _on_emcy(self, t: float, node: int, code: int) -> None:
        s = self.sensors
        s.emcy_code, s.emcy_node = code, node  # recorded: the /safety event log
        self.last_emcy = (node, code)
        if len(self.emcy_log) < 1000:
            self.emcy_log.append((t, node, code))
        if node == self.force_id:
            s.fault_word |= FaultBit.LOADCELL_FAULT
            return
        bit = EMCY_BITS.get(code, DRIVE_FAULT_BIT)
        s.fault_word |= bit
        if bit == FaultBit.WATCHDOG:
            s.watchdog = True

    def write(self, t: float, tau_cmd: float, enable: bool, theta_ref: float, mode: int) -> None:
        """The CiA 402 controlword the lifecycle asks for, the target torque (0 unless OPERATION
        ENABLED), RPDO1 then SYNC."""
        if not self._nmt_started:
            return
        sw = self.drive_sw
        st = ds402_state(sw)
        self.drive_state = st
        lc = self.lifecycle.state
        pm = 0
        if self.reset_pending:
            self.reset_pending = False
            cw = CW_FAULT_RESET if self.controlword & CW_FAULT_RESET == 0 else CW_DISABLE_VOLTAGE
        elif lc == 3:  # HwState.FAULT: a stop-level latch
            cw = CW_QUICK_STOP
        elif lc == 2 and enable:  # ACTIVE
            if st == "OPERATION_ENABLED":
                cw = CW_ENABLE_OP
                x = tau_cmd / self.nm_per_mille
                q = int(x + 0.5) if x >= 0.0 else -int(-x + 0.5)
                lim = self.max_pm
                pm = lim if q > lim else (-lim if q < -lim else q)
            elif st == "SWITCHED_ON":
                cw = CW_ENABLE_OP
            elif st == "READY_TO_SWITCH_ON":
                cw = CW_SWITCH_ON
            elif st in ("QUICK_STOP_ACTIVE", "FAULT"):
                cw = CW_DISABLE_VOLTAGE
            else:
                cw = CW_SHUTDOWN
        else:
            cw = CW_SWITCH_ON if st == "OPERATION_ENABLED" else CW_SHUTDOWN
        self._send_rpdo_and_sync(cw, pm)

    def _send_rpdo_and_sync(self, cw: int, pm: int) -> None:
        self.controlword = cw
        self.torque_pm = pm
        s = self.sensors
        s.cmd_seq = (s.cmd_seq + 1) & 0xFF
        k = self._rpdo_k = (self._rpdo_k + 1) & 3
        msg = self._rpdo_msgs[k]
        self._rpdo.pack_into(msg.data, 0, cw, pm)
        self._tx(msg)
        self._tx(self._sync)
        self.syncs += 1

    def _tx(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg, timeout=0.0)
        except can.CanError:
            self.counters.send_failures += 1
            self.sensors.send_failures += 1
            return
        self.counters.sent += 1
        if self.can_log is not None:
            self.can_log.log_tx(0.0, msg.arbitration_id, msg.data)


register("canopen", CanopenHardware)
