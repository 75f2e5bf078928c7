"""Emulated CANopen devices: the robot of :mod:`firmware_sim.firmware` behind a CiA 402 drive and a CiA 404
force sensor (docs/emulator.md, "CANopen devices"; EDS: ``device_profiles/anklebot_{drive,force}.eds``).

Same plant, patient and sensor models (:func:`~firmware_sim.firmware.build_robot`,
:func:`~firmware_sim.firmware.physics_step`); only the device front end differs. Each node is a
:class:`canopen.LocalNode` for its object dictionary (from the EDS) and its SDO server (expedited and
segmented); NMT slave, heartbeat producer, EMCY producer and the PDOs are driven by
:meth:`CanopenEmulator.tick` in emulator time (LocalNode's own heartbeat and PDO timers are wall-clock
threads, not lockstep).

One tick = one period ``Ts = 1 / rate_hz``; a SYNC (COB-ID 0x80) starts one:

1. synchronous RPDO data received since the last SYNC takes effect (controlword 0x6040, target torque 0x6071);
2. drive: watchdogs (RPDO1 deadline 0x1400 sub 5, SYNC timeout = 3 x 0x1006; fault + EMCY 0x8250 /
   0x8100), injected faults, the CiA 402 state machine on the controlword (fault reset on a 0 -> 1 edge of
   bit 7), then the torque: ``0x6071`` per mille of ``0x6076``, clipped to ``0x6072`` and the actuator limit,
   slew-limited by ``0x6087``, applied only in OPERATION ENABLED with mode 10 (cyclic synchronous torque);
3. patient + plant over ``Ts``;
4. samples: ``0x6064`` position (drive increments), ``0x606C`` velocity (inc/s), ``0x6077`` torque actual
   (the drive's current measurement, per mille), ``0x6041`` statusword; force sensor ``0x6130`` sub 1
   (counts of 10^-3 N, minus the offset 0x6124) and ``0x6150`` overload bits;
5. the TPDOs (NMT OPERATIONAL only) with the mapping read from the object dictionary (a master may remap by
   SDO), heartbeats every ``0x1017`` ms, the sim channel (SIM_TRUTH/SIM_DISPLAY of the DBC).

:meth:`CanopenEmulator.poll` (lockstep: one tick per SYNC waiting, in bus order) serves deterministic tests;
:meth:`CanopenEmulator.run` (its own thread or process) ticks on every SYNC as it arrives and free-runs at
``idle_hz`` when no SYNC came for ``sync_wait_s``, so heartbeats, watchdogs and the plant go on without a
master.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable, Iterable
from enum import IntEnum
from pathlib import Path
from typing import Any, NamedTuple
from typing import Protocol as TypingProtocol

import can
import canopen
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.canopen_profile import (
    CanopenDrive,
    CanopenForceSensor,
    CanopenSettings,
    eds_file,
    load_canopen_profile,
)
from anklebot_hil.device.profile import Profile
from anklebot_hil.device.protocol import MessagePool, Protocol, to_message
from firmware_sim.faults import ActiveFaults, Fault, FaultPlan, check_protocol
from firmware_sim.firmware import SimLinkEnd, Truth, build_robot, physics_step
from firmware_sim.patient import PatientParams
from firmware_sim.plant import PlantState

SYNC_ID = 0x80
NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 4, 5, 127
NMT_START, NMT_STOP, NMT_ENTER_PREOP, NMT_RESET_NODE, NMT_RESET_COMM = 1, 2, 0x80, 0x81, 0x82
MODE_CST = 10  # cyclic synchronous torque
AUTOZERO_SIGNATURE = 0x6F72657A  # ASCII "zero", little-endian (0x6125)
EMCY_RPDO_TIMEOUT, EMCY_SYNC_TIMEOUT, EMCY_PDO_LENGTH = 0x8250, 0x8100, 0x8210
DRIVE_FAULT_CODES = {
    "drive": 0x1000,
    "overcurrent": 0x2310,
    "undervoltage": 0x3220,
    "following_error": 0x8611,
}
_ABORT_VALUE_RANGE, _ABORT_NOT_MAPPABLE, _ABORT_PDO_LENGTH, _ABORT_CANNOT_STORE = (
    0x06090030,
    0x06040041,
    0x06040042,
    0x08000020,
)
_NO_FAULTS = ActiveFaults(())
_Key = tuple[int, int]


class DS402(IntEnum):
    """CiA 402 drive states."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


# statusword bits 0-6 of each state (bit 4 voltage enabled, bit 5 = 0 while quick stop is active)
STATUSWORD = {
    DS402.NOT_READY_TO_SWITCH_ON: 0x0000,
    DS402.SWITCH_ON_DISABLED: 0x0040,
    DS402.READY_TO_SWITCH_ON: 0x0031,
    DS402.SWITCHED_ON: 0x0033,
    DS402.OPERATION_ENABLED: 0x0037,
    DS402.QUICK_STOP_ACTIVE: 0x0017,
    DS402.FAULT_REACTION_ACTIVE: 0x001F,
    DS402.FAULT: 0x0008,
}
SW_REMOTE, SW_FOLLOWING = 0x0200, 0x1000  # bit 9 remote, bit 12 drive follows the target (CSx modes)
POWERED = (DS402.SWITCHED_ON, DS402.OPERATION_ENABLED, DS402.QUICK_STOP_ACTIVE)


