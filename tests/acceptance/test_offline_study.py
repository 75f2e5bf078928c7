"""A tiny study end to end (CLI), then ``analyze`` on its logs gives the same observations."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
from typer.testing import CliRunner

from anklebot_hil.app.cli import app


def test_tiny_study_then_analyze(tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "study"
    args = ["study", "-o", str(out), "--users", "1-2", "--experiments", "1,2", "--duration", "6"]
    r = runner.invoke(app, [*args, "--workers", "2"])
    assert r.exit_code == 0, r.output
    report = out / "report.md"
    assert report.exists() and str(report) in r.output
    text = report.read_text()  # two users: the per-session metrics, not the six-user statistics
    assert "Too few sessions for the statistics" in text and "12.13" not in text
    logs = sorted((out / "logs").glob("*.mcap"))
    assert [p.name for p in logs] == [f"user{u}_exp{e}.mcap" for u in (1, 2) for e in (1, 2)]

    r = runner.invoke(app, ["analyze", str(out / "logs"), "-o", str(tmp_path / "an")])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "an" / "report.md").exists()
    figs = sorted(p.name for p in (tmp_path / "an" / "figures").glob("timeseries_*.png"))
    assert figs == [f"timeseries_user{u}_exp{e}.png" for u in (1, 2) for e in (1, 2)]  # every user
    a = pd.read_csv(out / "observations.csv")
    b = pd.read_csv(tmp_path / "an" / "observations.csv")
    pd.testing.assert_frame_equal(a, b)


def test_study_rejects_bad_ranges(tmp_path: Path) -> None:
    r = CliRunner().invoke(app, ["study", "-o", str(tmp_path), "--users", "a-b"])
    assert r.exit_code == 2 and "--users" in r.output
    r = CliRunner().invoke(app, ["analyze", str(tmp_path / "missing.mcap"), "-o", str(tmp_path)])
    assert r.exit_code == 2 and "no such file" in r.output
