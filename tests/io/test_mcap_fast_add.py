"""The MCAP logger's fast add_message (issue #11, the log's share of a study session): same bytes."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import orjson
from helpers.mcap_rows import DT, fill, metadata
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from anklebot_hil.core.record import RecordRing
from anklebot_hil.io.mcap_columns import RECORDS_TOPIC, decode_rows
from anklebot_hil.io.mcap_log import ROWS_PER_SLICE, McapLogger
from anklebot_hil.io.mcap_writer_patch import fast_add_message, pack_chunk_indexes


def _write(fast: bool, chunk_size: int, compression: CompressionType) -> bytes:
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=chunk_size, compression=compression)
    pack_chunk_indexes(w)  # as the session logger does
    w.start(profile="", library="test")
    add = fast_add_message(w) if fast else w.add_message
    sid = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
    chans = [w.register_channel(topic=f"/t{k}", message_encoding="json", schema_id=sid) for k in range(5)]
    rng = np.random.default_rng(4)
    t = 10**12
    for i in range(4000):
        t += int(rng.integers(-2_000, 500_000))  # out-of-order log times too
        data = orjson.dumps({"i": i, "x": [0.5] * int(rng.integers(0, 40))})  # varying sizes
        add(chans[int(rng.integers(0, 5))], t, data, t + 7, i & 0xFFFFFFFF)
        if i == 2500:
            w.add_metadata("mid", {"k": "v"})  # other records between messages
    w.finish()
    return buf.getvalue()


def test_fast_add_writes_the_same_bytes_as_add_message() -> None:
    for chunk_size, comp in (
        (4096, CompressionType.ZSTD),
        (1 << 20, CompressionType.NONE),
        (300, CompressionType.LZ4),
    ):
        plain, fast = _write(False, chunk_size, comp), _write(True, chunk_size, comp)
        assert fast == plain, (chunk_size, comp)
    msgs = list(make_reader(io.BytesIO(fast)).iter_messages())
    assert len(msgs) == 4000


def test_writer_without_chunking_or_of_another_layout_keeps_add_message() -> None:
    w = Writer(io.BytesIO(), use_chunking=False)
    w.start()
    assert fast_add_message(w) == w.add_message

    class Other:
        def add_message(self, *a: object) -> None: ...

    other = Other()
    assert fast_add_message(other) == other.add_message  # type: ignore[arg-type]


def test_session_logger_uses_it(tmp_path: Path) -> None:
    ring = RecordRing(1 << 12)
    logger = McapLogger(ring, tmp_path, "dev", metadata()).start()
    assert logger._add_message is not logger._writer.add_message  # type: ignore[union-attr]
    for k in range(500):
        fill(ring, k, truth=True)
    logger.drain()
    path = logger.close()
    with open(path, "rb") as f:
        msgs = list(make_reader(f).iter_messages(topics=[RECORDS_TOPIC]))
    assert sum(len(decode_rows(m.data)) for _, _, m in msgs) == 500  # blocks of ROWS_PER_SLICE cycles
    assert [m.log_time for _, _, m in msgs][:2] == [0, round(ROWS_PER_SLICE * DT * 1e9)]
