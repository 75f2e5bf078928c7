"""Frame reception bookkeeping: counters, per-sensor sequence numbers and freshness.

A hardware implementation decodes frames (e.g. :class:`~anklebot_hil.device.dbc_hardware.DbcHardware`);
this module decides whether a sensor frame's value may be used (:meth:`Freshness.accept`) and how old
each sensor's latest value is at the end of a cycle's drain (:meth:`Freshness.end_drain`). Plain
Python on the hot path: no allocation per frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

SENSORS = ("encoder", "current", "load_cell")
UPTIME_WRAP_S = 1 << 16  # FW_STATUS.uptime_s is 16 bits
CAN_ERR_BUSOFF = 0x40  # SocketCAN error classes (linux/can/error.h)
CAN_ERR_RESTARTED = 0x100


def seq_delta(prev: int, new: int) -> int:
    """Rolling uint8 sequence step ``(new - prev) mod 256``: 1 = next, 0 = repeat/stale, >1 = gap."""
    return (new - prev) & 0xFF


@dataclass
class FrameCounters:
    """Bus-level counters, per direction and per sensor type (all reported by :meth:`as_dict`)."""

    received: int = 0
    sent: int = 0
    malformed: int = 0
    send_failures: int = 0
    encode_failures: int = 0
    staging_failures: int = 0
    unknown: int = 0
    seq_gaps: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SENSORS, 0))
    lost: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SENSORS, 0))
    stale_cycles: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SENSORS, 0))
    duplicates: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SENSORS, 0))
    out_of_order: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SENSORS, 0))
    lost_before_loop: int = 0
    seq_gaps_before_loop: int = 0

    def mark_loop_start(self) -> None:
        """Frames lost before the loop's first cycle (kernel receive-buffer overflow while the daemon
        was starting and the firmware already sending; the backlog is drained at loop start) are
        counted apart, so ``dropped`` and ``seq_gaps`` count what the control loop itself lost."""
        self.lost_before_loop += sum(self.lost.values())
        self.seq_gaps_before_loop += sum(self.seq_gaps.values())
        for counts in (self.lost, self.seq_gaps):
            for k in counts:
                counts[k] = 0

    def as_dict(self) -> dict:
        return {
            "sent": self.sent,
            "received": self.received,
            "dropped": sum(self.lost.values()),
            "dropped_before_loop": self.lost_before_loop,
            "seq_gaps_before_loop": self.seq_gaps_before_loop,
            "malformed": self.malformed,
            "unknown_id": self.unknown,
            "send_failures": self.send_failures,
            "encode_failures": self.encode_failures,
            "staging_failures": self.staging_failures,
            "seq_gaps": dict(self.seq_gaps),
            "lost_by_type": dict(self.lost),
            "stale_cycles": dict(self.stale_cycles),
            "duplicates": dict(self.duplicates),
            "out_of_order": dict(self.out_of_order),
        }


class SensorSlot:
    """Latest value of one sensor frame type and its freshness."""

    __slots__ = ("seq", "fresh", "age", "gaps_this_cycle", "ever", "periods", "backwards", "cycle_seq")

    def __init__(self) -> None:
        self.seq = -1
        self.fresh = False
        self.age = 0  # cycles since the last new frame (counts from start-up until the first one)
        self.gaps_this_cycle = 0
        self.ever = False
        self.periods = 1  # firmware ticks between the samples used in the last two cycles
        self.cycle_seq = -1  # seq of the sample used in the previous cycle
        self.backwards = 0  # consecutive frames numbered behind the last accepted one


class Freshness:
    """Sequence numbers and ages of the sensor frames (``slots[name]`` per :data:`SENSORS`)."""

    def __init__(self, counters: FrameCounters) -> None:
        self.counters = counters
        self.slots = {name: SensorSlot() for name in SENSORS}

    def begin_cycle(self) -> None:
        for slot in self.slots.values():
            slot.fresh = False
            slot.gaps_this_cycle = 0

    def accept(self, name: str, seq: int) -> bool:
        """Sequence bookkeeping of a sensor frame; False = do not use its value.

        +1 is the normal case; a forward jump is a gap (the skipped frames are counted as lost); the
        same number again is a duplicate; a number *behind* the last one is a late frame (e.g. released
        by a delaying gateway) and is dropped so it cannot overwrite a newer value, unless three come
        in a row, which means the firmware restarted its counter (reboot): then it resynchronises.
        """
        slot = self.slots[name]
        if slot.ever:
            d = seq_delta(slot.seq, seq)
            if d == 0:
                self.counters.duplicates[name] += 1
                return False
            if d >= 128:
                slot.backwards += 1
                if slot.backwards < 3:
                    self.counters.out_of_order[name] += 1
                    return False
            elif d != 1:
                slot.gaps_this_cycle += 1
                self.counters.seq_gaps[name] += 1
                self.counters.lost[name] += d - 1
        slot.backwards = 0
        slot.ever = True
        slot.seq = seq
        slot.fresh = True
        return True

    def end_drain(self) -> None:
        """After the cycle's drain: ages, stale-cycle counts and the ticks each new sample spans."""
        stale = self.counters.stale_cycles
        for name, slot in self.slots.items():
            if slot.fresh:
                # ticks the new sample is after the previous cycle's (several if the daemon stalled
                # and drained a backlog, or frames were lost): what theta differences span
                # 0 means the uint8 counter went a whole turn (a 256-tick backlog drained in one
                # cycle): 256 periods, never 0
                slot.periods = (seq_delta(slot.cycle_seq, slot.seq) or 256) if slot.cycle_seq >= 0 else 1
                slot.cycle_seq = slot.seq
                slot.age = 0
            else:
                slot.age += 1
                if slot.ever:
                    stale[name] += 1

    def all_seen(self) -> bool:
        return all(slot.ever for slot in self.slots.values())

    def restart_ages(self) -> None:
        for slot in self.slots.values():
            slot.age = 0
