"""A byte-identical fast path for ``mcap.writer.Writer.add_message`` (the MCAP logger's hot call).

The pure-Python writer builds a ``Message`` dataclass per message and writes it field by field
through ``RecordBuilder`` (five ``struct.pack`` calls, two seeks to patch the record length), then
updates the statistics and the chunk's message index. A 60 s session logs ~600 000 messages; in a
profiled study session that was 13 s of the 15 s spent writing its log. :func:`fast_add_message`
returns a function with ``add_message``'s signature that does the same updates in the same order and
writes the same bytes with one ``struct.pack``, and the chunk's message indexes it creates write their
entries with one ``struct.pack`` each: the file is byte-for-byte what ``add_message`` writes (tested).

Like :mod:`anklebot_hil.io.mcap_packed_index` it reaches into name-mangled attributes of mcap 1.x's
``Writer``. A writer laid out differently (another mcap version), or one without chunking, gets its
own ``add_message`` back, with a warning: slower, never wrong.
"""

from __future__ import annotations

import itertools
import logging
import struct
from collections.abc import Callable

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import Writer

log = logging.getLogger(__name__)

AddMessage = Callable[[int, int, bytes, int, int], None]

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
    try:  # the layout this function relies on (mcap 1.x)
        stats = writer._Writer__statistics  # type: ignore[attr-defined]
        builder = writer._Writer__chunk_builder  # type: ignore[attr-defined]
        chunk_size = writer._Writer__chunk_size  # type: ignore[attr-defined]
        maybe_finalize = writer._Writer__maybe_finalize_chunk  # type: ignore[attr-defined]
        counts = stats.channel_message_counts
        stats.message_count  # noqa: B018
        if builder is not None:
            indices = builder.message_indices
            builder.record_writer._buffer.tell  # noqa: B018
    except AttributeError:
        log.warning("mcap Writer layout not recognised: plain add_message (slower)")
        return writer.add_message
    if builder is None:  # no chunking
        return writer.add_message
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
