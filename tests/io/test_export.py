"""``anklebot-hil export``: a session log to Parquet, CSV and MATLAB .mat, read back equal to the MCAP.

Two logs: a short lockstep demo session with an encoder dropout (cycles, truth, /safety events), and a
log written by the same :class:`McapLogger` from that session's records with operator commands and
gate audit records queued (the ``/operator`` and ``/command_audit`` channels a lockstep demo without
Zenoh does not have). Each export is read back with pyarrow, the ``csv`` module and
``scipy.io.loadmat`` and compared with the log's decoded rows (``load_records``, ``read_session_info``).
"""

from __future__ import annotations

import csv
import re
from collections import deque
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import orjson
import pyarrow.parquet as pq
import pytest
import scipy.io
from typer.testing import CliRunner

from anklebot_hil.app.cli import app
from anklebot_hil.app.demo import run_demo
from anklebot_hil.core.record import COL, RecordRing, record_fields
from anklebot_hil.device.profile import load_profile
from anklebot_hil.evaluation.export import matlab_name
from anklebot_hil.io.mcap_damage import MCAP_MAGIC
from anklebot_hil.io.mcap_log import McapLogger, build_session_metadata
from anklebot_hil.io.mcap_recover import load_records, read_session_info
from anklebot_hil.io.streaming.fields import INT_FIELDS
from anklebot_hil.io.streaming.schema import validator
from anklebot_hil.safety import MASK_NAMES
from anklebot_hil.safety.flags import FLAGS

FLAG_COLUMNS = [f"flag_{f.name}" for f in FLAGS]
MATLAB_ID = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,62}$")

OPERATOR = [  # (t_s, verb, args, reply) as the loop's CommandInbox.audit holds them
    (0.05, "set_mode", {"mode": "resistive"}, {"ok": True, "verb": "set_mode", "result": {"args": {}}}),
    (None, "reset_faults", {}, {"ok": False, "verb": "reset_faults", "error": "fault persists"}),
]
AUDIT = [  # the command gate's records (commands/gate.py)
    {
        "t_unix_s": 1766664000.123456,
        "latency_s": 0.00042,
        "identity": {"user": "operator", "zid": "a1b2c3", "verified": True, "claimed": None},
        "verb": "set_mode",
        "args": {"mode": "resistive"},
        "outcome": "applied",
        "reply": {"ok": True, "verb": "set_mode", "result": {"args": {"mode": "resistive"}}},
    },
    {
        "t_unix_s": 1766664001.5,
        "latency_s": 0.0,
        "identity": {"user": "observer", "zid": None, "verified": False, "claimed": "someone"},
        "verb": "enable_motor",
        "args": {},
        "outcome": "rejected",
        "reply": {"ok": False, "verb": "enable_motor", "error": "rate limited"},
    },
]


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("export")
    run_demo(
        load_profile(), duration_s=1.0, output=out / "demo", quiet=True, faults=["drop:encoder@0.5+0.02"]
    )
    (demo,) = (out / "demo").glob("*.mcap")
    # the same records through the logger, with operator commands and gate audit records queued
    records = load_records(demo)[:600]
    records[100:200, COL["true_theta_rad"] : COL["true_tau_a_nm"] + 1] = np.nan  # no truth, as on a robot
    records[50, COL["seq_enc"]] = records[7, COL["tau_lc_nm"]] = np.nan  # missing values: null / NaN
    for rec in AUDIT:
        validator("mcap_command_audit.json").validate(rec)
    inbox = SimpleNamespace(audit=deque(OPERATOR), command_audit=deque(AUDIT))
    ring = RecordRing(1 << 12)
    md = build_session_metadata(load_profile(), user=1, experiment=1, device_id="audit")
    logger = McapLogger(
        ring, out / "audit", "audit", md, inbox=inbox, flag_names=MASK_NAMES, poll_period_s=3600
    )
    logger.start()
    for row in records:
        ring.slot()[:] = row
        ring.commit()
    logger.drain()
    audit = logger.close()
    assert audit is not None
    return {"demo": demo, "audit": audit}


def export(path: Path, fmt: str, out: Path) -> list[Path]:
    res = CliRunner().invoke(app, ["export", str(path), "--format", fmt, "--out", str(out)])
    assert res.exit_code == 0, res.output
    return sorted(p for p in out.iterdir())


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def expected_flags(records: np.ndarray) -> dict[str, np.ndarray]:
    f = records[:, COL["flags"]].astype(np.int64)
    return {f"flag_{s.name}": (f >> s.bit) & 1 == 1 for s in FLAGS}


def events_of(path: Path) -> tuple[list[dict], list[dict]]:
    info = read_session_info(path, topics={"/safety", "/operator", "/command_audit"})
    return info.topics["/safety"] + info.topics["/operator"], info.topics["/command_audit"]


