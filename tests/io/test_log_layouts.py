"""The columnar MCAP layout: a third of the per-cycle JSON layout's bytes, nothing lost, and every
reader (load_records, replay, export, analyze, recover) reads logs of both layouts alike."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from anklebot_hil.app.session import run_emulated
from anklebot_hil.core.record import COL, records_digest
from anklebot_hil.device.profile import load_profile
from anklebot_hil.evaluation.analyze import load_session
from anklebot_hil.evaluation.export import export_session
from anklebot_hil.evaluation.replay import replay_file
from anklebot_hil.io.mcap_columns import (
    ColumnsError,
    decode_can,
    decode_rows,
    encode_can,
    encode_rows,
    schema_fields,
)
from anklebot_hil.io.mcap_log import build_session_metadata
from anklebot_hil.io.mcap_recover import load_records, read_session_info, recover
from anklebot_hil.io.outputs import Outputs

LAYOUTS = ("json", "columns")


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The same 10 s lockstep session (deterministic) logged live by the daemon's I/O process, per layout
    (10 s: a 3 s file is a third metadata, schemas and index, which the per-hour figure does not have);
    ``json`` is the layout every log had before the columnar one."""
    d = tmp_path_factory.mktemp("layouts")
    profile = load_profile()
    out = {}
    for layout in LAYOUTS:
        md = build_session_metadata(profile, user=1, experiment=1, device_id="lay")
        outputs = Outputs(device_id="lay", log_dir=d / layout, metadata=md, log_layout=layout)
        try:
            run_emulated(profile, experiment=1, duration_s=10, seed=1, outputs=outputs, keep_records=False)
        finally:
            out[layout] = Path(outputs.close()["mcap"])
    return out


def test_columnar_log_is_at_most_a_third_of_the_json_log(logs: dict[str, Path]) -> None:
    old, new = (logs[k].stat().st_size for k in LAYOUTS)
    assert new <= old / 3, (old, new)  # measured 0.30 (10 s); benchmarks/log_size.py: per hour


def test_both_layouts_hold_the_same_rows_and_frames(logs: dict[str, Path]) -> None:
    old, new = (load_records(logs[k]) for k in LAYOUTS)
    assert len(new) == 20000 and records_digest(old) == records_digest(new)  # all but wall-clock compute_s
    old_info, new_info = (read_session_info(logs[k]) for k in LAYOUTS)
    assert new_info.columnar and not old_info.columnar
    for topic in ("/state", "/estimates", "/commands", "/timing", "/truth", "/safety"):
        a, b = old_info.topics[topic], new_info.topics[topic]
        assert len(a) == len(b) > 0, topic
        drop = {"compute_s"}  # wall clock
        assert [{k: v for k, v in m.items() if k not in drop} for m in a] == [
            {k: v for k, v in m.items() if k not in drop} for m in b
        ], topic
        assert old_info.log_times[topic] == new_info.log_times[topic], topic


@pytest.mark.parametrize("layout", LAYOUTS)
def test_replay_export_analyze_recover_read_both_layouts(
    logs: dict[str, Path], layout: str, tmp_path: Path
) -> None:
    path = logs[layout]
    rec = load_records(path)
    assert all(replay_file(path).identical.values())  # bit-exact replay
    res = export_session(path, "parquet", tmp_path)
    table = pq.read_table(next(p for p in res.paths if p.name.endswith(".cycles.parquet")))
    assert table.num_rows == len(rec)
    assert np.array_equal(table.column(0).to_numpy(), rec[:, COL["cycle"]])
    assert load_session(path).records.shape == rec.shape
    rep = recover(path, tmp_path / "r.mcap")
    assert rep.rows == len(rec) and rep.complete
    assert records_digest(load_records(tmp_path / "r.mcap")) == records_digest(rec)


def test_codec_is_bit_exact_and_refuses_damage() -> None:
    rng = np.random.default_rng(3)
    rows = rng.normal(size=(200, 36))
    rows[:, 0] = np.arange(200)
    rows[5, 3], rows[6, 3], rows[7, 3] = np.nan, np.inf, -0.0
    rows[8, 4] = np.frombuffer(np.uint64(0x7FF8DEADBEEF0001).tobytes(), np.float64)[0]  # a NaN payload
    data = encode_rows(rows)
    assert decode_rows(data).tobytes() == rows.tobytes()
    with pytest.raises(ColumnsError, match="bad header or length"):
        decode_rows(data[:-1])
    frames = [(0.0005, 0x181, b"\x01\x02\x03"), (0.0005, 0x7FF, b""), (0.001, 0x201, bytes(range(8)))]
    assert decode_can(encode_can(frames)) == frames
    with pytest.raises(ColumnsError):
        decode_can(encode_can(frames)[:-2])
    with pytest.raises(ColumnsError, match="codec"):
        schema_fields(b'{"kind": "records", "fields": ["cycle"], "codec": "something else"}')


def test_columnar_log_has_a_foxglove_decodable_preview_equal_to_the_records(logs: dict[str, Path]) -> None:
    """``/preview``: every 100th cycle as JSON with a jsonschema schema (what Foxglove decodes and
    plots), read with the plain ``mcap`` reader; each message equals its row of ``/records``."""
    import json

    from mcap.reader import make_reader

    from anklebot_hil.io.streaming.fields import PREVIEW_TOPIC, preview_fields
    from anklebot_hil.io.streaming.schema import validator

    rec = load_records(logs["columns"])
    by_cycle = {int(c): i for i, c in enumerate(rec[:, COL["cycle"]])}
    with open(logs["columns"], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        (ch,) = (c for c in summary.channels.values() if c.topic == PREVIEW_TOPIC)
        schema = summary.schemas[ch.schema_id]
        assert (ch.message_encoding, schema.encoding, schema.name) == (
            "json", "jsonschema", "anklebot_hil.mcap_preview")  # fmt: skip
        assert json.loads(schema.data)["required"] == list(preview_fields())
        msgs = [(m.log_time, json.loads(m.data)) for _, _, m in reader.iter_messages(topics=[PREVIEW_TOPIC])]
    assert [m["cycle"] for _, m in msgs] == list(range(0, 20000, 100))  # 20 Hz of the 2 kHz session
    check = validator("mcap_preview.json")
    for log_time, m in msgs:
        check.validate(m)
        row = rec[by_cycle[m["cycle"]]]
        assert log_time == round(m["t_s"] * 1e9)
        for k, v in m.items():
            want = row[COL[k]]
            assert (v is None and np.isnan(want)) or v == want, (m["cycle"], k, v, want)
    # the project's readers take the rows from /records and leave /preview as the JSON it is
    info = read_session_info(logs["columns"])
    assert len(info.topics["/state"]) == 20000 and len(info.topics[PREVIEW_TOPIC]) == 200
    assert not any(PREVIEW_TOPIC in t for t in read_session_info(logs["json"]).topics)  # JSON layout: none
