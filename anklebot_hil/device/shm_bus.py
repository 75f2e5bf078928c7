"""A CAN link between two processes on one host over shared memory (emulator process <-> daemon).

``demo --realtime`` runs the emulator in its own process, so the daemon's loop does not share a GIL
with the plant (issue #11). Frames cross on one named :mod:`multiprocessing.shared_memory` block
holding two single-producer/single-consumer rings of fixed-size slots, one per direction. Each
:class:`ShmBus` is a :class:`can.BusABC`, so the same ``Daemon`` and ``Firmware`` code runs on it,
on ``virtual``, on the in-process bus and on ``socketcan``.

Block layout (little-endian)::

    ring r (0: side 0 -> side 1, 1: side 1 -> side 0) at r * ring_bytes:
      [0:8)    head  int64  frames published (written only by the producer)
      [64:72)  tail  int64  frames consumed  (written only by the consumer; own cache line)
      [128:)   capacity slots of 80 bytes:
               float64 timestamp | uint32 arbitration id | uint8 flags | uint8 dlc | uint8 length |
               pad | 64 data bytes

Publishing: the producer writes the whole slot, then stores ``head + 1`` (one aligned 8-byte store
through a ``memoryview`` cast); the consumer reads ``head`` before the slot and stores ``tail + 1``
after it has copied the frame. One writer per index, so no lock. This relies on the stores becoming
visible in program order, which x86-64 (TSO) guarantees; the CPython calls between the slot write
and the head store are no barrier on weakly ordered CPUs (ARM), where this transport would need one.

- ``send`` never blocks: a full ring (the peer stopped reading) raises :class:`can.CanOperationError`
  and counts ``tx_full`` (the daemon and the firmware count it as a lost frame);
- ``recv(0)`` is non-blocking (the loop's case); ``recv(timeout > 0)`` sleep-polls every 0.2 ms;
  python-can's ``BusABC.recv`` calls :meth:`ShmBus._recv_internal`, which also applies
  ``can_filters`` / ``set_filters`` (non-matching frames are consumed and dropped);
- the timestamp is stamped with ``time.time()`` at send (as python-can's ``virtual`` does);
- per frame, ``send`` allocates nothing (one ``struct.pack_into``), ``recv`` only the returned
  :class:`can.Message` and its data; with ``rx_pool=N`` it rewrites one of N preallocated messages
  instead (a classic 11-bit frame, the protocol's kind), so a received message is valid only until N
  more have been received. Building a ``can.Message`` costs about six times as many instructions as
  rewriting one; the daemon and the emulator, which decode a frame before they receive the next and
  keep no message, use a pool (:data:`RX_POOL`).

Ownership: :func:`create_link` makes the block and returns this process's end (side 0, which unlinks
the block on ``shutdown``) and a picklable :class:`ShmLinkSpec`; the peer (e.g. a ``spawn`` child)
calls :func:`attach_link` (side 1, which only closes its mapping). A spawned child shares its parent's
resource tracker, so attaching registers nothing new and the owner's unlink unregisters the block.
"""

from __future__ import annotations

import mmap
import secrets
import struct
import time
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Any

import can

from anklebot_hil.device.polled_bus import PolledBus

DEFAULT_CAPACITY = 1024  # slots per direction: ~0.25 s of the emulator's frames at 2 kHz
RX_POOL = 4  # received messages the daemon's and the emulator's ends rewrite in turn (module docstring)
NAME_PREFIX = "anklebot-can-"

_SLOT = struct.Struct("<dIBBBx64s")  # timestamp, id, flags, dlc, length, pad, data
_SLOT_BYTES = _SLOT.size  # 80
_HDR = struct.Struct("<dIBBB")  # what recv reads back (the data is sliced separately)
_DATA_OFF = 16
_RING_HDR = 128  # head at 0, tail at 64: on separate cache lines
_HEAD, _TAIL = 0, 8  # int64 indices (bytes 0 and 64) into a ring header's cast view

_EXT, _FD, _ERR, _RTR, _BRS, _ESI = 1, 2, 4, 8, 16, 32


@dataclass(frozen=True)
class ShmLinkSpec:
    """What the peer needs to attach (picklable): the block's name and the ring capacity."""

    name: str
    capacity: int = DEFAULT_CAPACITY


def _ring_bytes(capacity: int) -> int:
    return _RING_HDR + capacity * _SLOT_BYTES


