"""candump ``-L`` log lines, e.g. ``(1700000000.123456) can0 110#AABBCC``.

Readable by ``candump``'s tools (``canplayer``, ``log2asc``), by python-can's ``CanutilsLogReader`` and by
``python -m cantools decode device_profiles/anklebot.dbc < LOG``. File I/O: use off the real-time loop
(e.g. from a ring reader thread) or with a buffered file.
"""

from __future__ import annotations

import re
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import can

CANFD_BRS = 0x01
CANFD_ESI = 0x02

_LINE = re.compile(
    r"^\((?P<ts>\d+(?:\.\d+)?)\)\s+(?P<ch>\S+)\s+(?P<id>[0-9A-Fa-f]{3}|[0-9A-Fa-f]{8})"
    r"#(?:(?P<remote>R\d?)|#(?P<fdflags>[0-9A-Fa-f])(?P<fddata>(?:[0-9A-Fa-f]{2})*)|(?P<data>(?:[0-9A-Fa-f]{2})*))"
    r"(?:\s+[RT])?\s*$"
)


def format_line(
    timestamp: float,
    frame_id: int,
    data: bytes | bytearray,
    channel: str = "can0",
    extended: bool = False,
    remote: bool = False,
    fd: bool = False,
    brs: bool = False,
    esi: bool = False,
) -> str:
    """One candump -L line without newline: ``(SEC.USEC) CHANNEL ID#HEXDATA``."""
    ident = f"{frame_id:08X}" if extended else f"{frame_id:03X}"
    if remote:
        body = "R"
    elif fd:
        body = f"#{(CANFD_BRS if brs else 0) | (CANFD_ESI if esi else 0):X}{bytes(data).hex().upper()}"
    else:
        body = bytes(data).hex().upper()
    return f"({timestamp:.6f}) {channel} {ident}#{body}"


def message_line(msg: can.Message, channel: str = "can0") -> str:
    """candump -L line for a :class:`can.Message` (its own channel wins if it is a string)."""
    ch = msg.channel if isinstance(msg.channel, str) and msg.channel else channel
    return format_line(
        msg.timestamp, msg.arbitration_id, msg.data, ch, msg.is_extended_id, msg.is_remote_frame,
        msg.is_fd, msg.bitrate_switch, msg.error_state_indicator,
    )  # fmt: skip


def parse_line(line: str) -> can.Message:
    """Parse one candump -L line back into a :class:`can.Message`; ValueError if it is not one."""
    m = _LINE.match(line.strip())
    if m is None:
        raise ValueError(f"not a candump -L line: {line!r}")
    ident = m["id"]
    common: dict[str, Any] = {
        "timestamp": float(m["ts"]),
        "channel": m["ch"],
        "arbitration_id": int(ident, 16),
        "is_extended_id": len(ident) == 8,
    }
    if m["remote"] is not None:
        return can.Message(is_remote_frame=True, **common)
    if m["fdflags"] is not None:
        flags = int(m["fdflags"], 16)
        return can.Message(
            data=bytes.fromhex(m["fddata"]), is_fd=True, bitrate_switch=bool(flags & CANFD_BRS),
            error_state_indicator=bool(flags & CANFD_ESI), **common,
        )  # fmt: skip
    return can.Message(data=bytes.fromhex(m["data"]), **common)


class CandumpWriter:
    """Append candump -L lines to a path or an open text stream (context manager)."""

    def __init__(self, file: str | Path | IO[str], channel: str = "can0") -> None:
        self.channel = channel
        if isinstance(file, str | Path):
            self._fh: IO[str] = open(file, "a", encoding="ascii")  # noqa: SIM115 - closed in close()
            self._owned = True
        else:
            self._fh = file
            self._owned = False
        self.count = 0

    def write(self, msg: can.Message) -> None:
        """Write one :class:`can.Message` (python-can Listener-compatible via ``on_message_received``)."""
        self._fh.write(message_line(msg, self.channel) + "\n")
        self.count += 1

    on_message_received = write

    def write_frame(self, timestamp: float, frame_id: int, data: bytes | bytearray) -> None:
        """Write one classic 11-bit frame from raw parts (no can.Message needed)."""
        self._fh.write(format_line(timestamp, frame_id, data, self.channel) + "\n")
        self.count += 1

    def flush(self) -> None:
        self._fh.flush()

    def close(self) -> None:
        if self._owned:
            self._fh.close()
        else:
            self._fh.flush()

    def __enter__(self) -> CandumpWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