def ds402_next(state: DS402, controlword: int, fault_reset_edge: bool) -> DS402:
    """The CiA 402 transition the controlword asks for (transition numbers of CiA 402-2, Fig. "state
    machine"); a fault's own cause is the caller's check. Quick stop option code 6 (stay in QUICK STOP)."""
    S = DS402
    if state == S.FAULT_REACTION_ACTIVE:
        return S.FAULT  # 14
    if state == S.FAULT:
        return S.SWITCH_ON_DISABLED if fault_reset_edge else S.FAULT  # 15
    if state == S.NOT_READY_TO_SWITCH_ON:
        return S.SWITCH_ON_DISABLED  # 1
    cw = controlword
    if not cw & 0x02:  # disable voltage: 7, 9, 10, 12
        return S.SWITCH_ON_DISABLED
    if not cw & 0x04:  # quick stop: 11 from OPERATION ENABLED, 7 / 10 otherwise
        if state == S.OPERATION_ENABLED:
            return S.QUICK_STOP_ACTIVE
        return state if state == S.QUICK_STOP_ACTIVE else S.SWITCH_ON_DISABLED
    if not cw & 0x01:  # shutdown: 2, 6, 8
        return (
            S.READY_TO_SWITCH_ON
            if state in (S.SWITCH_ON_DISABLED, S.SWITCHED_ON, S.OPERATION_ENABLED)
            else state
        )
    if not cw & 0x08:  # switch on / disable operation: 3, 5
        return S.SWITCHED_ON if state in (S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED) else state
    if state in (S.SWITCHED_ON, S.READY_TO_SWITCH_ON, S.QUICK_STOP_ACTIVE):  # enable operation: 4, 3+4, 16
        return S.OPERATION_ENABLED
    return state


def register_bits(code: int) -> int:
    """Error register 0x1001 bits of an EMCY code (CiA 301): generic, current, voltage, temperature,
    communication, device profile."""
    bits = 0x01 | {0x2: 0x02, 0x3: 0x04, 0x4: 0x08}.get(code >> 12, 0)
    if code & 0xFF00 in (0x8100, 0x8200):
        bits |= 0x10
    elif code >> 12 == 0x8:
        bits |= 0x20
    return bits


class _Stoppable(TypingProtocol):
    def is_set(self) -> bool: ...


class Pdo(NamedTuple):
    """One PDO compiled from the object dictionary: COB-ID, transmission type, event timer (ticks), the
    payload's :class:`struct.Struct` and the mapped ``(index, subindex)`` keys in order."""

    cob_id: int
    trans_type: int
    event_ticks: int
    codec: struct.Struct
    keys: tuple[_Key, ...]


class _LocalNode(canopen.LocalNode):
    """A LocalNode whose heartbeat is produced by the tick (emulator time): NmtSlave's handler of 0x1017
    would start a wall-clock send thread."""

    def __init__(self, node_id: int, eds: str) -> None:
        super().__init__(node_id, eds)
        self._write_callbacks.remove(self.nmt.on_write)