@pytest.mark.parametrize("which", ["demo", "audit"])
def test_parquet_round_trip_is_bit_exact(logs: dict[str, Path], tmp_path: Path, which: str) -> None:
    path = logs[which]
    records = load_records(path)
    files = export(path, "parquet", tmp_path)
    assert [p.name for p in files] == [
        f"{path.stem}.{t}.parquet" for t in ("command_audit", "cycles", "events")
    ]
    cyc = pq.read_table(tmp_path / f"{path.stem}.cycles.parquet")
    if which == "audit":  # the missing values: NaN in float columns, null in integer ones
        assert cyc.column("seq_enc").null_count == 1 and np.isnan(cyc.column("tau_lc_nm")[7].as_py())
        assert np.isnan(cyc.column("true_tau_a_nm").to_numpy()).sum() == 100
    assert cyc.column_names == [*record_fields(), *FLAG_COLUMNS]
    assert cyc.num_rows == len(records) > 0
    for name in record_fields():
        col = cyc.column(name)
        if name in INT_FIELDS:
            assert str(col.type) == "int64", name
            got = col.cast("float64").fill_null(np.nan).to_numpy()
            assert np.array_equal(got, records[:, COL[name]], equal_nan=True), name
        else:
            assert np.array_equal(bits(col.to_numpy()), bits(records[:, COL[name]])), name  # bit for bit
    for name, want in expected_flags(records).items():
        assert cyc.column(name).to_pylist() == want.tolist(), name
    schema = cyc.schema
    assert schema.field("theta_rad").metadata[b"unit"] == b"rad"
    assert schema.field("tau_cmd_nm").metadata[b"unit"] == b"N m"
    assert schema.field("bv_nms_per_rad").metadata[b"unit"] == b"N m s/rad"
    assert orjson.loads(schema.metadata[b"anklebot_hil.session"])["user"] == "1"
    events, audit = events_of(path)
    ev = pq.read_table(tmp_path / f"{path.stem}.events.parquet").to_pylist()
    assert len(ev) == len(events) and len(events) >= (2 if which == "audit" else 3)
    assert sorted(orjson.dumps(orjson.loads(e["message_json"])) for e in ev) == sorted(
        map(orjson.dumps, events)
    )
    for e in ev:
        msg = orjson.loads(e["message_json"])
        if e["source"] == "/safety":
            assert (e["cycle"], e["flags"], e["severity"]) == (msg["cycle"], msg["flags"], msg["severity"])
            assert e["active"] == ",".join(msg["active"]) and e["event"] == msg["severity_name"]
        else:
            assert e["event"] == msg["verb"] and e["ok"] is msg["reply"]["ok"] and e["t_s"] == msg["t_s"]
    au = pq.read_table(tmp_path / f"{path.stem}.command_audit.parquet").to_pylist()
    assert len(au) == len(audit) == (2 if which == "audit" else 0)
    for got, want in zip(au, audit, strict=True):
        assert (got["verb"], got["outcome"], got["user"], got["zid"], got["verified"], got["claimed"]) == (
            want["verb"], want["outcome"], *want["identity"].values())  # fmt: skip
        assert got["t_unix_s"] == want["t_unix_s"] and got["latency_s"] == want["latency_s"]
        assert (
            orjson.loads(got["args_json"]) == want["args"]
            and orjson.loads(got["reply_json"]) == want["reply"]
        )
        assert got["ok"] is want["reply"]["ok"] and got["error"] == want["reply"].get("error")


def _csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize("which", ["demo", "audit"])
def test_csv_round_trip_to_repr_precision(logs: dict[str, Path], tmp_path: Path, which: str) -> None:
    path = logs[which]
    records = load_records(path)
    export(path, "csv", tmp_path)
    rows = _csv(tmp_path / f"{path.stem}.cycles.csv")
    assert list(rows[0]) == [*record_fields(), *FLAG_COLUMNS] and len(rows) == len(records)
    for name in record_fields():
        got = np.array([float(r[name]) if r[name] != "" else np.nan for r in rows])
        want = records[:, COL[name]]
        assert np.array_equal(got, want, equal_nan=True), name  # float(text) gives the logged double back
        if name in INT_FIELDS:
            assert all(re.fullmatch(r"-?\d+|", r[name]) for r in rows), name  # integers, not 3.0
    for name, want in expected_flags(records).items():
        assert [r[name] for r in rows] == ["true" if w else "false" for w in want], name
    events, audit = events_of(path)
    ev = _csv(tmp_path / f"{path.stem}.events.csv")
    assert sorted(r["message_json"] for r in ev) == sorted(orjson.dumps(m).decode() for m in events)
    au = _csv(tmp_path / f"{path.stem}.command_audit.csv")
    assert [(r["verb"], r["outcome"], float(r["t_unix_s"])) for r in au] == [
        (a["verb"], a["outcome"], a["t_unix_s"]) for a in audit
    ]


