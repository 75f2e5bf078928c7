"""Keep the MCAP writer's chunk indexes as bytes, not objects, so a long session's log stays small in RAM.

``mcap.writer.Writer`` keeps one :class:`mcap.records.ChunkIndex` per chunk until ``finish()``, which
writes them all into the file's summary. As Python objects (a dataclass, a dict of per-channel
offsets, a dozen ints) they take about 1 kB each; a 2 kHz session with the log on closes about 390
chunks per simulated minute, so the I/O process grew by about 4 MB per 10 simulated minutes on them
alone (docs/memory.md). :class:`PackedChunkIndexes` stands in for the writer's list: ``append`` encodes
the record exactly as ``finish()`` would (``ChunkIndex.write``) and keeps only those bytes (about
150 B); iterating it yields one object whose ``write`` copies all of them into the summary. The file
is byte-for-byte the one the unpatched writer produces (tested).

This reaches into a name-mangled attribute of mcap's writer (``_Writer__chunk_indices``, mcap 1.x).
If a future mcap lays its writer out differently, :func:`pack_chunk_indexes` leaves it alone, says so
once in the journal, and the log is written as before (only the memory saving is lost).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator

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

    __slots__ = ("_buf", "_n")

    def __init__(self) -> None:
        self._buf = bytearray()
        self._n = 0

    def append(self, index: ChunkIndex) -> None:
        b = RecordBuilder()
        index.write(b)
        self._buf += b.end()
        self._n += 1

    def __iter__(self) -> Iterator[_PackedRecords]:
        if self._n:
            yield _PackedRecords(bytes(self._buf))

    def __len__(self) -> int:
        return self._n

    @property
    def nbytes(self) -> int:
        return len(self._buf)


def pack_chunk_indexes(writer: Writer) -> bool:
    """Swap ``writer``'s chunk-index list for a :class:`PackedChunkIndexes` (before any chunk is closed).

    Returns False (and leaves the writer as it is) if the writer does not look like mcap 1.x's.
    """
    current = getattr(writer, _ATTR, None)
    if not isinstance(current, list) or current:
        log.warning("mcap writer layout not recognised: chunk indexes kept as objects (more RAM)")
        return False
    setattr(writer, _ATTR, PackedChunkIndexes())
    return True
