"""Shared-memory variants of the record ring and the CAN frame log.

They let the MCAP logger run in its own process (its own GIL and core): the loop writes rows and
frames into preallocated shared memory exactly as into the in-process ring, and the logger process
attaches by name and drains with its own cursors. The write cursor (``head``) lives in the shared
block too, and is advanced only after the row is complete.
"""

from __future__ import annotations

import contextlib
import struct
from multiprocessing import shared_memory
from typing import Final

import numpy as np

from anklebot_hil.core.record import RecordRing, n_fields

_HEADER = 16  # bytes: int64 head counter (writer) and int64 tail (the consumer's progress)


def _attach(name: str) -> shared_memory.SharedMemory:
    """Attach without taking ownership: the creating process unlinks the block, not this one.

    A ``spawn`` child shares its parent's resource tracker, whose registration is a set: attaching
    adds nothing and the parent's ``unlink`` unregisters it once. If the parent is killed, the
    tracker unlinks the block after the last process using it has exited.
    """
    return shared_memory.SharedMemory(name=name)


def _mapped(shm: shared_memory.SharedMemory) -> memoryview:
    """The block's mapping (typed Optional in the stubs: None only after ``close``)."""
    buf = shm.buf
    assert buf is not None
    return buf


class SharedRecordRing(RecordRing):
    """A :class:`RecordRing` whose rows and head counter are in a named shared-memory block."""

    def __init__(self, capacity: int = 1 << 15, name: str | None = None) -> None:
        width = n_fields()  # the layout in force (a child adopts its parent's first)
        size = _HEADER + capacity * width * 8
        self._owner = name is None
        self.shm = shared_memory.SharedMemory(create=True, size=size) if name is None else _attach(name)
        self.capacity = capacity
        # [0] head (rows written), [1] the consumer's tail; a memoryview store is a third of a numpy
        # scalar store, and the loop does two per cycle
        self._words = _mapped(self.shm)[:_HEADER].cast("q")
        self.buf = np.ndarray((capacity, width), dtype=np.float64, buffer=self.shm.buf, offset=_HEADER)
        if self._owner:
            self._words[0] = 0
            self._words[1] = 0
            self.buf[:] = 0.0  # also maps every page before the loop writes (docs/hot-path.md, "Rules")

    @property
    def head(self) -> int:  # type: ignore[override]
        return self._words[0]

    @head.setter
    def head(self, value: int) -> None:
        self._words[0] = value

    def slot(self) -> np.ndarray:
        return self.buf[self._words[0] % self.capacity]

    def commit(self) -> None:
        self._words[0] += 1

    @property
    def consumer_tail(self) -> int:
        """Rows the other process has consumed (it publishes its cursor here)."""
        return self._words[1]

    @consumer_tail.setter
    def consumer_tail(self, value: int) -> None:
        self._words[1] = value

    @property
    def name(self) -> str:
        return self.shm.name

    @classmethod
    def attach(cls, name: str, capacity: int) -> SharedRecordRing:
        return cls(capacity, name=name)

    def close(self) -> None:
        self.buf = self.buf[:0].copy()  # no view of the block left: it can be unmapped
        self._words.release()
        self.shm.close()
        if self._owner:
            self.shm.unlink()


_TX = 1 << 40  # direction bit of a logged frame's meta word
_SLOT = struct.Struct("<dq8s")  # one logged frame: time, id | dlc << 32 | direction, payload
_SLOT_BYTES: Final = 24  # _SLOT.size as a literal, folded by a compiled build (tests/io/test_io_shm.py)