class Node:
    """CiA 301 slave of the emulator: object dictionary + SDO server (LocalNode), NMT, heartbeat, EMCY,
    PDOs compiled from the mapping objects (recompiled after an SDO write to 0x1400-0x1BFF)."""

    name = "node"
    tx_fault = ""  # fault-injection name of the node's TPDOs (faults.TX_TARGETS)

    def __init__(self, emu: CanopenEmulator, node_id: int, eds: Path) -> None:
        self.emu = emu
        self.id = node_id
        self.local = _LocalNode(node_id, str(eds))
        emu.network[node_id] = self.local  # subscribes its SDO server (dispatched by the tick, no thread)
        self.od = self.local.object_dictionary
        self.local.add_read_callback(self._on_read)
        self.local.add_write_callback(self._on_write)
        self.values: dict[_Key, int] = {}  # live process objects (read by SDO and TPDO, written by RPDO)
        self.pending: dict[_Key, int] = {}  # synchronous RPDO data waiting for the next SYNC
        self.nmt = 0
        self.error_register = 0
        self.hb_stopped = False
        self.tpdos: list[Pdo] = []
        self.rpdos: list[Pdo] = []
        self._dirty = True
        self._hb_ticks = 0
        self._hb_phase = 0
        self.counters: dict[str, int] = {}

    # ------------------------------------------------------------------------------------ OD access
    def _var(self, index: int, subindex: int = 0) -> ODVariable:
        obj = self.od[index]
        return obj if isinstance(obj, ODVariable) else obj[subindex]

    def value(self, index: int, subindex: int = 0) -> int:
        """The object's present value (live value, SDO-written value or EDS default)."""
        return int(self._var(index, subindex).decode_raw(self.local.get_data(index, subindex)))

    def _on_read(self, index: int, subindex: int, od: ODVariable) -> int | None:
        if index == 0x1001:
            return self.error_register
        return self.values.get((index, subindex))

    def _on_write(self, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
        raw = od.decode_raw(data)
        v = raw if isinstance(raw, int) else 0
        if 0x1400 <= index <= 0x1BFF:
            if index & 0x0200 and subindex > 0 and v:  # 0x16xx / 0x1Axx entry: object, subindex, bits
                self._check_mappable(v >> 16, (v >> 8) & 0xFF, v & 0xFF)
            elif index & 0x0200 and subindex == 0:
                bits = sum(self.value(index, s) & 0xFF for s in range(1, v + 1)) if v <= 8 else 65
                if bits > 64:
                    raise SdoAbortedError(_ABORT_PDO_LENGTH)
            self._dirty = True
        elif index == 0x1017:
            self._set_heartbeat(v)
        self.write_object(index, subindex, v)
        if (index, subindex) in self.values:
            self.values[index, subindex] = v

    def _check_mappable(self, index: int, subindex: int, bits: int) -> None:
        try:
            var = self._var(index, subindex)
        except KeyError:
            raise SdoAbortedError(_ABORT_NOT_MAPPABLE) from None
        if not var.pdo_mappable or len(var) != bits or bits % 8:
            raise SdoAbortedError(_ABORT_NOT_MAPPABLE)

    def write_object(self, index: int, subindex: int, value: int) -> None:
        """Device-specific reaction to an SDO write (raise :class:`SdoAbortedError` to refuse it)."""

    # ------------------------------------------------------------------------------------ PDOs
    def _compile(self, comm_base: int, map_base: int) -> list[Pdo]:
        out = []
        for n in range(4):
            if comm_base + n not in self.od:
                continue
            cob = self.value(comm_base + n, 1)
            if cob & 0x80000000:
                continue  # PDO not valid
            tt = self.value(comm_base + n, 2)
            try:
                evt = self.value(comm_base + n, 5)
            except (KeyError, SdoAbortedError):
                evt = 0
            fmt, keys = "<", []
            for s in range(1, self.value(map_base + n, 0) + 1):
                e = self.value(map_base + n, s)
                key = (e >> 16, (e >> 8) & 0xFF)
                var = self._var(*key)
                fmt += var.STRUCT_TYPES[var.data_type or 0].format.lstrip("<")
                keys.append(key)
                self.values.setdefault(key, self.value(*key))
            ticks = max(1, round(evt * 1e-3 * self.emu.rate_hz)) if evt else 0
            out.append(Pdo(cob & 0x7FF, tt, ticks, struct.Struct(fmt), tuple(keys)))
        return out

    def compile_pdos(self) -> None:
        if self._dirty:
            self._dirty = False
            self.tpdos = self._compile(0x1800, 0x1A00)
            self.rpdos = self._compile(0x1400, 0x1600)
            self.emu.routes_changed()

    def on_rpdo(self, pdo: Pdo, data: bytes | bytearray) -> None:
        if self.nmt != NMT_OPERATIONAL:
            self.count("rx_rpdo_not_operational")
            return
        if len(data) < pdo.codec.size:
            self.count("rx_rpdo_length_error")
            self.emcy(EMCY_PDO_LENGTH)
            return
        self.count("rx_rpdo")
        target = self.pending if pdo.trans_type <= 240 else self.values
        for key, v in zip(pdo.keys, pdo.codec.unpack_from(data), strict=True):
            target[key] = v
        self.on_rpdo_received()

    def on_rpdo_received(self) -> None:
        """Device hook: an RPDO was accepted."""

    def send_tpdos(self, synced: bool, k: int, af: ActiveFaults) -> None:
        if self.nmt != NMT_OPERATIONAL:
            return
        vals = self.values
        sync_n = self.emu.sync_count
        for p in self.tpdos:
            tt = p.trans_type
            if tt <= 240:
                if not synced or (tt > 1 and sync_n % tt):
                    continue
            elif not p.event_ticks or k % p.event_ticks:
                continue
            self.emu.send_pdo(self.tx_fault, p.cob_id, p.codec.pack(*[vals[key] for key in p.keys]), af)

    # ---------------------------------------------------------------------------- NMT, heartbeat, EMCY
    def _set_heartbeat(self, ms: int) -> None:
        self._hb_ticks = max(1, round(ms * 1e-3 * self.emu.rate_hz)) if ms else 0
        self._hb_phase = self.emu.total_ticks

    def boot(self) -> None:
        """Power-on / reset end: boot-up message, PRE-OPERATIONAL, heartbeat from 0x1017."""
        self.nmt = NMT_PRE_OPERATIONAL
        self._dirty = True
        self.compile_pdos()
        self._set_heartbeat(self.value(0x1017))
        self.count("tx_bootup")
        self.emu.send_raw(0x700 + self.id, b"\x00")

    def on_nmt(self, command: int) -> None:
        old = self.nmt
        if command == NMT_START:
            self.nmt = NMT_OPERATIONAL
        elif command == NMT_STOP:
            self.nmt = NMT_STOPPED
        elif command == NMT_ENTER_PREOP:
            self.nmt = NMT_PRE_OPERATIONAL
        elif command in (NMT_RESET_NODE, NMT_RESET_COMM):
            self.count("nmt_reset_node" if command == NMT_RESET_NODE else "nmt_reset_comm")
            store = self.local.data_store
            for index in list(store):
                if command == NMT_RESET_NODE or index < 0x2000:
                    del store[index]
            if command == NMT_RESET_NODE:
                self.reset_application()
            self.nmt = 0
            self.on_nmt_change(old, 0)
            self.boot()
            return
        else:
            self.count("rx_nmt_unknown")
            return
        if self.nmt != old:
            self.on_nmt_change(old, self.nmt)

    def on_nmt_change(self, old: int, new: int) -> None:
        """Device hook: the NMT state changed."""

    def reset_application(self) -> None:
        """Device hook: NMT reset node (application objects back to their defaults)."""
        self.values.clear()
        self.pending.clear()
        self.error_register = 0

    def heartbeat(self, k: int) -> None:
        n = self._hb_ticks
        if n and not self.hb_stopped and (k - self._hb_phase) % n == 0 and k > self._hb_phase:
            self.emu.send_raw(0x700 + self.id, bytes((self.nmt,)))

    def emcy(self, code: int, register: int | None = None) -> None:
        """Send an EMCY (not in STOPPED, CiA 301) and set the error register."""
        self.error_register |= register_bits(code) if register is None else register
        self.count(f"tx_emcy_{code:04x}")
        if self.nmt != NMT_STOPPED:
            self.emu.send_raw(0x80 + self.id, struct.pack("<HB5x", code, self.error_register))

    def emcy_reset(self) -> None:
        self.error_register = 0
        if self.nmt != NMT_STOPPED:
            self.emu.send_raw(0x80 + self.id, bytes(8))

    def count(self, key: str) -> None:
        self.counters[key] = self.counters.get(key, 0) + 1

    # ------------------------------------------------------------------------------------ tick hooks
    def before_physics(self, k: int, synced: bool) -> None:
        if synced and self.pending:
            self.values.update(self.pending)
            self.pending.clear()

    def sample(self, st: PlantState) -> None:
        """Device hook: sample the plant into the process objects."""


class Cia402Drive(Node):
    """CiA 402 servo drive in cyclic synchronous torque mode (module docstring, steps 1-2 and 4)."""

    name = "drive"
    tx_fault = "DRIVE_TPDO"

    def __init__(self, emu: CanopenEmulator, cfg: CanopenDrive, eds: Path) -> None:
        super().__init__(emu, cfg.node_id, eds)
        self.cfg = cfg
        self.torque_limit = emu.profile.actuator.torque_limit_nm
        self.cause: int | None = None  # EMCY code of an injected fault still present
        self.reset_application()

    def reset_application(self) -> None:
        super().reset_application()
        self.state = DS402.NOT_READY_TO_SWITCH_ON
        self._cw_prev = 0
        self.tau_cmd = 0.0
        self.rpdo_tick = -1  # -1: RPDO deadline not armed
        self.last_sync_tick = -1
        self.values.update(
            {(i, 0): 0 for i in (0x6040, 0x6041, 0x603F, 0x6060, 0x6061, 0x6064, 0x606C, 0x6071, 0x6077)}
        )
        self._read_scaling()

    def _read_scaling(self) -> None:
        self.inc_per_rad = (
            self.value(0x608F, 1)
            * self.value(0x6091, 1)
            / (self.value(0x608F, 2) * self.value(0x6091, 2) * 2.0 * math.pi)
        )
        self.nm_per_mille = self.value(0x6076) * 1e-6 * self.value(0x6091, 1) / self.value(0x6091, 2)
        self.max_per_mille = self.value(0x6072)
        self.slew_per_tick = self.value(0x6087) * self.nm_per_mille / self.emu.rate_hz
        ms = self.value(0x1400, 5)
        self.deadline_ticks = max(1, round(ms * 1e-3 * self.emu.rate_hz)) if ms else 0
        us = self.value(0x1006)
        self.sync_timeout_ticks = max(1, round(3 * us * 1e-6 * self.emu.rate_hz)) if us else 0

    def boot(self) -> None:
        super().boot()
        self._read_scaling()  # after a reset communication: 0x1400 and 0x1006 are back to their defaults

    def write_object(self, index: int, subindex: int, value: int) -> None:
        if (index == 0x6060 and value not in (0, MODE_CST)) or (index == 0x605A and value != 6):
            raise SdoAbortedError(_ABORT_VALUE_RANGE)  # modes 0 and 10; quick stop option code 6 only
        if index in (0x608F, 0x6091, 0x6076) and value <= 0:
            raise SdoAbortedError(_ABORT_VALUE_RANGE)
        if index in (0x608F, 0x6091, 0x6076, 0x6072, 0x6087, 0x1400, 0x1006):
            self.emu.after_write(self._read_scaling)

    def on_rpdo_received(self) -> None:
        self.rpdo_tick = self.emu.total_ticks

    def on_nmt_change(self, old: int, new: int) -> None:
        if old == NMT_OPERATIONAL and self.state in POWERED and self.value(0x6007) != 0:
            self.fault(EMCY_SYNC_TIMEOUT, "abort_connection")  # 0x6007: NMT left OPERATIONAL
        if new != NMT_OPERATIONAL:
            self.rpdo_tick = -1
            self.last_sync_tick = -1

    def fault(self, code: int, why: str) -> None:
        """Fault reaction: torque off now, FAULT REACTION ACTIVE -> FAULT, 0x603F and EMCY."""
        if self.state in (DS402.FAULT, DS402.FAULT_REACTION_ACTIVE):
            return
        self.count(f"fault_{why}")
        self.state = DS402.FAULT_REACTION_ACTIVE
        self.tau_cmd = 0.0
        self.values[0x603F, 0] = code
        self.emcy(code)

    def before_physics(self, k: int, synced: bool) -> None:
        super().before_physics(k, synced)
        vals = self.values
        if synced and self.nmt == NMT_OPERATIONAL:
            self.last_sync_tick = k
        if self.state in POWERED:
            if self.deadline_ticks and self.rpdo_tick >= 0 and k - self.rpdo_tick >= self.deadline_ticks:
                self.fault(EMCY_RPDO_TIMEOUT, "rpdo_timeout")
            elif (
                self.sync_timeout_ticks
                and self.last_sync_tick >= 0
                and k - self.last_sync_tick >= self.sync_timeout_ticks
            ):
                self.fault(EMCY_SYNC_TIMEOUT, "sync_timeout")
        if self.cause is not None:
            self.fault(self.cause, "injected")
        cw = vals[0x6040, 0]
        edge = bool(cw & 0x80) and not self._cw_prev & 0x80
        self._cw_prev = cw
        state = self.state
        new = ds402_next(state, cw, edge and self.cause is None)
        if state == DS402.FAULT and edge and self.cause is not None:
            self.count("fault_reset_refused")
        if state == DS402.FAULT and new != DS402.FAULT:
            vals[0x603F, 0] = 0
            self.rpdo_tick = -1
            self.emcy_reset()
        self.state = new
        mode = vals[0x6060, 0]
        vals[0x6061, 0] = mode
        if new == DS402.OPERATION_ENABLED and mode == MODE_CST:
            pm = vals[0x6071, 0]
            lim = self.max_per_mille
            target = (lim if pm > lim else (-lim if pm < -lim else pm)) * self.nm_per_mille
            tl = self.torque_limit
            target = tl if target > tl else (-tl if target < -tl else target)
        elif new == DS402.QUICK_STOP_ACTIVE:
            target = 0.0
        else:
            self.tau_cmd = 0.0
            return
        d = target - self.tau_cmd
        sl = self.slew_per_tick
        self.tau_cmd += sl if d > sl else (-sl if d < -sl else d)

    def sample(self, st: PlantState) -> None:
        vals = self.values
        k = self.inc_per_rad
        vals[0x6064, 0] = _clip_int(round(st.theta * k), 0x7FFFFFFF)
        vals[0x606C, 0] = _clip_int(round(st.dtheta * k), 0x7FFFFFFF)
        sens = self.emu.sensors
        measured = sens.motor_current(self.tau_cmd) * sens.joint_nm_per_a
        vals[0x6077, 0] = _clip_int(round(measured / self.nm_per_mille), 0x7FFF)
        sw = STATUSWORD[self.state] | (SW_REMOTE if self.nmt == NMT_OPERATIONAL else 0)
        if self.state == DS402.OPERATION_ENABLED and vals[0x6061, 0] == MODE_CST:
            sw |= SW_FOLLOWING
        vals[0x6041, 0] = sw


class ForceSensor(Node):
    """CiA 404-style force sensor on the AFO load cell: 0x6130 sub 1 = (field value - 0x6124) in counts
    of ``newton_per_count`` N; writing "zero" to 0x6125 sub 1 makes the present (50 ms averaged) field
    value the offset."""

    name = "force"
    tx_fault = "FORCE_TPDO"
    AVERAGE_S = 0.05

    def __init__(self, emu: CanopenEmulator, cfg: CanopenForceSensor, eds: Path) -> None:
        super().__init__(emu, cfg.node_id, eds)
        self.cfg = cfg
        self._alpha = 1.0 - math.exp(-1.0 / (self.AVERAGE_S * emu.rate_hz))
        self.reset_application()

    def reset_application(self) -> None:
        super().reset_application()
        self.values.update({(0x6130, 1): 0, (0x6150, 1): 0, (0x6124, 1): self.value(0x6124, 1)})
        self._fv_mean: float | None = None
        self.force_n = 0.0  # the load cell's last reading (N), before quantisation and offset
        self.sent_force_n = 0.0

    def write_object(self, index: int, subindex: int, value: int) -> None:
        if index == 0x6125:
            if value != AUTOZERO_SIGNATURE:
                raise SdoAbortedError(_ABORT_CANNOT_STORE)
            self.values[0x6124, 1] = round(self._fv_mean or 0.0)
            self.count("autozero")

    def sample(self, st: PlantState) -> None:
        f, sat = self.emu.sensors.load_cell(st.tau_int)
        self.force_n = f
        fv = round(f / self.cfg.newton_per_count)
        m = self._fv_mean
        self._fv_mean = fv if m is None else m + self._alpha * (fv - m)
        vals = self.values
        vals[0x6130, 1] = _clip_int(fv - vals[0x6124, 1], 0x7FFFFFFF)
        vals[0x6150, 1] = (0x02 if f > 0 else 0x04) if sat else 0

    def send_tpdos(self, synced: bool, k: int, af: ActiveFaults) -> None:
        if synced:
            self.sent_force_n = self.force_n
        super().send_tpdos(synced, k, af)


class CanopenEmulator:
    """The emulated robot as CANopen nodes on one python-can bus (see the module docstring).

    ``CanopenEmulator(profile, settings, user_id, bus, sim_bus=None, seed=0, rate_hz=None, faults=None)``
    with the :mod:`~anklebot_hil.device.canopen_profile` settings; the keyword arguments are
    :class:`~firmware_sim.firmware.Firmware`'s. ``start()`` sends the boot-ups; then ``poll()`` (lockstep)
    or ``run(stop)``.
    """

    def __init__(
        self,
        profile: Profile,
        settings: CanopenSettings,
        user_id: int | str,
        bus: can.BusABC,
        sim_bus: can.BusABC | None = None,
        seed: int | None = 0,
        rate_hz: float | None = None,
        faults: FaultPlan | Iterable[Fault] | None = None,
        *,
        profile_path: Path | str | None = None,
        mode: Mode = Mode.PASSIVE,
        identification_error: float | None = None,
        theta0: float = 0.0,
        patient_params: PatientParams | None = None,
        plant_seed: int | None = None,
        sim_link: SimLinkEnd | None = None,
        foot_attached: bool = True,
    ) -> None:
        rate = settings.default_rate_hz if rate_hz is None else float(rate_hz)
        if not (rate > 0 and math.isfinite(rate)):
            raise ValueError("rate_hz must be a positive finite number")
        if sim_bus is not None and sim_link is not None:
            raise ValueError("CanopenEmulator: a sim channel is sim_bus or sim_link, not both")
        self.profile = profile
        self.settings = settings
        self.rate_hz = rate
        self.dt = 1.0 / rate
        self.bus = bus
        self.sim_bus = sim_bus
        self.sim_link = sim_link
        plan = faults if isinstance(faults, FaultPlan) else FaultPlan(faults or (), seed=seed)
        check_protocol(plan.faults, "canopen")
        self.faults = plan
        self.params, self.plant, self.patient, self.sensors = build_robot(
            profile, user_id, seed, self.dt, mode=mode, identification_error=identification_error,
            theta0=theta0, patient_params=patient_params, plant_seed=plant_seed, foot_attached=foot_attached,
        )  # fmt: skip
        self.theta_ref = 0.0
        self.instructed_mode = int(mode)
        self.total_ticks = 0
        self.sync_count = 0
        self.counters: dict[str, int] = {}
        self.started = False
        self._deferred: list[Callable[[], None]] = []
        self._routes: dict[int, tuple[Node, Pdo]] = {}
        self._pool = MessagePool({})
        # a Network that is never connect()ed: no notifier thread, the tick dispatches (send_message works)
        self.network = canopen.Network(bus)
        self.drive = Cia402Drive(self, settings.drive, eds_file(settings.drive, profile_path))
        self.force = ForceSensor(self, settings.force_sensor, eds_file(settings.force_sensor, profile_path))
        self.nodes: tuple[Node, ...] = (self.drive, self.force)
        self._sdo: dict[int, Node] = {0x600 + n.id: n for n in self.nodes}
        self._active: ActiveFaults = _NO_FAULTS
        self._handled: set[Fault] = set()
        self.proto = Protocol() if sim_bus is not None else None
        if self.proto is not None:
            self._pk_a = self.proto.packer("SIM_TRUTH_A")
            self._pk_b = self.proto.packer("SIM_TRUTH_B")
            self._id_a, self._id_b = self.proto.ids["SIM_TRUTH_A"], self.proto.ids["SIM_TRUTH_B"]

    # ------------------------------------------------------------------------------------ API
    @property
    def t(self) -> float:
        return self.total_ticks * self.dt

    def start(self) -> None:
        """Power on: both nodes send their boot-up and enter PRE-OPERATIONAL."""
        self.started = True
        for n in self.nodes:
            n.boot()

    def display(self, theta_ref: float, mode: int) -> None:
        """Set what the simulated patient sees (in-process alternative to SIM_DISPLAY)."""
        self.theta_ref = float(theta_ref)
        self.instructed_mode = int(mode)

    @property
    def truth(self) -> Truth:
        s = self.plant.state
        return Truth(self.t, (self.total_ticks - 1) & 0xFF, s.theta, s.dtheta, s.ddtheta, s.tau_int, s.tau_a,
                     s.tau_motor, s.tau_friction, int(self.patient.mode), s.stuck)  # fmt: skip

    def truth_sample(self) -> tuple[float, float, float, float]:
        s = self.plant.state
        return s.theta, s.dtheta, s.tau_int, s.tau_a

    def stats(self) -> dict[str, object]:
        return {
            "ticks": self.total_ticks,
            "syncs": self.sync_count,
            "t_s": self.t,
            "drive_state": self.drive.state.name,
            "nmt": {n.name: n.nmt for n in self.nodes},
            "counters": {
                **self.counters,
                **{f"{n.name}_{k}": v for n in self.nodes for k, v in n.counters.items()},
            },
            "faults": self.faults.specs(),
            "true_parameter_factors": dict(self.params.factors),
            "torque_gain": self.sensors.torque_gain,
        }

    def poll(self) -> int:
        """Lockstep: handle every frame waiting, in order, one tick per SYNC among them; returns the ticks."""
        if not self.started:
            self.start()
        n = 0
        recv = self.bus.recv
        while True:
            try:
                msg = recv(timeout=0.0)
            except (can.CanError, OSError, ValueError):
                self._count("rx_bus_error")
                return n
            if msg is None:
                return n
            if self.dispatch(msg):
                self.tick(True)
                n += 1

    def run(
        self, stop: _Stoppable, sync_wait_s: float = 0.1, idle_hz: float | None = None
    ) -> dict[str, float]:
        """Tick on every SYNC as it arrives; after ``sync_wait_s`` without one, free-run at ``idle_hz``
        (default ``rate_hz``) until the next SYNC. Returns tick counts."""
        if not self.started:
            self.start()
        perf = time.perf_counter
        idle_dt = 1.0 / (idle_hz or self.rate_hz)
        next_free = perf() + sync_wait_s
        synced = free = 0
        recv = self.bus.recv
        while not stop.is_set():
            wait = next_free - perf()
            try:
                msg = recv(timeout=min(max(wait, 0.0), 0.05))
            except (can.CanError, OSError, ValueError):
                self._count("rx_bus_error")
                msg = None
                time.sleep(0.001)
            if msg is not None:
                if self.dispatch(msg):
                    self.tick(True)
                    synced += 1
                    next_free = perf() + sync_wait_s
                continue
            now = perf()
            if now >= next_free:
                self.tick(False)
                free += 1
                next_free = max(next_free + idle_dt, now)
        return {"sync_ticks": float(synced), "free_ticks": float(free)}

    # ------------------------------------------------------------------------------------ rx
    def routes_changed(self) -> None:
        self._routes = {p.cob_id: (n, p) for n in getattr(self, "nodes", ()) for p in n.rpdos}
        lengths = {p.cob_id: p.codec.size for n in getattr(self, "nodes", ()) for p in n.tpdos}
        self._pool = MessagePool(lengths)

    def after_write(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` once the SDO write in progress is stored (LocalNode stores after the callbacks)."""
        self._deferred.append(fn)

    def dispatch(self, msg: can.Message) -> bool:
        """Handle one frame; True for a SYNC (the caller ticks)."""
        if msg.is_error_frame or msg.is_remote_frame:
            self._count("rx_error_or_remote_frame")
            return False
        cid = msg.arbitration_id
        if cid == SYNC_ID:
            self._count("rx_sync")
            return True
        data = msg.data
        if cid == 0:
            if len(data) < 2:
                self._count("rx_nmt_malformed")
            else:
                for n in self.nodes:
                    if data[1] in (0, n.id):
                        n.on_nmt(data[0])
            return False
        route = self._routes.get(cid)
        if route is not None:
            af = self._active
            p = af.drop_rx.get("MOTOR_CMD") if af.faults else None
            if p is not None and (p >= 1.0 or self.faults.uniform() < p):
                self._count("fault_drop_rx_rpdo")
                return False
            route[0].on_rpdo(route[1], data)
            return False
        node = self._sdo.get(cid)
        if node is not None:
            if node.nmt == NMT_STOPPED:
                self._count("rx_sdo_in_stopped")
                return False
            try:
                self.network.notify(cid, data, msg.timestamp)
            except (can.CanError, OSError, ValueError):
                self._count("tx_error")
            for fn in self._deferred:
                fn()
            self._deferred.clear()
            for n in self.nodes:
                n.compile_pdos()
            return False
        self._count("rx_ignored")
        return False

    def _drain_sim(self) -> None:
        if self.sim_bus is not None and self.proto is not None:
            while True:
                try:
                    msg = self.sim_bus.recv(timeout=0.0)
                except (can.CanError, OSError, ValueError):
                    self._count("rx_sim_bus_error")
                    return
                if msg is None:
                    return
                try:
                    name, sig = self.proto.decode(msg)
                except Exception:  # MalformedFrame or worse: a malformed frame must never crash the node
                    self._count("rx_sim_malformed")
                    continue
                if name == "SIM_DISPLAY":
                    self._count("rx_sim_display")
                    self.theta_ref = float(sig["theta_ref_rad"])
                    self.instructed_mode = int(sig["mode"])
        elif self.sim_link is not None:
            shown = self.sim_link.read_display()
            if shown is not None:
                self.theta_ref, self.instructed_mode = shown[0], shown[1]

    # ------------------------------------------------------------------------------------ tick
    def tick(self, synced: bool = False) -> None:
        """One period (``synced``: started by a SYNC, so the TPDOs go out)."""
        if not self.started:
            self.start()
        k = self.total_ticks
        af = self.faults.at(k * self.dt + 1e-9) if self.faults else _NO_FAULTS
        if af is not self._active:
            self._on_faults_changed(af)
        if synced:
            self.sync_count += 1
        self._drain_sim()
        drive, force = self.drive, self.force
        drive.before_physics(k, synced)
        force.before_physics(k, synced)
        st = physics_step(
            self.plant, self.patient, self.sensors, drive.tau_cmd, self.theta_ref, self.instructed_mode
        )
        drive.sample(st)
        force.sample(st)
        if not (af.faults and af.silence):
            drive.send_tpdos(synced, k, af)
            force.send_tpdos(synced, k, af)
            drive.heartbeat(k)
            force.heartbeat(k)
        if self.proto is not None and self.sim_bus is not None:
            seq = k & 0xFF
            self._tx(
                self.sim_bus,
                to_message(self._id_a, self._pk_a(_clip(st.theta, 100.0), _clip(st.dtheta, 100.0), seq)),
            )
            self._tx(
                self.sim_bus,
                to_message(self._id_b, self._pk_b(_clip(st.tau_int, 100.0), _clip(st.tau_a, 100.0), seq)),
            )
        elif self.sim_link is not None:
            self.sim_link.write_truth(st.theta, st.dtheta, st.tau_int, st.tau_a)
        self.total_ticks = k + 1

    def _on_faults_changed(self, af: ActiveFaults) -> None:
        old = set(self._active.faults)
        self._active = af
        for f in af.faults:
            if f in old:
                continue
            self._count(f"fault_{f.kind}")
            node = self.force if f.target == "force" else self.drive
            if f.kind == "nmtreset" and f not in self._handled:
                self._handled.add(f)
                node.on_nmt(NMT_RESET_NODE)
            elif f.kind == "emcy" and f not in self._handled:
                self._handled.add(f)
                node.emcy(int(f.params["code"]))
        for n in self.nodes:
            n.hb_stopped = any(f.kind == "hbstop" and f.target == n.name for f in af.faults)
        causes = [DRIVE_FAULT_CODES[f.target] for f in af.faults if f.kind == "drivefault"]
        self.drive.cause = causes[0] if causes else None

    # ------------------------------------------------------------------------------------ tx
    def send_pdo(self, name: str, cob_id: int, data: bytes, af: ActiveFaults) -> None:
        if af.faults:
            p = af.drop_tx.get(name)
            if p is not None and (p >= 1.0 or self.faults.uniform() < p):
                self._count(f"fault_drop_tx_{name}")
                return
            dlc = af.dlc_tx.get(name)
            if dlc is not None:
                data = (data + bytes(8))[: max(0, min(8, len(data) - 1 if dlc < 0 else dlc))]
            for _ in range(1 + af.dup_tx.get(name, 0)):
                self._tx(self.bus, to_message(cob_id, data))
            return
        self._tx(self.bus, self._pool.message(cob_id, data))

    def send_raw(self, cob_id: int, data: bytes) -> None:
        if self._active.faults and self._active.silence:
            return
        self._tx(self.bus, to_message(cob_id, data))

    def _tx(self, bus: can.BusABC, msg: can.Message) -> None:
        try:
            bus.send(msg, timeout=0.0)
        except (can.CanError, OSError, ValueError):
            self._count("tx_error")

    def _count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n


def _clip(x: float, lim: float) -> float:
    return lim if x > lim else (-lim if x < -lim else x)


def _clip_int(x: int, lim: int) -> int:
    return lim if x > lim else (-lim - 1 if x < -lim - 1 else x)


def make_emulator(
    profile_path: Path | str, user_id: int | str, bus: can.BusABC, **kw: Any
) -> CanopenEmulator:
    """:class:`CanopenEmulator` of a CANopen device profile file."""
    prof, settings = load_canopen_profile(profile_path)
    return CanopenEmulator(prof, settings, user_id, bus, profile_path=profile_path, **kw)
