"""Worst-case CAN bus load of the anklebot schedule (classic CAN 2.0A and CAN FD, 11-bit IDs).

Classic CAN, worst-case bit stuffing (Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN)
schedulability analysis: refuted, revisited and revised", Real-Time Systems 35(3), 2007, Eq. 3)::

    bits(n) = g + 8n + 13 + floor((g + 8n - 1) / 4),   g = 34 (11-bit ID), 54 (29-bit ID)

g + 8n bits (SOF .. CRC) are subject to stuffing; 13 = CRC delimiter, ACK slot + delimiter, 7 EOF and
3 IFS bits are not. n = 8: 135 bits; n = 4: 95 bits.

CAN FD (ISO 11898-1:2015 frame format), standard ID, counted conservatively:

- nominal bit rate: SOF, ID(11), RRS, IDE, FDF, res, BRS = 17 bits plus their worst-case dynamic stuff
  bits floor((17 - 1) / 4) = 4; CRC delimiter, ACK, ACK delimiter, EOF(7), IFS(3) = 13 bits.
- data bit rate: ESI, DLC(4), 8n data bits, the remaining dynamic stuff bits
  floor((22 + 8n - 1) / 4) - 4 (dynamic stuffing ends with the data field), stuff count (4),
  CRC (17 bits for n <= 16, else 21) and the fixed stuff bits ceil((4 + crc) / 4) (one before the stuff
  count, then one after every 4 bits: 6 for CRC-17, 7 for CRC-21).
- n is rounded up to a valid FD payload size (0-8, 12, 16, 20, 24, 32, 48, 64).

time(frame) = nominal_bits / bitrate + data_bits / data_bitrate; load = sum(rate * time). The schedule
comes from the DBC: attribute ``HilSchedule`` (``per_cycle`` frames are sent once per control cycle at
``rate_hz``; ``periodic``/``periodic_and_on_change`` at 1000 / ``GenMsgCycleTime`` Hz; on-change extras
are rare and not counted) and ``HilBus`` (``control`` or ``sim``; the sim channel is a separate bus).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING, Any

from cantools.database.can import Database

from anklebot_hil.device.protocol import load_dbc

if TYPE_CHECKING:
    from anklebot_hil.device.profile import Can

DEFAULT_LIMIT = 0.80
FD_SIZES = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


class BusLoadError(ValueError):
    """The schedule would load the bus above the configured limit."""


@dataclass(frozen=True, slots=True)
class ScheduleEntry:
    """One frame of the schedule: sent once per control cycle, or at a fixed period."""

    name: str
    frame_id: int
    dlc: int
    per_cycle: bool
    period_s: float | None = None  # fixed-rate frames only
    bus: str = "control"

    def rate_hz(self, control_rate_hz: float) -> float:
        if self.per_cycle:
            return control_rate_hz
        assert self.period_s is not None and self.period_s > 0
        return 1.0 / self.period_s


@dataclass(frozen=True, slots=True)
class FrameLoad:
    name: str
    frame_id: int
    dlc: int
    hz: float
    nominal_bits: int  # bits at the (nominal) bit rate, incl. worst-case stuffing and IFS
    data_bits: int  # bits at the FD data bit rate (0 for classic CAN)
    frame_time_s: float
    bits_per_s: float
    fraction: float


@dataclass(frozen=True, slots=True)
class BusLoad:
    fraction: float  # bus busy time per second (0..1+), worst case
    bits_per_s: float  # transmitted bits per second (nominal + data phase)
    frames: tuple[FrameLoad, ...]
    rate_hz: float
    bitrate: int
    fd: bool
    data_bitrate: int

    def describe(self) -> str:
        kind = f"CAN FD {self.bitrate // 1000}/{self.data_bitrate // 1000} kbit/s" if self.fd else (
            f"classic CAN {self.bitrate // 1000} kbit/s"
        )  # fmt: skip
        parts = ", ".join(f"{f.name} {100 * f.fraction:.1f} %" for f in self.frames)
        return f"{100 * self.fraction:.1f} % at {self.rate_hz:g} Hz on {kind} (worst-case stuffing): {parts}"


def classic_frame_bits(dlc: int, extended: bool = False) -> int:
    """Worst-case classic CAN data frame length in bits incl. stuffing and 3-bit IFS (Davis et al. 2007)."""
    if not 0 <= dlc <= 8:
        raise ValueError(f"classic CAN DLC must be 0..8, got {dlc}")
    g = 54 if extended else 34
    return g + 8 * dlc + 13 + (g + 8 * dlc - 1) // 4


def fd_payload_size(n: int) -> int:
    """Smallest valid CAN FD payload size >= n bytes."""
    for size in FD_SIZES:
        if size >= n:
            return size
    raise ValueError(f"CAN FD payload must be <= 64 bytes, got {n}")


def fd_frame_bits(n: int) -> tuple[int, int]:
    """Worst-case CAN FD (ISO) standard-ID frame as (nominal-rate bits, data-rate bits); see module doc."""
    n = fd_payload_size(n)
    arb = 17  # SOF, 11 ID, RRS, IDE, FDF, res, BRS
    dyn = arb + 5 + 8 * n  # ... ESI, 4 DLC, data: the dynamically stuffed region
    stuff_total = (dyn - 1) // 4
    stuff_arb = (arb - 1) // 4
    crc = 17 if n <= 16 else 21
    fixed_stuff = -(-(4 + crc) // 4)
    nominal = arb + stuff_arb + 13  # + CRC delimiter, ACK, ACK delimiter, EOF, IFS
    data = 5 + 8 * n + (stuff_total - stuff_arb) + 4 + crc + fixed_stuff
    return nominal, data


def _attr(db: Database, msg: Any, name: str) -> Any:
    """A message attribute's value, resolving the DBC default and ENUM indices to strings."""
    assert db.dbc is not None  # a DBC-format database
    definition = db.dbc.attribute_definitions[name]
    attr = msg.dbc.attributes.get(name) if msg.dbc is not None else None
    value = attr.value if attr is not None else definition.default_value
    if definition.type_name == "ENUM" and isinstance(value, int):
        value = definition.choices[value]
    return value


