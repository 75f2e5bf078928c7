"""The one module that patches mcap's ``Writer`` (mcap 1.x internals; the pin in pyproject.toml).

Two patches of the pure-Python writer, each writing the same bytes as the unpatched writer (tested
at three chunk sizes and compressions), both reaching into name-mangled attributes of
``mcap.writer.Writer``. mcap is pinned in ``pyproject.toml`` to the range whose layout was checked,
and ``tests/io/test_mcap_writer_patch.py`` fails when :func:`writer_layout_problems` finds the
installed writer laid out otherwise. At run time a writer laid out otherwise is left alone with a
warning: slower and more RAM, never a wrong file. Why a patch and not the public API, with the
figures of both: docs/memory.md, "The MCAP writer's patch".

- :func:`fast_add_message`: ``add_message``'s updates in the same order (statistics, the chunk's
  times and message index, the record) with one ``struct.pack`` per message instead of a ``Message``
  dataclass written field by field through ``RecordBuilder``; the chunk's message indexes
  (:class:`PackedMessageIndex`) write their entries with one ``struct.pack`` each.
- :func:`pack_chunk_indexes`: the writer keeps one :class:`mcap.records.ChunkIndex` (~1 kB of Python
  objects) per chunk until ``finish()``; :class:`PackedChunkIndexes` stands in for that list, keeps
  each as the ~150 B record ``finish()`` would write and, given a ``spill_dir`` (the log's
  directory), moves them every 64 KiB to an unnamed temporary file there, so RAM stays flat however
  long the session. If the spill file cannot be written the bytes stay in RAM.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import struct
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import ChunkIndex, MessageIndex
from mcap.writer import Writer

log = logging.getLogger(__name__)

AddMessage = Callable[[int, int, bytes, int, int], None]

#: The writer's attributes the patches read or replace (mcap 1.x's name-mangled layout).
WRITER_ATTRS = ("statistics", "chunk_builder", "chunk_size", "maybe_finalize_chunk", "chunk_indices")
_STATS_ATTRS = ("channel_message_counts", "message_count", "message_start_time", "message_end_time")
_BUILDER_ATTRS = ("message_indices", "num_messages", "message_start_time", "message_end_time")


def writer_layout_problems(writer: Writer) -> list[str]:
    """What the patches need and ``writer`` lacks (empty: the layout they were written for)."""
    missing = [f"Writer.__{a}" for a in WRITER_ATTRS if not hasattr(writer, f"_Writer__{a}")]
    if missing:
        return missing
    stats = writer._Writer__statistics  # type: ignore[attr-defined]
    missing += [f"Statistics.{a}" for a in _STATS_ATTRS if not hasattr(stats, a)]
    builder = writer._Writer__chunk_builder  # type: ignore[attr-defined]
    if builder is not None:
        missing += [f"ChunkBuilder.{a}" for a in _BUILDER_ATTRS if not hasattr(builder, a)]
        buf = getattr(getattr(builder, "record_writer", None), "_buffer", None)
        if not (hasattr(buf, "tell") and hasattr(buf, "write")):
            missing.append("ChunkBuilder.record_writer._buffer")
    return missing


_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_FIXED = 2 + 4 + 8 + 8  # the record's fields before the data


class PackedMessageIndex(MessageIndex):
    """A chunk's message index that writes its (time, offset) pairs with one ``struct.pack`` instead of
    two calls per message (same bytes; it was a fifth of the logger's time)."""

    def write(self, stream: RecordBuilder) -> None:
        recs = self.records
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(recs) * 16)
        stream.write(struct.pack(f"<{2 * len(recs)}Q", *itertools.chain.from_iterable(recs)))
        stream.finish_record()


def fast_add_message(writer: Writer) -> AddMessage:
    """``add(channel_id, log_time, data, publish_time, sequence)`` for a started chunked ``writer``."""
    if writer_layout_problems(writer):
        log.warning("mcap Writer layout not recognised: plain add_message (slower)")
        return writer.add_message
    stats = writer._Writer__statistics  # type: ignore[attr-defined]
    builder = writer._Writer__chunk_builder  # type: ignore[attr-defined]
    if builder is None:  # no chunking
        return writer.add_message
    chunk_size = writer._Writer__chunk_size  # type: ignore[attr-defined]
    maybe_finalize = writer._Writer__maybe_finalize_chunk  # type: ignore[attr-defined]
    counts = stats.channel_message_counts
    indices = builder.message_indices
    pack = _HEAD.pack
    opcode = int(Opcode.MESSAGE)

    def add(channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        # Writer.add_message: statistics
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        counts[channel_id] += 1
        stats.message_count += 1
        # ChunkBuilder.add_message: times, message index, the record
        if builder.num_messages == 0 or log_time < builder.message_start_time:
            builder.message_start_time = log_time
        if log_time > builder.message_end_time:
            builder.message_end_time = log_time
        buf = builder.record_writer._buffer  # replaced by every finished chunk
        index = indices.get(channel_id)
        if index is None:
            index = indices[channel_id] = PackedMessageIndex(channel_id=channel_id, records=[])
        index.records.append((log_time, buf.tell()))
        builder.num_messages += 1
        buf.write(pack(opcode, _FIXED + len(data), channel_id, sequence, log_time, publish_time))
        buf.write(data)
        if buf.tell() > chunk_size:
            maybe_finalize()

    return add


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
    current = getattr(writer, "_Writer__chunk_indices", None)
    if not isinstance(current, list) or current:
        log.warning("mcap writer layout not recognised: chunk indexes kept as objects (more RAM)")
        return None
    packed = PackedChunkIndexes(spill_dir)
    writer._Writer__chunk_indices = packed  # type: ignore[attr-defined]
    return packed
