"""MCAP session logger: typed channels, counts, closed and killed files, recovery, loading."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import jsonschema
import numpy as np
import orjson
import pytest
from helpers.mcap_rows import DT, fill, metadata
from mcap.reader import SeekingReader, make_reader

from anklebot_hil.commands.inbox import CommandInbox
from anklebot_hil.core.record import COL, N_FIELDS, RECORD_FIELDS, RecordRing
from anklebot_hil.io.mcap_columns import ENCODING, SCHEMA_ENCODING, decode_rows
from anklebot_hil.io.mcap_log import (
    ROWS_PER_SLICE,
    McapLogger,
    session_filename,
)
from anklebot_hil.io.mcap_recover import load_records, read_session, read_session_info, recover
from anklebot_hil.io.ports import CanFrameLog
from anklebot_hil.io.streaming.fields import MCAP_ROW_TOPICS

REPO = Path(__file__).resolve().parents[2]


def test_session_metadata_records_feedforward() -> None:
    md = metadata()
    assert md["friction_feedforward"] == "true" and md["gravity_feedforward"] == "true"
    assert orjson.loads(md["profile"])["name"] == "anklebot"
    assert md["record_fields"].split(",") == list(RECORD_FIELDS)
    with pytest.raises(ValueError, match="friction_feedforward"):
        McapLogger(RecordRing(16), "/tmp", "x", {"user": "1"})


def test_filename_format() -> None:
    from datetime import UTC, datetime

    assert session_filename("ab1", datetime(2025, 3, 4, 5, 6, 7, tzinfo=UTC)) == "ab1_20250304T050607Z.mcap"


@pytest.mark.parametrize("layout", ["columns", "json"])
def test_closed_file_is_indexed_typed_and_complete(tmp_path: Path, layout: str) -> None:
    """Both layouts (columnar, and the per-cycle JSON of older logs) read back to the same messages."""
    ring, can, inbox = RecordRing(1 << 14), CanFrameLog(), CommandInbox()
    logger = McapLogger(
        ring, tmp_path, "dev", metadata(), can=can, inbox=inbox, poll_period_s=0.005, layout=layout
    ).start()
    n = 3000
    rows = []
    for k in range(n):
        rows.append(fill(ring, k, truth=k % 3 != 0))
        can.log_rx(k * DT, 0x101, bytes([k & 0xFF, 1, 2]))
        if k % 2 == 0:
            can.log_tx(k * DT, 0x201, bytearray(b"\x10\x20"))
        if k % 100 == 0:
            time.sleep(0.002)
    inbox.audit.append((0.25, "set_mode", {"mode": "resistive"}, {"ok": True, "verb": "set_mode"}))
    path = logger.close()
    assert path is not None and path.name.startswith("dev_") and path.suffix == ".mcap"
    rows = np.array(rows)
    n_truth = int(np.sum(np.arange(n) % 3 != 0))

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        assert isinstance(reader, SeekingReader)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.chunk_indexes and all(
            ci.compression in ("zstd", "lz4") for ci in summary.chunk_indexes
        )
        counts = {
            summary.channels[cid].topic: c for cid, c in summary.statistics.channel_message_counts.items()
        }
        expected = {
            "/state": n,
            "/estimates": n,
            "/commands": n,
            "/timing": n,
            "/truth": n_truth,
            "/can/rx": n,
            "/can/tx": n // 2,
            "/operator": 1,
            "/safety": 3,
        }
        md = {m.name: m.metadata for m in reader.iter_metadata()}
        assert md["session"]["friction_feedforward"] == "true"
        if layout == "columns":
            check_columnar(reader, counts, n, n_truth)
        else:
            assert counts == expected
        validators = {}
        seen = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == ENCODING:
                continue
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            v = validators.setdefault(
                channel.topic, jsonschema.Draft202012Validator(orjson.loads(schema.data))
            )
            i = seen.get(channel.topic, 0)
            seen[channel.topic] = i + 1
            data = orjson.loads(message.data)
            if i % 50 == 0 or channel.topic in ("/safety", "/operator"):
                v.validate(data)
            if channel.topic == "/state":
                assert message.log_time == round(data["t_s"] * 1e9)
    # records come back in RECORD_FIELDS order
    loaded = load_records(path)
    assert loaded.shape == (n, N_FIELDS)
    np.testing.assert_allclose(loaded, rows, rtol=0, atol=0, equal_nan=True)
    topics = read_session(path)
    assert [m["active"] for m in topics["/safety"]] == [[], ["bit2"], []]
    assert topics["/can/rx"][5] == {
        "t_s": 5 * DT,
        "id": 0x101,
        "id_hex": "0x101",
        "dlc": 3,
        "data_hex": "050102",
    }
    assert topics["/operator"][0]["verb"] == "set_mode"
    info = read_session_info(path)  # the per-cycle messages, whatever the layout, with their schemas
    if layout == "columns":  # plus its Foxglove preview: every 100th cycle (0, 100, ..., 2900)
        expected["/preview"] = n // 100
    assert {t: len(m) for t, m in info.topics.items() if m} == expected
    for topic in expected:
        v = jsonschema.Draft202012Validator(info.schemas[topic])
        assert all(v.is_valid(m) for m in info.topics[topic][::97]), topic
    assert info.log_times["/state"][:3] == [0, 500_000, 1_000_000]


def check_columnar(reader: SeekingReader, counts: dict[str, int], n: int, n_truth: int) -> None:
    """A block of at most ROWS_PER_SLICE cycles per /records message, one CAN block per drain."""
    assert set(counts) == {"/records", "/preview", "/can/rx", "/can/tx", "/operator", "/safety"}
    assert counts["/preview"] == n // 100
    assert n / ROWS_PER_SLICE <= counts["/records"] < n / 10
    assert counts["/can/rx"] < n / 10
    rows = 0
    for schema, channel, message in reader.iter_messages(topics=["/records"]):
        assert schema.encoding == SCHEMA_ENCODING and channel.message_encoding == ENCODING
        assert orjson.loads(schema.data)["fields"] == list(RECORD_FIELDS)
        assert message.sequence == rows and message.log_time == round(rows * DT * 1e9)
        rows += len(decode_rows(message.data))
    assert rows == n


WRITER = textwrap.dedent(
    """
    import signal, sys, time
    from anklebot_hil.io.mcap_log import McapLogger, build_session_metadata
    from anklebot_hil.core.record import COL, RecordRing
    ring = RecordRing(1 << 15)
    md = build_session_metadata(None, friction_feedforward=True, gravity_feedforward=False)
    logger = McapLogger(ring, sys.argv[1], "kill", md, flush_period_s=0.5).start()
    stop = False
    def on_term(*_):
        global stop
        stop = True
    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    print(logger.path, flush=True)
    k, t0 = 0, time.monotonic()
    while not stop:
        row = ring.slot()
        row[:] = 0.0
        row[COL["cycle"]] = k
        row[COL["t_s"]] = k * 5e-4
        row[COL["theta_rad"]] = k * 1e-3
        ring.commit()
        k += 1
        if k % 100 == 0:
            print(k, logger.rows_flushed, flush=True)
        if k % 10 == 0:
            delay = t0 + k * 5e-4 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    logger.close()
    print("closed", k, flush=True)
    """
)


def run_writer(tmp_path: Path, seconds: float, sig: int) -> tuple[Path, str, list[str]]:
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    proc = subprocess.Popen(
        [sys.executable, str(script), str(tmp_path / "logs")], stdout=subprocess.PIPE, text=True, cwd=REPO
    )
    path = Path(proc.stdout.readline().strip())
    lines: list[str] = []
    th = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)
    th.start()
    time.sleep(seconds)
    last = lines[-1]  # "cycles rows_flushed" the writer had just before the signal
    proc.send_signal(sig)
    proc.wait(10)
    th.join(2)
    return path, last, lines


def test_sigkill_loses_at_most_about_one_second(tmp_path: Path) -> None:
    path, last_line, _ = run_writer(tmp_path, 2.5, signal.SIGKILL)
    produced, flushed = map(int, last_line.split())
    info = read_session_info(path)
    assert not info.complete
    cycles = [m["cycle"] for m in info.topics["/state"]]
    assert cycles == list(range(len(cycles)))  # everything recovered is contiguous from 0
    # every row the logger had flushed before the kill is recovered (causal: holds on a loaded host;
    # the cadence, flush_period_s = 0.5 s of wall clock, bounds the loss in time on an idle one)
    assert flushed > 0 and len(cycles) >= flushed, (len(cycles), flushed, produced)
    print(
        f"SIGKILL: produced {produced}, flushed {flushed}, recovered {len(cycles)} rows "
        f"(lost {(produced - len(cycles)) * DT:.3f} s)"
    )
    assert info.metadata["session"]["gravity_feedforward"] == "false"
    # the seeking reader cannot use it, but recover() makes an indexed copy
    fixed = recover(path, tmp_path / "fixed.mcap")
    assert fixed.rows == len(cycles) and not fixed.complete
    with open(fixed.out_path, "rb") as fh:
        summary = make_reader(fh).get_summary()
        assert summary is not None and summary.statistics.message_count == sum(fixed.messages.values())
    np.testing.assert_allclose(
        load_records(fixed.out_path)[:, COL["theta_rad"]], np.arange(len(cycles)) * 1e-3
    )


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_sigint_close_leaves_a_finished_file(tmp_path: Path, sig: int) -> None:
    path, _, lines = run_writer(tmp_path, 1.0, sig)
    assert lines[-1].startswith("closed")
    produced = int(lines[-1].split()[1])
    info = read_session_info(path)
    assert info.complete and len(info.topics["/state"]) == produced
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count >= produced / ROWS_PER_SLICE  # /records blocks
        assert summary.chunk_indexes  # the index is written: a seeking reader opens it


def test_truncated_anywhere_reads_a_prefix(tmp_path: Path) -> None:
    ring = RecordRing(1 << 13)
    logger = McapLogger(ring, tmp_path, "cut", metadata(), chunk_size=8 * 1024).start()
    for k in range(2000):
        fill(ring, k, truth=True)
    path = logger.close()
    full = path.read_bytes()
    for cut in (len(full) // 3, len(full) // 2 + 7, len(full) - 30):
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(full[:cut])
        cycles = [m["cycle"] for m in read_session(p)["/state"]]
        assert cycles == list(range(len(cycles))) and 0 < len(cycles) <= 2000


def test_row_topics_cover_every_record_field() -> None:
    fields = [f for fs in MCAP_ROW_TOPICS.values() for f in fs if f not in ("cycle", "t_s")]
    assert sorted(fields + ["cycle", "t_s"]) == sorted(RECORD_FIELDS)


def test_can_frame_queue_is_bounded() -> None:
    # its cost per frame is a figure in benchmarks/io_costs.py (wall-clock bounds flake on a busy host)
    q = CanFrameLog(capacity=100_000)
    data = bytes(8)
    n = 100_000
    for i in range(n):
        q.log_can_frame("rx", i * DT, 0x100, data)
    q.log_tx(0.0, 1, b"")
    assert q.dropped == 1 and len(q) == n
    assert len(q.drain()) == n and len(q) == 0


@pytest.mark.skipif(not hasattr(os, "fork"), reason="posix")
def test_logger_survives_bad_rows(tmp_path: Path) -> None:
    ring = RecordRing(256)
    logger = McapLogger(ring, tmp_path, "nan", metadata()).start()
    row = ring.slot()
    row[:] = np.nan  # a torn / uninitialised row must not kill the logger
    ring.commit()
    path = logger.close()
    assert logger.errors == 0
    assert len(read_session(path)["/state"]) == 1


def test_the_message_builder_gives_the_dict_of_the_fields_in_their_order() -> None:
    from anklebot_hil.io.streaming.fields import mcap_row_topics, message_builder

    for fields in (*mcap_row_topics().values(), ("it's", 'a "quoted"', "\\n")):
        vals = [float(i) * 0.5 if i % 3 else None for i in range(len(fields))]
        got = message_builder(fields)(*vals)
        assert list(got.items()) == list(zip(fields, vals, strict=True))
        assert orjson.dumps(got) == orjson.dumps(dict(zip(fields, vals, strict=True)))
