"""The session catalogue (DuckDB): index a directory with damaged files, list filters, SQL, a demo
registers itself, and a second writer waits for (or is told about) the one holding the file."""

from __future__ import annotations

import subprocess
import sys
from datetime import datetime
from pathlib import Path

import numpy as np
import orjson
import pytest
from typer.testing import CliRunner

from anklebot_hil.app.cli import app
from anklebot_hil.app.session import run_emulated
from anklebot_hil.core.record import COL
from anklebot_hil.device.profile import load_profile
from anklebot_hil.evaluation.catalogue import Catalogue, CatalogueLocked, default_path
from anklebot_hil.io.offline_log import write_records_mcap


@pytest.fixture(scope="module")
def logdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """27 sessions of 7 s (users 1-3, 1-27 March 2026, every 9th with VELOCITY latched) + 3 damaged."""
    d = tmp_path_factory.mktemp("catalogue")
    profile = load_profile()
    res = run_emulated(profile, experiment=1, duration_s=7, seed=1)  # segments > the 2 s metrics drop
    for i in range(27):
        rec = res.records.copy()
        rec[:, COL["user"]] = 1 + i % 3
        if i % 9 == 0:
            rec[1000:, COL["flags"]] = 4  # VELOCITY
        start = f"2026-03-{i + 1:02d}T10:00:00+00:00"
        summary = {**res.summary, "user": 1 + i % 3}
        write_records_mcap(d / f"s{i:02d}.mcap", rec, profile, summary, extra={"start_utc": start})
    good = (d / "s00.mcap").read_bytes()
    (d / "empty.mcap").write_bytes(b"")
    (d / "garbage.mcap").write_bytes(b"not an mcap file at all" * 10)
    (d / "cut.mcap").write_bytes(good[:400])
    return d


def test_index_registers_27_and_lists_3_damaged(logdir: Path) -> None:
    r = CliRunner().invoke(app, ["sessions", "index", str(logdir)])
    assert r.exit_code == 0, r.output
    assert "27 session(s) registered" in r.output and "3 damaged file(s)" in r.output
    assert {
        line.split(":")[1].strip().rsplit("/", 1)[-1]
        for line in r.output.splitlines()
        if line.startswith("damaged:")
    } == {
        "empty.mcap",
        "garbage.mcap",
        "cut.mcap",
    }
    names, rows = Catalogue(default_path(logdir)).query(
        "SELECT count(*) AS n, count(DISTINCT path) AS p FROM sessions"
    )
    assert rows == [{"n": 27, "p": 27}]


def test_list_filters_by_user_since_and_flag(logdir: Path) -> None:
    cat = Catalogue(default_path(logdir))
    cat.index(logdir)
    assert len(cat.find()) == 27
    u2 = cat.find(user=2)
    assert len(u2) == 9 and {r["user_id"] for r in u2} == {2}
    since = cat.find(since=datetime.fromisoformat("2026-03-25T00:00:00+00:00"))
    assert sorted(Path(r["path"]).name for r in since) == ["s24.mcap", "s25.mcap", "s26.mcap"]
    vel = cat.find(flag="VELOCITY")
    assert sorted(Path(r["path"]).name for r in vel) == ["s00.mcap", "s09.mcap", "s18.mcap"]
    assert all(r["flags_latched"] == ["VELOCITY"] for r in vel)
    row = cat.find(user=1)[-1]
    assert row["profile_name"] == "anklebot" and len(row["profile_sha256"]) == 64
    assert row["cycles"] == 14000 and row["duration_s"] == pytest.approx(13999 * 5e-4)
    assert row["size_bytes"] == Path(row["path"]).stat().st_size and row["experiment"] == 1
    r = CliRunner().invoke(
        app, ["sessions", "list", "--db", str(default_path(logdir)), "--user", "1", "--flag", "VELOCITY"]
    )
    assert r.exit_code == 0, r.output
    assert [ln.rsplit("/", 1)[-1] for ln in r.output.splitlines()[1:] if ln.endswith(".mcap")] == [
        "s18.mcap",
        "s09.mcap",
        "s00.mcap",
    ]  # newest first


def test_query_reads_estimates(logdir: Path) -> None:
    cat = Catalogue(default_path(logdir))
    cat.index(logdir)
    _, rows = cat.query(
        "SELECT count(DISTINCT e.path) AS n, bool_and(nrmse >= 0) AS ok"
        " FROM estimates e JOIN sessions s USING (path)"
    )
    assert rows == [{"n": 27, "ok": True}]
    r = CliRunner().invoke(
        app,
        [
            "sessions",
            "query",
            "SELECT user_id, count(*) AS n FROM sessions GROUP BY 1 ORDER BY 1",
            "--db",
            str(default_path(logdir)),
        ],
    )
    assert r.exit_code == 0 and r.output.splitlines() == ["user_id\tn", "1\t9", "2\t9", "3\t9"]
    r = CliRunner().invoke(app, ["sessions", "query", "SELEC nonsense", "--db", str(default_path(logdir))])
    assert r.exit_code != 0 and "query:" in r.output and "Traceback" not in r.output


def test_a_demo_registers_itself_and_keeps_its_own_summary(tmp_path: Path) -> None:
    for user in (2, 3):
        r = CliRunner().invoke(
            app, ["demo", "--duration", "0.5", "--output", str(tmp_path), "--user", str(user)]
        )
        assert r.exit_code == 0, r.output
    rows = Catalogue(default_path(tmp_path)).find()
    logs = sorted(tmp_path.glob("*.mcap"))
    assert len(logs) == 2 and sorted(r["path"] for r in rows) == [str(p.resolve()) for p in logs]
    assert [r["user_id"] for r in Catalogue(default_path(tmp_path)).find(user=2)] == [2]
    assert all(r["cycles"] == 1000 for r in rows)
    summaries = {p: orjson.loads(p.with_suffix(".summary.json").read_bytes()) for p in logs}  # one each
    assert sorted(s["user"] for s in summaries.values()) == [2, 3]
    latest = orjson.loads((tmp_path / "summary.json").read_bytes())
    assert latest["user"] == 3  # summary.json: a copy of the latest session's


HOLD = "import duckdb, sys; c = duckdb.connect(sys.argv[1]); print('held', flush=True); sys.stdin.read()"


def test_second_writer_waits_or_says_locked(logdir: Path, tmp_path: Path) -> None:
    db = tmp_path / "shared.duckdb"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(db)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        with pytest.raises(CatalogueLocked, match="locked by another process"):
            Catalogue(db, timeout_s=0.3).register_file(logdir / "s01.mcap")
    finally:
        assert holder.stdin is not None
        holder.stdin.close()  # the other writer finishes
        holder.wait(30)
    Catalogue(db, timeout_s=30).register_file(logdir / "s01.mcap")
    assert len(Catalogue(db).find()) == 1
    assert np.isfinite(Catalogue(db).find()[0]["duration_s"])
