"""``analyze`` of fewer sessions than the statistics need, every user's time series, the profile said,
and the progress of ``analyze``, ``replay`` and ``identify`` reaching 100 % (issue #39)."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from anklebot_hil.app.cli import app
from anklebot_hil.app.demo import run_demo
from anklebot_hil.app.identify import identify_friction
from anklebot_hil.device.profile import DEFAULT_PROFILE, load_profile
from anklebot_hil.evaluation.replay import replay_file

LOGGED = f"profile: anklebot (embedded in the log; written from {DEFAULT_PROFILE})"


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two 9 s lockstep Experiment 1 sessions (3 s per mode), users 1 and 2."""
    out = []
    for u in (1, 2):
        d = tmp_path_factory.mktemp(f"user{u}")
        run_demo(load_profile(), user=u, duration_s=9.0, output=d, quiet=True, profile_path=DEFAULT_PROFILE)
        out += sorted(d.glob("*.mcap"))
    return out


def _analyze(files: list[Path], out: Path):  # noqa: ANN202
    res = CliRunner().invoke(app, ["analyze", *map(str, files), "-o", str(out), "--drop", "0.5"])
    assert res.exit_code == 0, res.output
    return res


def test_analyze_of_one_session_prints_its_metrics_and_what_needs_more(sessions: list[Path], tmp_path: Path):
    res = _analyze(sessions[:1], tmp_path)
    assert LOGGED in res.stderr.splitlines()
    assert "Experiment 1 passive: N = 1" in res.stdout
    assert "| Kruskal–Wallis and Dunn across estimators (per estimator) | 5 | 1 | needs more |" in res.stdout
    assert "| two-way ANOVA mode × trajectory (per cell) | 2 | 1 | needs more |" in res.stdout
    obs = pd.read_csv(tmp_path / "observations.csv")
    kf = obs[(obs["mode"] == "resistive") & (obs["estimator"] == "KF")].set_index("model")["nrmse"]
    row = f"| 1 | 1 | resistive | KF | {kf['active']:.3f} | {kf['interaction']:.3f} |"
    assert row in res.stdout  # the session's own values (columns: active, interaction model)
    report = (tmp_path / "report.md").read_text()
    assert "does not reproduce" not in report and "Kruskal–Wallis: estimators differ" not in report
    assert "Too few sessions for the statistics" in report
    stats = json.loads((tmp_path / "stats.json").read_text())
    assert stats["models"] == {} and stats["sessions_per_group"]["exp1_passive"] == 1
    assert [s["needs_n"] for s in stats["statistics_need_more"]] == [3, 3, 3, 2, 5]


def test_analyze_of_two_sessions_draws_every_user(sessions: list[Path], tmp_path: Path):
    res = _analyze(sessions, tmp_path)
    assert "Experiment 1 cooperative: N = 2" in res.stdout
    assert "| two-way ANOVA mode × trajectory (per cell) | 2 | 2 | enough |" in res.stdout
    assert "| 2 | 1 | passive | GMO |" in res.stdout
    figs = sorted(p.name for p in (tmp_path / "figures").glob("timeseries_*.png"))
    assert figs == ["timeseries_user1_exp1.png", "timeseries_user2_exp1.png"]
    assert "sessions (last: user2_exp1)" in res.stderr and "2/2" in res.stderr  # the bar's final state


def test_replay_progress_reaches_100_percent_and_says_the_profile(sessions: list[Path]):
    calls: list[tuple[str, float]] = []
    res = replay_file(sessions[0], progress=lambda stage, f: calls.append((stage, f)))
    assert all(res.identical.values())  # progress changes nothing
    reads = [f for s, f in calls if s == "read"]
    reps = [f for s, f in calls if s == "replay"]
    assert reads[-1] == 1.0 and reps[-1] == 1.0 and reps == sorted(reps)
    assert [s for s, _ in calls].index("replay") > len(reads) - 1  # read first, then replay
    cli = CliRunner().invoke(app, ["replay", str(sessions[0])])
    assert cli.exit_code == 0 and LOGGED in cli.stderr.splitlines(), cli.output


def test_identify_friction_progress_reaches_100_percent():
    calls: list[tuple[float, float]] = []
    identify_friction(load_profile(), slopes=[2.0], progress=lambda t, tot: calls.append((t, tot)))
    t, total = calls[-1]
    assert t == total  # the ramps end before the duration bound: the bar still completes (was ~40 %)