@pytest.mark.parametrize("which", ["demo", "audit"])
def test_mat_round_trip_is_bit_exact_with_matlab_names(
    logs: dict[str, Path], tmp_path: Path, which: str
) -> None:
    path = logs[which]
    records = load_records(path)
    (mat,) = export(path, "mat", tmp_path)
    assert mat.name == f"{path.stem}.mat"
    m = scipy.io.loadmat(mat, simplify_cells=True)
    assert {"cycles", "events", "command_audit", "units", "session"} <= set(m)
    cyc = m["cycles"]
    assert list(cyc) == [*record_fields(), *FLAG_COLUMNS]
    for name in record_fields():  # every number a double, NaN where missing, bit for bit
        assert cyc[name].dtype == np.float64 and len(cyc[name]) == len(records), name
        assert np.array_equal(bits(cyc[name]), bits(records[:, COL[name]])), name
    for name, want in expected_flags(records).items():
        assert np.array_equal(cyc[name].astype(bool), want), name
    assert m["units"]["cycles"]["theta_rad"] == "rad" and m["units"]["cycles"]["dtheta_rad_s"] == "rad/s"
    assert m["session"]["source"] == str(path) and m["session"]["user"] == "1"
    for struct in ("cycles", "events", "command_audit", "units", "session"):
        assert all(MATLAB_ID.match(k) for k in m[struct]), struct
    events, audit = events_of(path)
    ev = m["events"]
    msgs = np.atleast_1d(ev["message_json"]).tolist()
    assert sorted(msgs) == sorted(orjson.dumps(x).decode() for x in events)
    safety = [x for x in events if "cycle" in x]
    ev_cycle = np.atleast_1d(ev["cycle"])
    assert np.array_equal(ev_cycle[np.isfinite(ev_cycle)], [x["cycle"] for x in safety])
    au = m["command_audit"]
    assert np.atleast_1d(au["t_unix_s"]).tolist() == [a["t_unix_s"] for a in audit]
    assert np.atleast_1d(au["verb"]).tolist() == [a["verb"] for a in audit]


def test_matlab_names_are_valid_unique_identifiers() -> None:
    taken: set[str] = set()
    long = "est_" + "x" * 80 + "_nm"
    names = [matlab_name(n, taken) for n in ("theta_rad", "2nd-try", long, long, "_x", "a.b")]
    assert names[0] == "theta_rad" and names[1] == "x2nd_try" and names[4] == "x_x" and names[5] == "a_b"
    assert len(names[2]) == 63 and names[3] != names[2] and len(names[3]) <= 63
    assert all(MATLAB_ID.match(n) for n in names)


def test_bad_input_one_line_nonzero_nothing_written(logs: dict[str, Path], tmp_path: Path) -> None:
    good = logs["demo"].read_bytes()
    cases = {
        "missing": None,
        "empty": b"",
        "text": b"hello, this is a text file\n" * 20,
        "magic_only": MCAP_MAGIC,
        "cut100": good[:100],
        "flipped_header": bytes(b ^ 0xFF for b in good[:8]) + good[8:],
    }
    runner = CliRunner()
    for name, data in cases.items():
        f = tmp_path / f"{name}.mcap"
        if data is not None:
            f.write_bytes(data)
        for fmt in ("parquet", "csv", "mat"):
            out = tmp_path / f"out_{name}_{fmt}"
            res = runner.invoke(app, ["export", str(f), "--format", fmt, "--out", str(out)])
            assert res.exit_code == 2, (name, fmt, res.output)
            lines = res.output.strip().splitlines()
            assert lines[-1].startswith(f"export: {f}") and "Traceback" not in res.output, (name, res.output)
            assert not out.exists(), (name, fmt)
    out = tmp_path / "out_format"
    res = runner.invoke(app, ["export", str(logs["demo"]), "--format", "xlsx", "--out", str(out)])
    assert (
        res.exit_code == 2
        and res.output.strip() == "export: --format 'xlsx': expected one of parquet, csv, mat"
    )
    assert not out.exists()


def test_truncated_log_exports_its_readable_cycles_and_says_so(logs: dict[str, Path], tmp_path: Path) -> None:
    good = logs["demo"].read_bytes()
    half = tmp_path / "half.mcap"
    half.write_bytes(good[: len(good) // 2])
    n = len(load_records(half))
    assert 0 < n < len(load_records(logs["demo"]))
    res = CliRunner().invoke(app, ["export", str(half), "--format", "parquet", "--out", str(tmp_path / "o")])
    assert res.exit_code == 0, res.output
    assert f"using the {n} readable cycles" in res.output
    assert pq.read_table(tmp_path / "o" / "half.cycles.parquet").num_rows == n


def test_progress_reports_reading_then_writing(logs: dict[str, Path], tmp_path: Path) -> None:
    from anklebot_hil.evaluation.export import export_session

    seen: list[tuple[str, float]] = []
    res = export_session(logs["demo"], "csv", tmp_path, progress=lambda stage, f: seen.append((stage, f)))
    reads = [f for stage, f in seen if stage == "read"]
    assert reads and reads == sorted(reads) and reads[-1] == 1.0  # bytes read of the file's size
    assert seen[len(reads) :] == [("write", 0.0), ("write", 1.0)]
    assert res.rows["cycles"] == 2000 and len(res.paths) == 3
