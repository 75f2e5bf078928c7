"""Keep the MCAP writer's chunk indexes as bytes, not objects, so a long session's log stays small in RAM.

``mcap.writer.Writer`` keeps one :class:`mcap.records.ChunkIndex` per chunk until ``finish()``, which
writes them all into the file's summary. As Python objects (a dataclass, a dict of per-channel
offsets, a dozen ints) they take about 1 kB each; a 2 kHz session with the log on closes about 390
chunks per simulated minute, so the I/O process grew by about 4 MB per 10 simulated minutes on them
alone (docs/memory.md). :class:`PackedChunkIndexes` stands in for the writer's list: ``append`` encodes
the record exactly as ``finish()`` would (``ChunkIndex.write``) and keeps only those bytes (about
150 B); iterating it yields one object whose ``write`` copies all of them into the summary. The file
is byte-for-byte the one the unpatched writer produces (tested).

Given a ``spill_dir`` (the session logger passes the log's own directory), the packed bytes go to an
unnamed temporary file there every 64 KiB, so RAM stays flat however long the session (about
0.6 MB per 10 simulated minutes would otherwise stay in RAM until close); ``finish()`` reads them back
once. If the spill file cannot be written the bytes stay in RAM (the log itself is what matters).

This reaches into a name-mangled attribute of mcap's writer (``_Writer__chunk_indices``, mcap 1.x).
If a future mcap lays its writer out differently, :func:`pack_chunk_indexes` leaves it alone, says so
once in the journal, and the log is written as before (only the memory saving is lost).
"""

from __future__ import annotations

import contextlib
import logging
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from mcap.data_stream import RecordBuilder
from mcap.records import ChunkIndex
from mcap.writer import Writer

log = logging.getLogger(__name__)
_ATTR = "_Writer__chunk_indices"


class _PackedRecords:
    """All packed chunk-index records, written in one copy."""

    __slots__ = ("data",)

    def __init__(self, data: bytes) -> None:
        self.data = data

    def write(self, stream: RecordBuilder) -> None:
        stream.write(self.data)


class PackedChunkIndexes:
    """List stand-in for the writer's chunk indexes: each one kept as its encoded summary record."""

    __slots__ = ("_buf", "_n", "_spill", "_spill_dir", "_spilled", "spill_at")

    def __init__(self, spill_dir: str | Path | None = None, spill_at: int = 64 * 1024) -> None:
        self._buf = bytearray()
        self._n = 0
        self._spill_dir = spill_dir
        self._spill: IO[bytes] | None = None
        self._spilled = 0
        self.spill_at = spill_at

    def append(self, index: ChunkIndex) -> None:
        b = RecordBuilder()
        index.write(b)
        self._buf += b.end()
        self._n += 1
        if self._spill_dir is not None and len(self._buf) >= self.spill_at:
            self._to_disk()

    def _to_disk(self) -> None:
        try:
            if self._spill is None:
                self._spill = tempfile.TemporaryFile(dir=self._spill_dir, prefix=".chunk-index-")  # noqa: SIM115
            self._spill.write(self._buf)
        except OSError as exc:  # full disk: keep them in RAM; the log's own writes will say why
            log.warning("mcap chunk index: cannot spill to %s (%s): kept in RAM", self._spill_dir, exc)
            self._spill_dir = None
            return
        self._spilled += len(self._buf)
        self._buf = bytearray()

    def __iter__(self) -> Iterator[_PackedRecords]:
        if not self._n:
            return
        data = b""
        if self._spill is not None:
            self._spill.seek(0)
            data = self._spill.read(self._spilled)
        yield _PackedRecords(data + bytes(self._buf))

    def __len__(self) -> int:
        return self._n

    @property
    def nbytes(self) -> int:
        """Packed bytes in all (on disk + in RAM)."""
        return self._spilled + len(self._buf)

    @property
    def in_memory(self) -> int:
        return len(self._buf)

    def close(self) -> None:
        if self._spill is not None:
            with contextlib.suppress(OSError):
                self._spill.close()
            self._spill = None


def pack_chunk_indexes(writer: Writer, spill_dir: str | Path | None = None) -> PackedChunkIndexes | None:
    """Swap ``writer``'s chunk-index list for a :class:`PackedChunkIndexes` (before any chunk is closed).

    Returns it (close it after ``writer.finish()``), or None, leaving the writer as it is, if the
    writer does not look like mcap 1.x's.
    """
    current = getattr(writer, _ATTR, None)
    if not isinstance(current, list) or current:
        log.warning("mcap writer layout not recognised: chunk indexes kept as objects (more RAM)")
        return None
    packed = PackedChunkIndexes(spill_dir)
    setattr(writer, _ATTR, packed)
    return packed