class SharedCanLog:
    """Raw CAN frames (direction, time, id, payload) in a shared ring; same API as ``CanFrameLog``.

    Loop side: :meth:`log_rx` / :meth:`log_tx`, one ``struct.pack_into`` of a 24-byte slot
    (``<d q 8s``: controller time, id | dlc << 32 | direction << 40, payload padded with zeros) and
    one 8-byte store of the head, no allocation. (Four numpy stores and an ``np.frombuffer`` per
    frame had been 13 % of a lockstep demo's loop, 2026-12-17.) Logger side: :meth:`drain` returns
    what is new; frames overwritten before they were read are counted in ``dropped``.
    """

    __deletable__ = ("_view",)  # close() drops the view before unmapping (mypyc: a deletable attribute)

    def __init__(self, capacity: int = 1 << 16, name: str | None = None) -> None:
        size = _HEADER + capacity * _SLOT.size
        self._owner = name is None
        self.shm = shared_memory.SharedMemory(create=True, size=size) if name is None else _attach(name)
        self.capacity = capacity
        buf = _mapped(self.shm)
        self._words = buf[:_HEADER].cast("q")  # [0]: head (frames written, the loop's only store)
        self._slots = buf[_HEADER : _HEADER + capacity * _SLOT.size]
        self._view = np.ndarray(
            (capacity,),
            dtype=np.dtype([("t", "<f8"), ("meta", "<i8"), ("data", "u1", (8,))]),
            buffer=self._slots,
        )
        if self._owner:
            self._words[0] = 0
            # every page mapped here, not by the loop's first frame into it (as SharedRecordRing's
            # zero fill; docs/hot-path.md, "Rules")
            np.ndarray((capacity * _SLOT.size,), dtype=np.uint8, buffer=self._slots).fill(0)
        self._h = self._tail = int(self._words[0])
        self._pack = _SLOT.pack_into
        self.dropped = 0

    @property
    def name(self) -> str:
        return self.shm.name

    def _log(self, tx: int, t: float, arb_id: int, data: bytes | bytearray) -> None:
        h = self._h
        n = len(data)  # "8s" pads a shorter payload with zeros and cuts a longer one to 8 bytes
        meta = arb_id | ((n if n < 8 else 8) << 32) | tx
        self._pack(self._slots, (h % self.capacity) * _SLOT_BYTES, t, meta, data)
        self._h = h + 1
        self._words[0] = h + 1  # published after the slot (one aligned store; x86-64 TSO, as ShmBus)

    def log_rx(self, t: float, arb_id: int, data: bytes | bytearray) -> None:
        self._log(0, t, arb_id, data)

    def log_tx(self, t: float, arb_id: int, data: bytes | bytearray) -> None:
        self._log(_TX, t, arb_id, data)

    def log_can_frame(self, direction: str, t: float, arb_id: int, data: bytes | bytearray) -> None:
        self._log(_TX if direction == "tx" else 0, t, arb_id, data)

    def __len__(self) -> int:
        return int(self._words[0]) - self._tail

    def drain(self, max_frames: int = 1 << 20) -> list[tuple[str, float, int, bytes]]:
        head = int(self._words[0])
        behind = head - self._tail
        if behind > self.capacity - 1:
            lost = behind - (self.capacity - 1)
            self.dropped += lost
            self._tail += lost
        n = min(head - self._tail, max_frames)
        idx = np.arange(self._tail, self._tail + n) % self.capacity
        recs = self._view[idx]  # a copy: the loop may overwrite the slots after this
        ts = recs["t"].tolist()
        metas = recs["meta"].tolist()
        data = recs["data"]
        out = [
            ("tx" if meta >> 40 else "rx", t, meta & 0x1FFFFFFF, data[i, : (meta >> 32) & 0xFF].tobytes())
            for i, (t, meta) in enumerate(zip(ts, metas, strict=True))
        ]
        self._tail += n
        return out

    def close(self) -> None:
        self._words.release()
        del self._view
        self._slots.release()
        self.shm.close()
        if self._owner:
            self.shm.unlink()


class SharedClaimTable:
    """What the loop did with each gate command, in shared memory: ``slots`` int64 words, command
    ``k`` in word ``k % slots`` as ``(k << 2) | state`` (states in :mod:`anklebot_hil.commands.inbox`:
    CLAIMED, APPLIED, REFUSED, DROPPED; -1 = never written).

    One writer (the loop thread, :meth:`mark`: one aligned 8-byte store, no lock, per command only),
    one reader (the command gate, :meth:`state`). A word is reused only ``slots`` commands later; the
    gate refuses a command whose word's previous owner is still waiting for its reply.
    """

    def __init__(self, slots: int = 1 << 16, name: str | None = None) -> None:
        self._owner = name is None
        self.slots = slots
        self.shm = shared_memory.SharedMemory(create=True, size=8 * slots) if name is None else _attach(name)
        self._a = np.ndarray((slots,), dtype=np.int64, buffer=self.shm.buf)
        if self._owner:
            self._a[:] = -1

    @property
    def name(self) -> str:
        return self.shm.name

    def mark(self, k: int, state: int) -> None:
        self._a[k % self.slots] = (k << 2) | state

    def state(self, k: int) -> int:
        """The state of command ``k``, or UNCLAIMED (-1) when its word holds another command."""
        v = int(self._a[k % self.slots])
        return v & 3 if v >= 0 and v >> 2 == k else -1

    def close(self) -> None:
        """Release the block; later marks and reads use a private table (a command still queued in
        the inbox when the I/O process closes must not crash the loop)."""
        self._a = np.full(self.slots, -1, dtype=np.int64)
        with contextlib.suppress(BufferError):  # a mark in flight on the old view: unmapped at exit
            self.shm.close()
        if self._owner:
            self.shm.unlink()
