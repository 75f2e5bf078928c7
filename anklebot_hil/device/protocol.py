"""The anklebot CAN protocol: one DBC (``device_profiles/anklebot.dbc``), codecs compiled from it.

The DBC is the single source of truth. It is loaded once with cantools, and :class:`Protocol` caches the
cantools :class:`~cantools.database.can.Message` of every frame by name and by frame id. Encoding is
``Message.encode(signals, strict=True)`` (scaling on; strict checks the signal names and the DBC
[min|max] ranges); decoding is ``Message.decode(data, decode_choices=False)`` (scaling on, enum signals
stay ints) followed by a precomputed [min|max] check. On the hot path (positional packers, bytes
payloads) the same work is done by per-message functions generated from the DBC at start-up
(:mod:`anklebot_hil.device.codec`; tested byte-for-byte against cantools). Pure: no bus I/O besides
constructing :class:`can.Message`.

Error contract for the real-time loop:
- :meth:`Protocol.decode` raises only :class:`MalformedFrame` (``.kind`` is a :class:`MalformedKind`)
  for unknown IDs, wrong DLC, remote/error/extended frames, out-of-range values and non-bytes payloads
  (any cantools exception).
- :meth:`Protocol.encode` / :meth:`Protocol.pack` / the packers raise only :class:`EncodeFailed` (NaN,
  inf, out of range, wrong signal names or count, non-numeric values). As in cantools, a limit is
  exceeded when a value lies more than 1e-6 LSB beyond it; clamp before encoding.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import IntEnum, IntFlag, StrEnum
from pathlib import Path
from types import MappingProxyType
from typing import Any

import can
import cantools
from cantools.database.can import Database
from cantools.database.can import Message as DbcMessage

from anklebot_hil.device import dbc_codecs
from anklebot_hil.device.codec import CodecRangeError, CompiledCodec, compile_codec, signal_bounds
from anklebot_hil.device.frames import seq_delta as seq_delta  # re-exported: the frames' sequence step
from anklebot_hil.device.resources import DEFAULT_DBC

COUNTS_PER_REV = 1 << 16
"""ENCODER.angle_counts resolution (2^16 counts/rev, signed int16 = +-pi)."""

# Frames the daemon and emulator rely on, with their signals in wire order (checked against the DBC).
FRAMES: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        "FW_STATUS": ("fault_word", "state", "counter", "uptime_s"),
        "MOTOR_CMD": ("torque_setpoint_nm", "enable", "reset_faults", "seq"),
        "ENCODER": ("angle_counts", "seq"),
        "MOTOR_CURRENT": (
            "current_a",
            "enabled",
            "fault",
            "estop",
            "watchdog_tripped",
            "seq",
            "motor_counts",
        ),
        "LOAD_CELL": ("force_n", "saturated", "seq"),
        "DAEMON_HEARTBEAT": ("counter", "state"),
        "FW_HEARTBEAT": ("counter", "state"),
        "SIM_TRUTH_A": ("theta_rad", "dtheta_rad_s", "seq"),
        "SIM_TRUTH_B": ("tau_int_nm", "tau_a_nm", "seq"),
        "SIM_DISPLAY": ("theta_ref_rad", "mode", "seq"),
    }
)


class FwState(IntEnum):
    """FW_STATUS.state / FW_HEARTBEAT.state (DBC VAL_ table)."""

    BOOT = 0
    READY = 1
    ENABLED = 2
    FAULT = 3


class DaemonState(IntEnum):
    """DAEMON_HEARTBEAT.state (DBC VAL_ table)."""

    INIT = 0
    IDLE = 1
    RUNNING = 2
    FAULT = 3
    STOPPING = 4


class FaultBit(IntFlag):
    """FW_STATUS.fault_word bits (DBC comment); latched until MOTOR_CMD.reset_faults."""

    WATCHDOG = 1 << 0
    ESTOP = 1 << 1
    OVERCURRENT = 1 << 2
    ENCODER_FAULT = 1 << 3
    LOADCELL_FAULT = 1 << 4
    REBOOT = 1 << 5
    ROM_LIMIT = 1 << 6
    OVERVELOCITY = 1 << 7
    CMD_INVALID = 1 << 8
    OVERTEMP = 1 << 9
    BUS_ERROR = 1 << 10


class MalformedKind(StrEnum):
    """Why a received frame was rejected (the loop counts these per kind)."""

    UNKNOWN_ID = "unknown_id"
    DLC = "dlc"
    RANGE = "range"
    FRAME_TYPE = "frame_type"
    PAYLOAD = "payload"


class ProtocolError(Exception):
    """Base class; also raised for a DBC that does not match :data:`FRAMES`."""


class MalformedFrame(ProtocolError):
    """A received frame that cannot be trusted. Never crash on it: count it, flag it, drop it."""

    def __init__(self, kind: MalformedKind, reason: str, frame_id: int | None = None) -> None:
        super().__init__(reason)
        self.kind = kind
        self.reason = reason
        self.frame_id = frame_id


class EncodeFailed(ProtocolError):
    """A value that cannot be put on the wire (NaN, inf, out of range, unknown signal)."""


def counts_to_rad(counts: int) -> float:
    """ENCODER.angle_counts to radians (before the profile's zero offset)."""
    return counts * (2.0 * math.pi / COUNTS_PER_REV)


def rad_to_counts(theta_rad: float) -> int:
    """Radians to a wrapped signed int16 angle_counts value (emulator side)."""
    c = round(theta_rad * (COUNTS_PER_REV / (2.0 * math.pi)))
    return ((c + 0x8000) & 0xFFFF) - 0x8000


def load_dbc(path: Path | str = DEFAULT_DBC) -> Database:
    """Load the protocol DBC with cantools (strict: overlapping signals are an error)."""
    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except Exception as exc:  # cantools raises several types; re-raise one with the file named
        raise ProtocolError(f"{path}: cannot load DBC: {exc}") from exc
    assert isinstance(db, Database)
    return db


@dataclass(frozen=True, slots=True)
class FrameIds:
    """Frame IDs by name, read from the DBC (``proto.id.MOTOR_CMD``)."""

    FW_STATUS: int
    MOTOR_CMD: int
    ENCODER: int
    MOTOR_CURRENT: int
    LOAD_CELL: int
    DAEMON_HEARTBEAT: int
    FW_HEARTBEAT: int
    SIM_TRUTH_A: int
    SIM_TRUTH_B: int
    SIM_DISPLAY: int


def _range_checks(msg: DbcMessage) -> tuple[tuple[str, float, float], ...]:
    """(signal, lo, hi) for the signals whose DBC [min|max] is narrower than their raw range (decode)."""
    return tuple((s.name, *b[:2]) for s in msg.signals if (b := signal_bounds(s))[2])


def _all_bounds(msg: DbcMessage) -> tuple[tuple[float, float], ...]:
    """(lo, hi) per signal in wire order (encode)."""
    return tuple(signal_bounds(s)[:2] for s in msg.signals)


def _make_packer(msg: DbcMessage, codec: CompiledCodec | None) -> Callable[..., bytes]:
    """``pack(*signals, **signals) -> bytes`` (wire-order positionals, or keywords).

    Positional calls (the hot path) go to the codec compiled from the DBC (:mod:`.codec`: same range
    checks, same scaling and rounding as cantools, ~10x cheaper); without one, every value is checked
    against its precomputed DBC range and cantools encodes with ``strict=False``. Keyword calls use
    cantools' strict encode, which also validates the names.
    """
    names = tuple(s.name for s in msg.signals)
    bounds = tuple(zip(names, _all_bounds(msg), strict=True))
    n = len(names)
    encode = msg.encode
    frame = msg.name
    fast = codec.pack if codec is not None else None

    def pack(*args: float | int, **kwargs: float | int) -> bytes:
        if fast is not None and not kwargs and len(args) == n:
            try:
                return fast(*args)
            except CodecRangeError as exc:
                name, v, lo, hi = exc.args
                why = f"{frame}: {name} = {v!r} outside [{lo:g}, {hi:g}] or not a number"
                raise EncodeFailed(why) from None
        if len(args) + len(kwargs) != n:
            raise EncodeFailed(f"{frame}: expected {n} signals {names}, got {len(args) + len(kwargs)}")
        if not kwargs:
            values = {}
            for (name, (lo, hi)), v in zip(bounds, args, strict=True):
                if not isinstance(v, (int, float)) or not lo <= v <= hi:
                    raise EncodeFailed(f"{frame}: {name} = {v!r} outside [{lo:g}, {hi:g}] or not a number")
                values[name] = v
            try:
                return encode(values, True, False, False)  # scaling=True, padding=False, strict=False
            except Exception as exc:  # noqa: BLE001 - cantools raises several types
                raise EncodeFailed(f"{frame}: cannot encode {values}: {exc}") from None
        values = dict(zip(names, args, strict=False))
        values.update(kwargs)
        try:
            return encode(values, True, False, True)  # scaling=True, padding=False, strict=True
        except Exception as exc:  # cantools raises EncodeError, KeyError, TypeError, ValueError, ...
            raise EncodeFailed(f"{frame}: cannot encode {values}: {exc}") from None

    pack.__name__ = pack.__qualname__ = f"pack_{frame}"
    return pack


_BYTES_TYPES = (bytes, bytearray, memoryview)  # payloads the compiled codecs read; others go to cantools
_PREBUILT = vars(dbc_codecs)  # the package DBC's codecs, compiled in a mypyc build (.codec)


#: The attributes ``can.Message.__init__`` sets (python-can 4.x); :func:`to_message` sets them itself.
_MESSAGE_SLOTS = frozenset(
    ("arbitration_id", "bitrate_switch", "channel", "data", "dlc", "error_state_indicator",
     "is_error_frame", "is_extended_id", "is_fd", "is_remote_frame", "is_rx", "timestamp")
)  # fmt: skip
_new_message = can.Message.__new__


def _set_message(frame_id: int, data: bytes | bytearray, timestamp: float = 0.0) -> can.Message:
    m = _new_message(can.Message)
    m.timestamp = timestamp
    m.arbitration_id = frame_id
    m.is_extended_id = False
    m.is_remote_frame = False
    m.is_error_frame = False
    m.channel = None
    m.is_fd = False
    m.is_rx = True
    m.bitrate_switch = False
    m.error_state_indicator = False
    m.data = data if isinstance(data, bytearray) else bytearray(data)
    m.dlc = len(m.data)
    return m


def _construct_message(frame_id: int, data: bytes | bytearray, timestamp: float = 0.0) -> can.Message:
    return can.Message(timestamp=timestamp, arbitration_id=frame_id, data=data, is_extended_id=False)


def message_slots() -> frozenset[str]:
    """The attributes of python-can's ``Message`` (its ``__slots__``, without ``__weakref__``)."""
    slots = (s for c in can.Message.__mro__ for s in getattr(c, "__slots__", ()))
    return frozenset(s for s in slots if s != "__weakref__")


#: ``to_message(frame_id, data, timestamp=0.0)``: a packed payload as a classic 11-bit
#: :class:`can.Message`, what ``can.Message(timestamp=..., arbitration_id=..., data=...,
#: is_extended_id=False)`` builds. On the python-can this was written against the attributes are set
#: directly (0.4 vs 1.0 µs; the emulator sends five frames a tick); on another, the constructor.
to_message = _set_message if message_slots() == _MESSAGE_SLOTS else _construct_message


class MessagePool:
    """Preallocated classic frames per frame id, rewritten in turn instead of built for every send.

    :meth:`message` rewrites the payload and DLC of the next of ``depth`` messages of that id (about
    half the instructions of :func:`to_message`: 3.1k vs 6.0k, compiled, called from Python); an id
    without a pool gets a new message. On a zero-copy bus (:mod:`~anklebot_hil.device.inproc_bus`)
    the peer receives the object itself, so it may lag ``depth - 1`` frames of one type before the
    one it holds is rewritten: the lockstep receiver drains every cycle, and the other transports
    copy the frame (``virtual``, shared memory, SocketCAN). A sender that keeps a frame (a delayed
    one of a fault injection) takes :func:`to_message` instead. The payload is copied into the
    message's own ``bytearray`` (python-can's type: a receiver compiled with python-can's
    annotations in view checks it).
    """

    def __init__(self, lengths: Mapping[int, int], depth: int = 4) -> None:
        if depth < 1:
            raise ValueError(f"message pool depth {depth}: expected >= 1")
        self.depth = depth
        self._pools: dict[int, list[Any]] = {
            fid: [0, *(to_message(fid, bytes(n)) for _ in range(depth))] for fid, n in lengths.items()
        }

    def message(self, frame_id: int, data: bytes) -> can.Message:
        pool = self._pools.get(frame_id)
        if pool is None:
            return to_message(frame_id, data)
        i: int = pool[0] + 1
        if i > self.depth:
            i = 1
        pool[0] = i
        msg: can.Message = pool[i]
        msg.data[:] = data  # in place: python-can's type (bytearray), no new object
        msg.dlc = len(data)
        return msg


class Protocol:
    """Build once at start: cantools messages cached by name and frame id, IDs, DLCs, periods, packers.

    Hot path (per cycle): ``data = proto.packer("MOTOR_CMD")(tau, 1, 0, k & 0xFF)`` (bind the packer
    once) or ``proto.encode("MOTOR_CMD", ...)`` (returns a can.Message); ``name, sig = proto.decode(msg)``.
    """

    def __init__(
        self, db: Database | None = None, path: Path | str = DEFAULT_DBC, *, compiled: bool = True
    ) -> None:
        """``compiled=False`` keeps every frame on cantools (the reference, for tests and benchmarks)."""
        self.db: Database = db if db is not None else load_dbc(path)
        ids: dict[str, int] = {}
        self._packers: dict[str, Callable[..., bytes]] = {}
        self._by_id: dict[int, tuple[str, int, Callable[..., Any], Any, tuple[tuple[str, float, float], ...]]]
        self._by_id = {}
        self.codecs: dict[str, CompiledCodec | None] = {}
        """The codecs compiled from the DBC (None: that frame stays on cantools)."""
        lengths: dict[str, int] = {}
        periods: dict[str, float | None] = {}
        for msg in self.db.messages:
            if msg.is_extended_frame or msg.is_fd:
                raise ProtocolError(f"{msg.name}: only classic 11-bit frames are supported")
            if msg.is_multiplexed() or msg.is_container:
                raise ProtocolError(f"{msg.name}: multiplexed/container frames are not supported")
            ids[msg.name] = msg.frame_id
            lengths[msg.name] = msg.length
            periods[msg.name] = msg.cycle_time / 1000.0 if msg.cycle_time else None
            codec = compile_codec(msg, _PREBUILT) if compiled else None
            self.codecs[msg.name] = codec
            self._packers[msg.name] = _make_packer(msg, codec)
            unpack = codec.unpack if codec is not None else None
            self._by_id[msg.frame_id] = (msg.name, msg.length, msg.decode, unpack, _range_checks(msg))
        for name, wanted in FRAMES.items():
            if name not in ids:
                raise ProtocolError(f"DBC lacks frame {name}")
            have = tuple(s.name for s in self.db.get_message_by_name(name).signals)
            if have != wanted:
                raise ProtocolError(f"DBC frame {name}: signals {have}, expected {wanted}")
        self.ids: Mapping[str, int] = MappingProxyType(ids)
        self.names: Mapping[int, str] = MappingProxyType({v: k for k, v in ids.items()})
        self.lengths: Mapping[str, int] = MappingProxyType(lengths)
        self.periods_s: Mapping[str, float | None] = MappingProxyType(periods)
        """GenMsgCycleTime in s for fixed-rate frames; None for per-cycle frames."""
        self.id = FrameIds(**{name: ids[name] for name in FRAMES})

    def signals(self, name: str) -> tuple[str, ...]:
        """Signal names of a frame, in wire order (= the packer's positional arguments)."""
        return tuple(s.name for s in self.db.get_message_by_name(name).signals)

    def packer(self, name: str) -> Callable[..., bytes]:
        """``pack(*signals) -> bytes`` of a frame (positional in wire order, or keyword); bind it once."""
        return self._packers[name]

    def pack(self, name: str, **signals: float | int) -> bytes:
        """Encode signals (physical units) to payload bytes; raises :class:`EncodeFailed` only."""
        try:
            fn = self._packers[name]
        except (KeyError, TypeError):
            raise EncodeFailed(f"unknown frame {name!r}") from None
        return fn(**signals)

    def encode(self, name: str, **signals: float | int) -> can.Message:
        """Encode to a classic 11-bit :class:`can.Message`; raises :class:`EncodeFailed` only."""
        try:
            fn = self._packers[name]
        except (KeyError, TypeError):
            raise EncodeFailed(f"unknown frame {name!r}") from None
        return to_message(self.ids[name], fn(**signals))

    def decode(self, msg_or_id: Any, data: Any = None) -> tuple[str, dict[str, float | int]]:
        """Decode a received frame to ``(name, {signal: physical value})``.

        Accepts a :class:`can.Message` or ``(frame_id, data)`` (typed ``Any``: a compiled build would
        refuse a bad id, None or "0x110", with a TypeError instead of :class:`MalformedFrame`). Enum/flag
        signals come back as ints (compare with :class:`FwState`, :class:`FaultBit`, ...). Raises
        :class:`MalformedFrame` only.
        """
        if isinstance(msg_or_id, can.Message):
            # Any: python-can annotates Message.data bytearray, and senders set bytes too (compiled
            # code would check the annotation)
            m: Any = msg_or_id
            if m.is_extended_id or m.is_remote_frame or m.is_error_frame:
                raise MalformedFrame(
                    MalformedKind.FRAME_TYPE,
                    f"0x{m.arbitration_id:X}: extended/remote/error frame not in protocol",
                    m.arbitration_id,
                )
            frame_id, data = m.arbitration_id, m.data
        else:
            frame_id = msg_or_id
        try:
            name, length, decode, unpack, checks = self._by_id[frame_id]
        except (KeyError, TypeError):
            fid = frame_id if isinstance(frame_id, int) else None
            raise MalformedFrame(MalformedKind.UNKNOWN_ID, f"unknown frame id {frame_id!r}", fid) from None
        try:
            n = len(data)
        except TypeError:
            raise MalformedFrame(
                MalformedKind.PAYLOAD, f"{name}: bad payload {type(data).__name__}", frame_id
            ) from None
        if n != length:  # cantools would accept (and truncate) excess bytes
            raise MalformedFrame(
                MalformedKind.DLC, f"{name} (0x{frame_id:03X}): DLC {n} != {length}", frame_id
            )
        if unpack is not None and type(data) in _BYTES_TYPES:
            try:  # generated from the DBC: equal to cantools' decode and the checks below (tests)
                return name, unpack(data)
            except CodecRangeError as exc:
                raise _out_of_range(name, exc.args[0], exc.args[1], frame_id) from None
        else:
            try:
                sig = decode(data, False)  # decode_choices=False, scaling=True
            except Exception as exc:  # any cantools/bitstruct error: not a payload we can trust
                if isinstance(data, memoryview):  # cantools cannot reverse a memoryview: copy
                    return self.decode(frame_id, bytes(data))
                raise MalformedFrame(MalformedKind.PAYLOAD, f"{name}: bad payload: {exc}", frame_id) from None
        for key, lo, hi in checks:
            v = sig[key]
            if not lo <= v <= hi:
                raise _out_of_range(name, key, v, frame_id)
        return name, sig


def _out_of_range(name: str, key: str, value: object, frame_id: int) -> MalformedFrame:
    # value: object, not float: a compiled build would turn an int into a float (5 -> "5.0")
    return MalformedFrame(MalformedKind.RANGE, f"{name}.{key} = {value} outside its DBC range", frame_id)
