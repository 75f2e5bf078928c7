"""What the I/O consumers need from their sources (typing.Protocol), so the daemon's in-process objects
(``CommandInbox``, ``CanFrameLog``) and the I/O child's stand-ins (``io_child.AuditSink``,
``shm.SharedCanLog``) are interchangeable by declaration, not only by duck typing."""

from __future__ import annotations

from collections import deque
from typing import Any, Protocol


class CommandSink(Protocol):
    """Takes ``cmd/<verb>`` requests (``CommandInbox``)."""

    counters: dict[str, int]

    def submit(
        self, verb: str, payload: bytes | bytearray | str | None, timeout_s: float | None = None
    ) -> dict: ...


class AuditSource(Protocol):
    """Holds the applied/refused operator commands the MCAP logger drains into ``/operator``."""

    audit: deque[Any]
    command_audit: deque[Any]  # the command gate's records (commands/gate.py)


class FrameSource(Protocol):
    """Raw CAN frames for the MCAP logger (``ports.CanFrameLog``, ``shm.SharedCanLog``)."""

    dropped: int

    def __len__(self) -> int: ...

    def drain(self, max_frames: int = ...) -> list[tuple[str, float, int, bytes]]: ...


class CanFrameLog:
    """Queue of raw CAN frames from the loop to the logger (unbounded deque, capped by a length check).

    Loop cost: one ``len`` + one tuple + ``deque.append`` (+ ``bytes()`` copy when ``data`` is a
    bytearray): about 0.3 µs per frame in CPython 3.11. When full, frames are counted in
    ``dropped`` and never block. Single consumer (the logger thread).
    """

    __slots__ = ("capacity", "dropped", "_q")

    def __init__(self, capacity: int = 1 << 16) -> None:
        self.capacity = capacity
        self.dropped = 0
        self._q: deque[tuple[str, float, int, bytes]] = deque()

    def log_can_frame(self, direction: str, t: float, arb_id: int, data: bytes | bytearray) -> None:
        """Queue one frame; ``direction`` is ``"rx"`` or ``"tx"``; ``t`` in controller seconds."""
        if len(self._q) < self.capacity:
            self._q.append((direction, t, arb_id, bytes(data)))
        else:
            self.dropped += 1

    def log_rx(self, t: float, arb_id: int, data: bytes | bytearray) -> None:
        self.log_can_frame("rx", t, arb_id, data)

    def log_tx(self, t: float, arb_id: int, data: bytes | bytearray) -> None:
        self.log_can_frame("tx", t, arb_id, data)

    def drain(self, max_frames: int = 1 << 20) -> list[tuple[str, float, int, bytes]]:
        q = self._q
        out: list[tuple[str, float, int, bytes]] = []
        while q and len(out) < max_frames:
            out.append(q.popleft())
        return out

    def __len__(self) -> int:
        return len(self._q)