def schedule_from_dbc(db: Database | None = None, bus: str = "control") -> tuple[ScheduleEntry, ...]:
    """The frames of one bus (``control`` or ``sim``) and their rates, from DBC attributes."""
    db = db if db is not None else load_dbc()
    out = []
    for msg in db.messages:
        if _attr(db, msg, "HilBus") != bus:
            continue
        kind = _attr(db, msg, "HilSchedule")
        if kind == "per_cycle":
            out.append(ScheduleEntry(msg.name, msg.frame_id, msg.length, True, None, bus))
        else:
            if not msg.cycle_time:
                raise ValueError(f"{msg.name}: HilSchedule {kind} needs a GenMsgCycleTime")
            out.append(ScheduleEntry(msg.name, msg.frame_id, msg.length, False, msg.cycle_time / 1000.0, bus))
    return tuple(out)


@cache
def default_schedule(bus: str = "control") -> tuple[ScheduleEntry, ...]:
    return schedule_from_dbc(load_dbc(), bus)


def bus_load(
    rate_hz: float,
    bitrate: int = 1_000_000,
    fd: bool = False,
    data_bitrate: int | None = None,
    schedule: Sequence[ScheduleEntry] | None = None,
    bus: str = "control",
) -> BusLoad:
    """Worst-case load of ``schedule`` (default: the DBC's ``bus`` frames) at control rate ``rate_hz``."""
    if rate_hz <= 0 or bitrate <= 0:
        raise ValueError("rate_hz and bitrate must be positive")
    dbr = (data_bitrate or bitrate) if fd else bitrate
    sched = default_schedule(bus) if schedule is None else tuple(schedule)
    frames = []
    for e in sched:
        if fd:
            nom, dat = fd_frame_bits(e.dlc)
            t = nom / bitrate + dat / dbr
        else:
            nom, dat = classic_frame_bits(e.dlc), 0
            t = nom / bitrate
        hz = e.rate_hz(rate_hz)
        frames.append(FrameLoad(e.name, e.frame_id, e.dlc, hz, nom, dat, t, hz * (nom + dat), hz * t))
    return BusLoad(
        fraction=sum(f.fraction for f in frames),
        bits_per_s=sum(f.bits_per_s for f in frames),
        frames=tuple(frames),
        rate_hz=float(rate_hz),
        bitrate=bitrate,
        fd=fd,
        data_bitrate=dbr,
    )


def max_rate_hz(
    bitrate: int = 1_000_000,
    fd: bool = False,
    data_bitrate: int | None = None,
    schedule: Sequence[ScheduleEntry] | None = None,
    limit: float = DEFAULT_LIMIT,
    bus: str = "control",
) -> float:
    """Highest control rate whose worst-case load stays at or below ``limit`` (load is affine in rate)."""
    a = bus_load(1.0, bitrate, fd, data_bitrate, schedule, bus)
    b = bus_load(2.0, bitrate, fd, data_bitrate, schedule, bus)
    per_hz = b.fraction - a.fraction
    fixed = a.fraction - per_hz
    return float("inf") if per_hz <= 0 else max(0.0, (limit - fixed) / per_hz)


def check_bus_load(
    rate_hz: float,
    bitrate: int = 1_000_000,
    fd: bool = False,
    data_bitrate: int | None = None,
    schedule: Sequence[ScheduleEntry] | None = None,
    limit: float = DEFAULT_LIMIT,
    bus: str = "control",
) -> BusLoad:
    """:func:`bus_load`, raising :class:`BusLoadError` when the worst case exceeds ``limit``."""
    load = bus_load(rate_hz, bitrate, fd, data_bitrate, schedule, bus)
    if load.fraction > limit:
        top = max_rate_hz(bitrate, fd, data_bitrate, schedule, limit, bus)
        raise BusLoadError(
            f"CAN bus load {load.describe()} exceeds the limit of {100 * limit:.0f} %; "
            f"max control rate for this schedule is {top:.0f} Hz "
            "(lower the rate, raise the bit rate or use CAN FD)"
        )
    return load


def check_profile_bus_load(
    can_settings: Can, rate_hz: float, bitrate: int | None = None, fd: bool | None = None
) -> BusLoad:
    """:func:`check_bus_load` for a profile's ``[can]`` settings (``bitrate``/``fd`` override them).

    The one start-up check of ``demo``, ``run`` and the emulated sessions.
    """
    schedule = None
    if can_settings.canopen is not None:  # [can] protocol = "canopen": SYNC + PDOs + heartbeats
        schedule = can_settings.canopen.bus_schedule()  # canopen_profile.CanopenSettings
    return check_bus_load(
        rate_hz,
        bitrate or can_settings.bitrate,
        schedule=schedule,
        fd=can_settings.fd if fd is None else fd,
        data_bitrate=can_settings.data_bitrate,
        limit=can_settings.max_bus_load,
    )