class ShmBus(PolledBus):
    """One end of a shared-memory link; make them with :func:`create_link` / :func:`attach_link`
    (or :func:`shm_pair` for both ends in one process)."""

    def __init__(
        self,
        channel: str,
        side: int = 1,
        capacity: int = DEFAULT_CAPACITY,
        create: bool = False,
        can_filters: can.typechecking.CanFilters | None = None,
        rx_pool: int = 0,
        **kwargs: Any,
    ) -> None:
        if side not in (0, 1):
            raise ValueError(f"shm link {channel!r}: side must be 0 or 1, not {side!r}")
        if capacity < 2:
            raise ValueError(f"shm link {channel!r}: capacity must be >= 2, not {capacity!r}")
        if rx_pool < 0:
            raise ValueError(f"shm link {channel!r}: rx_pool must be >= 0, not {rx_pool!r}")
        rb = _ring_bytes(capacity)
        if create:
            self.shm = shared_memory.SharedMemory(name=channel, create=True, size=2 * rb)  # zero-filled
        else:
            self.shm = shared_memory.SharedMemory(name=channel)
            if self.shm.size < 2 * rb:
                self.shm.close()
                raise can.CanInitializationError(
                    f"shm link {channel!r}: {self.shm.size} bytes, capacity {capacity} needs {2 * rb}"
                )
        self._owner = create
        self.side = side
        self.capacity = capacity
        self.channel = channel
        self.channel_info = f"shm {channel} side {side}"
        self.tx_full = 0  # sends refused because the peer's ring was full
        buf = self.shm.buf
        assert buf is not None
        # every page of both rings mapped here, not by the loop's first frames through them (80 minor
        # faults in its first 0.2 s; docs/hot-path.md, "The pieces"): the creator writes the zeros the
        # kernel gave it, the peer (frames may already be in flight) reads one byte of each page
        if create:
            buf[: 2 * rb] = bytes(2 * rb)
        else:
            bytes(buf[0 : 2 * rb : mmap.PAGESIZE])
        tx_off, rx_off = (0, rb) if side == 0 else (rb, 0)
        # int64 views of the two ring headers (8-byte aligned: the block is page-aligned)
        self._hdr_mv = [buf[tx_off : tx_off + _RING_HDR], buf[rx_off : rx_off + _RING_HDR]]
        self._tx_idx = self._hdr_mv[0].cast("q")
        self._rx_idx = self._hdr_mv[1].cast("q")
        self._buf: memoryview = buf
        self._tx_slots = tx_off + _RING_HDR
        self._rx_slots = rx_off + _RING_HDR
        self._tx_head = int(self._tx_idx[_HEAD])  # this side is the only writer of these two
        self._rx_tail = int(self._rx_idx[_TAIL])
        # the classic frames recv rewrites in turn (rx_pool > 0): only timestamp, id, dlc and data change
        self._rx_pool = [
            can.Message(is_extended_id=False, channel=channel, is_rx=True) for _ in range(rx_pool)
        ]
        self._rx_next = 0
        self._open = True
        self._filtering = False  # set by _apply_filters (python-can's set_filters hook)
        super().__init__(channel, can_filters=can_filters, **kwargs)

    # ------------------------------------------------------------------------------------------ tx
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Publish ``msg`` to the peer; never blocks (``timeout`` is ignored)."""
        if not self._open:
            raise can.CanOperationError(f"{self.channel_info}: bus closed")
        h = self._tx_head
        if h - self._tx_idx[_TAIL] >= self.capacity:  # tail: what the peer has consumed
            self.tx_full += 1
            raise can.CanOperationError(f"{self.channel_info}: peer ring full ({self.capacity} frames)")
        data = msg.data
        n = len(data)
        if n > 64:
            raise can.CanOperationError(f"{self.channel_info}: {n} data bytes (at most 64)")
        flags = (
            (_EXT if msg.is_extended_id else 0)
            | (_FD if msg.is_fd else 0)
            | (_ERR if msg.is_error_frame else 0)
            | (_RTR if msg.is_remote_frame else 0)
            | (_BRS if msg.bitrate_switch else 0)
            | (_ESI if msg.error_state_indicator else 0)
        )
        _SLOT.pack_into(
            self._buf,
            self._tx_slots + (h % self.capacity) * _SLOT_BYTES,
            time.time(),
            msg.arbitration_id,
            flags,
            msg.dlc & 0xFF,
            n,
            data,
        )
        self._tx_head = h + 1
        self._tx_idx[_HEAD] = h + 1  # publish: after the slot is complete

    # ------------------------------------------------------------------------------------------ rx
    def _pop(self) -> can.Message | None:
        t = self._rx_tail
        if self._rx_idx[_HEAD] == t:  # nothing new from the peer
            return None
        off = self._rx_slots + (t % self.capacity) * _SLOT_BYTES
        ts, arb, flags, dlc, n = _HDR.unpack_from(self._buf, off)
        data = bytearray(self._buf[off + _DATA_OFF : off + _DATA_OFF + n])
        self._rx_tail = t + 1
        self._rx_idx[_TAIL] = t + 1  # the slot may now be rewritten
        if not flags and self._rx_pool:  # a classic 11-bit frame into the next pooled message
            i = self._rx_next
            self._rx_next = (i + 1) % len(self._rx_pool)
            m = self._rx_pool[i]
            m.timestamp = ts
            m.arbitration_id = arb
            m.dlc = dlc
            m.data = data
            return m
        if not flags:  # the protocol's frames (classic, 11-bit): fewer keywords, same Message
            return can.Message(
                timestamp=ts, arbitration_id=arb, is_extended_id=False, channel=self.channel, dlc=dlc,
                data=data, is_rx=True,
            )  # fmt: skip
        return can.Message(
            timestamp=ts,
            arbitration_id=arb,
            is_extended_id=bool(flags & _EXT),
            is_remote_frame=bool(flags & _RTR),
            is_error_frame=bool(flags & _ERR),
            channel=self.channel,
            dlc=dlc,
            data=data,
            is_fd=bool(flags & _FD),
            is_rx=True,
            bitrate_switch=bool(flags & _BRS),
            error_state_indicator=bool(flags & _ESI),
        )

    def poll(self) -> can.Message | None:
        """The next frame passing the filters, or None, never waiting: ``recv(0)`` without python-can's
        per-call timestamp and log call (the loop's drain calls it several times a cycle)."""
        if self._open and self._rx_idx[_HEAD] == self._rx_tail:
            return None
        return self._recv_internal(0.0)[0]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """Next frame passing the filters (the others are consumed and dropped) or None;
        ``timeout=0`` never waits, a longer one sleep-polls every 0.2 ms."""
        if self._open and self._rx_idx[_HEAD] == self._rx_tail and timeout == 0:
            return None, True  # the loop's most frequent call: the ring is drained
        return self._wait_recv(timeout)

    def pending(self) -> int:
        """Frames from the peer not read yet."""
        return int(self._rx_idx[_HEAD]) - self._rx_tail

    # ------------------------------------------------------------------------------------ lifetime
    def shutdown(self) -> None:
        """Close the mapping; the creating side also unlinks the block. Safe to call twice."""
        if self._open:
            self._open = False
            self._tx_idx.release()
            self._rx_idx.release()
            for mv in self._hdr_mv:
                mv.release()
            del self._buf
            self.shm.close()
            if self._owner:
                self.shm.unlink()
        super().shutdown()


def create_link(
    capacity: int = DEFAULT_CAPACITY, name: str | None = None, rx_pool: int = 0
) -> tuple[ShmBus, ShmLinkSpec]:
    """Create a link; returns this process's end (side 0, owns the block) and the peer's spec.
    ``rx_pool``: this end's pool of received messages (:class:`ShmBus`, 0 = a new one per frame)."""
    name = name or NAME_PREFIX + secrets.token_hex(6)
    bus = ShmBus(name, side=0, capacity=capacity, create=True, rx_pool=rx_pool)
    return bus, ShmLinkSpec(name, capacity)


def attach_link(
    spec: ShmLinkSpec, can_filters: can.typechecking.CanFilters | None = None, rx_pool: int = 0
) -> ShmBus:
    """The peer's end (side 1) of a link made by :func:`create_link` (in any process on the host)."""
    return ShmBus(spec.name, side=1, capacity=spec.capacity, can_filters=can_filters, rx_pool=rx_pool)


def shm_pair(capacity: int = DEFAULT_CAPACITY, rx_pool: int = 0) -> tuple[ShmBus, ShmBus]:
    """Both ends in this process ``(a, b)``: what ``a`` sends ``b`` receives, and back (tests)."""
    a, spec = create_link(capacity, rx_pool=rx_pool)
    try:
        return a, attach_link(spec, rx_pool=rx_pool)
    except BaseException:
        a.shutdown()
        raise
