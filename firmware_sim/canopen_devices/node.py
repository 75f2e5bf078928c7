"""The CiA 301 side of an emulated CANopen device: object dictionary and SDO server
(:class:`canopen.LocalNode`), NMT slave, heartbeat and EMCY producer, and the PDOs compiled from the
mapping objects (:class:`Node`; the devices are :mod:`.drive` and :mod:`.force_sensor`)."""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING, NamedTuple

import canopen
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError

from firmware_sim.faults import ActiveFaults
from firmware_sim.plant import PlantState

if TYPE_CHECKING:
    from pathlib import Path

    from firmware_sim.canopen_devices.emulator import CanopenEmulator

SYNC_ID = 0x80
NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 4, 5, 127
NMT_START, NMT_STOP, NMT_ENTER_PREOP, NMT_RESET_NODE, NMT_RESET_COMM = 1, 2, 0x80, 0x81, 0x82
EMCY_RPDO_TIMEOUT, EMCY_SYNC_TIMEOUT, EMCY_PDO_LENGTH = 0x8250, 0x8100, 0x8210
ABORT_VALUE_RANGE, ABORT_NOT_MAPPABLE, ABORT_PDO_LENGTH, ABORT_CANNOT_STORE = (
    0x06090030,
    0x06040041,
    0x06040042,
    0x08000020,
)
NO_FAULTS = ActiveFaults(())
Key = tuple[int, int]


def register_bits(code: int) -> int:
    """Error register 0x1001 bits of an EMCY code (CiA 301): generic, current, voltage, temperature,
    communication, device profile."""
    bits = 0x01 | {0x2: 0x02, 0x3: 0x04, 0x4: 0x08}.get(code >> 12, 0)
    if code & 0xFF00 in (0x8100, 0x8200):
        bits |= 0x10
    elif code >> 12 == 0x8:
        bits |= 0x20
    return bits


class Pdo(NamedTuple):
    """One PDO compiled from the object dictionary: COB-ID, transmission type, event timer (ticks), the
    payload's :class:`struct.Struct` and the mapped ``(index, subindex)`` keys in order."""

    cob_id: int
    trans_type: int
    event_ticks: int
    codec: struct.Struct
    keys: tuple[Key, ...]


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
        self.values: dict[Key, int] = {}  # live process objects (read by SDO and TPDO, written by RPDO)
        self.pending: dict[Key, int] = {}  # synchronous RPDO data waiting for the next SYNC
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
                    raise SdoAbortedError(ABORT_PDO_LENGTH)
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
            raise SdoAbortedError(ABORT_NOT_MAPPABLE) from None
        if not var.pdo_mappable or len(var) != bits or bits % 8:
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)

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
