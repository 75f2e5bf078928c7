"""What the I/O consumers need from their sources (typing.Protocol), so the daemon's in-process objects
(``CommandInbox``, ``CanFrameLog``) and the I/O child's stand-ins (``_RemoteInbox``, ``AuditSink``,
``shm.SharedCanLog``) are interchangeable by declaration, not only by duck typing."""

from __future__ import annotations

from collections import deque
from typing import Any, Protocol


class CommandSink(Protocol):
    """Takes ``cmd/<verb>`` requests (``CommandInbox`` in-process, ``_RemoteInbox`` in the I/O child)."""

    counters: dict[str, int]

    def submit(
        self, verb: str, payload: bytes | bytearray | str | None, timeout_s: float | None = None
    ) -> dict: ...


class AuditSource(Protocol):
    """Holds the applied/refused operator commands the MCAP logger drains into ``/operator``."""

    audit: deque[Any]
    command_audit: deque[Any]  # the command gate's records (commands/gate.py)


class FrameSource(Protocol):
    """Raw CAN frames for the MCAP logger (``mcap_log.CanFrameLog``, ``shm.SharedCanLog``)."""

    dropped: int

    def __len__(self) -> int: ...

    def drain(self, max_frames: int = ...) -> list[tuple[str, float, int, bytes]]: ...
