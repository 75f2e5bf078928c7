"""Say what is wrong with a damaged or foreign session log, in one line, instead of a traceback.

Used by ``analyze``, ``replay`` and ``recover``: an empty file, a file that is not MCAP, a file cut
at byte N, a message whose JSON a flipped byte broke. What is still readable is used, and the note
says how much; :class:`LogError` means nothing usable remains (exit 2).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from anklebot_hil.io.mcap_recover import SessionInfo

MCAP_MAGIC = b"\x89MCAP0\r\n"


class LogError(ValueError):
    """A session log that cannot be used at all; the message names the file and the reason."""


def check_magic(path: str | Path) -> int:
    """The file's size; :class:`LogError` if it is missing, empty or does not start as MCAP does."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(len(MCAP_MAGIC))
            size = fh.seek(0, 2)
    except OSError as exc:
        raise LogError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if size == 0:
        raise LogError(f"{p}: empty file (0 bytes), not an MCAP session log")
    if head != MCAP_MAGIC[: len(head)] or len(head) < len(MCAP_MAGIC):
        what = "too short" if head == MCAP_MAGIC[: len(head)] else f"starts with {head[:8]!r}"
        raise LogError(f"{p}: not an MCAP file ({what}; {size} bytes)")
    return size


def note_from_info(path: str | Path, info: SessionInfo, n_cycles: int) -> str | None:
    """:func:`~anklebot_hil.io.mcap_recover.usable_note` from an already read file (``info``: ``/state``)."""
    p = Path(path)
    parts = []
    if info.error is not None:
        parts.append(info.error)
    elif not info.complete:
        parts.append("unfinished (no footer)")
    if info.undecodable:
        n_bad = sum(info.undecodable.values())
        parts.append(f"{n_bad} undecodable message(s) skipped, first: {info.first_undecodable}")
    if n_cycles == 0:
        raise LogError(f"{p}: no usable cycles on /state" + (f" ({'; '.join(parts)})" if parts else ""))
    if not parts:
        return None
    return f"{p}: {'; '.join(parts)}: using the {n_cycles} readable cycles"
