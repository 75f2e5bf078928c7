"""The MCAP writer's chunk indexes kept packed (issue #16, I/O process memory): same file, less RAM."""

from __future__ import annotations

import io
import platform
import subprocess
import sys
import tracemalloc
from pathlib import Path

import orjson
from helpers.mcap_rows import DT, fill, metadata
from mcap.reader import SeekingReader
from mcap.records import ChunkIndex
from mcap.writer import CompressionType, Writer

from anklebot_hil.core.record import COL, RecordRing
from anklebot_hil.io.mcap_columns import RECORDS_TOPIC, decode_rows
from anklebot_hil.io.mcap_log import McapLogger
from anklebot_hil.io.mcap_writer_patch import PackedChunkIndexes, pack_chunk_indexes


def _write(packed: bool, n: int = 3000, spill_dir: Path | None = None) -> bytes:
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=4096, compression=CompressionType.ZSTD)
    index = pack_chunk_indexes(w, spill_dir) if packed else None
    if packed:
        assert index is not None
        index.spill_at = 1000  # spill every few chunks
    w.start(profile="", library="test")
    sid = w.register_schema(name="s", encoding="jsonschema", data=b"{}")
    chans = [w.register_channel(topic=f"/t{k}", message_encoding="json", schema_id=sid) for k in range(4)]
    for i in range(n):
        data = orjson.dumps({"i": i, "x": i * 0.001})
        w.add_message(chans[i % 4], i * 500_000, data, i * 500_000, i)
    w.finish()
    if index is not None:
        assert (index.in_memory < 1000) == (spill_dir is not None)
        index.close()
    return buf.getvalue()


def test_packed_writer_writes_the_same_bytes_and_the_index_reads_back(tmp_path: Path) -> None:
    plain, packed, spilled = _write(False), _write(True), _write(True, spill_dir=tmp_path)
    assert packed == plain and spilled == plain
    assert list(tmp_path.iterdir()) == []  # the spill file is unnamed and gone
    r = SeekingReader(io.BytesIO(packed))
    s = r.get_summary()
    assert s is not None and s.statistics is not None
    assert s.statistics.chunk_count > 30  # 4 KiB chunks: many index records
    assert len(s.chunk_indexes) == s.statistics.chunk_count
    seen = [m.sequence for _, _, m in r.iter_messages(topics=["/t1", "/t3"])]  # reads via the index
    assert seen == [i for i in range(3000) if i % 4 in (1, 3)]


def _chunk_index(i: int) -> ChunkIndex:
    return ChunkIndex(
        message_start_time=10**15 + i,
        message_end_time=10**15 + i + 5,
        chunk_start_offset=10**9 + i,
        chunk_length=100_000 + i,
        message_index_offsets={k: 10**9 + 8 * i + k for k in range(1, 9)},  # 8 channels, as a session
        message_index_length=5_000 + i,
        compression="zstd",
        compressed_size=97_000 + i,
        uncompressed_size=524_000 + i,
    )


def test_a_packed_chunk_index_costs_a_fifth_of_the_object() -> None:
    def traced(store: list | PackedChunkIndexes) -> float:
        tracemalloc.start()
        base = tracemalloc.get_traced_memory()[0]
        for i in range(2000):
            store.append(_chunk_index(i))
        per = (tracemalloc.get_traced_memory()[0] - base) / 2000
        tracemalloc.stop()
        return per

    packed = PackedChunkIndexes()
    per_packed, per_object = traced(packed), traced([])
    assert len(packed) == 2000 and packed.nbytes / 2000 < 200  # the record itself: ~150 B
    assert per_packed < 250, per_packed
    assert per_object > 5 * per_packed, (per_object, per_packed)


def test_session_logger_packs_its_writer(tmp_path: Path) -> None:
    ring = RecordRing(1 << 14)
    logger = McapLogger(ring, tmp_path, "dev", metadata(), chunk_size=8 * 1024).start()
    index = logger._writer._Writer__chunk_indices  # type: ignore[union-attr]
    assert isinstance(index, PackedChunkIndexes)
    index.spill_at = 4096  # the default 64 KiB is ~400 chunks
    for k in range(3000):
        fill(ring, k, truth=True)
        if k % 10 == 0:  # blocks of 10 cycles (~3 kB): a few per 8 KiB chunk
            logger.drain()
    logger.drain()
    assert index.nbytes > index.in_memory  # spilled to disk during the session
    path = logger.close()
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no spill file left beside the log
    assert path is not None
    with open(path, "rb") as fh:
        r = SeekingReader(fh)
        s = r.get_summary()
        assert s is not None and s.statistics is not None and s.statistics.chunk_count > 20
        assert len(s.chunk_indexes) == s.statistics.chunk_count
        blocks = [decode_rows(m.data) for _, _, m in r.iter_messages(topics=[RECORDS_TOPIC])]
    assert blocks[-1][-1, COL["t_s"]] == 2999 * DT and sum(map(len, blocks)) == 3000


def test_writer_of_another_layout_is_left_alone() -> None:
    class Other:
        pass

    assert pack_chunk_indexes(Other()) is None  # type: ignore[arg-type]


def test_mmap_threshold_is_fixed_and_the_heap_trimmed_on_glibc() -> None:
    """In a child (the I/O process does this, not the test runner): both calls work on glibc, and a
    trim after freeing a fragmented 100 MB heap gives pages back (RSS drops)."""
    code = (
        "import numpy as np\n"
        "from anklebot_hil.io.heap import fix_mmap_threshold, trim_heap\n"
        "rss = lambda: int(open('/proc/self/statm').read().split()[1]) * 4096\n"
        "ok = fix_mmap_threshold()\n"
        "a = [np.ones(5000) for _ in range(2500)]\n"  # 40 kB blocks: from the heap, not mmap
        "del a[::2]\n"
        "before = rss(); t = trim_heap(); after = rss()\n"
        "print(ok, t, (before - after) / 1e6)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    ok, trimmed, freed_mb = out.split()
    glibc = platform.libc_ver()[0] == "glibc"
    assert (ok, trimmed) == (str(glibc), str(glibc))
    if glibc:
        assert float(freed_mb) > 20  # about half of the 100 MB was freed between live blocks
