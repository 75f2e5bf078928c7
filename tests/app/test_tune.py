"""``anklebot-hil tune`` (issue #40): replay as the objective, determinism, the fragment, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from anklebot_hil.app.cli import app
from anklebot_hil.app.config import load_config
from anklebot_hil.app.study import SessionSpec, run_session
from anklebot_hil.app.tune import run_tune
from anklebot_hil.core.record import COL
from anklebot_hil.device.profile import DEFAULT_PROFILE, load_profile
from anklebot_hil.evaluation.replay import load_replay, replay_records
from anklebot_hil.evaluation.summary import DEFAULT_DROP_S
from anklebot_hil.io.mcap_recover import load_records
from anklebot_hil.io.offline_log import write_records_mcap
from anklebot_hil.observers import bank


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two short lockstep sessions (Experiment 2, 4 s: one 2-s passive segment after the drop)."""
    d = tmp_path_factory.mktemp("sessions")
    for user in (1, 2):
        run_session(
            str(DEFAULT_PROFILE), SessionSpec(user, 2, 10 + user, 4.0), 2000.0, DEFAULT_DROP_S, str(d)
        )
    return d


def test_replay_of_one_observer_equals_the_logged_estimates_bit_for_bit(sessions: Path) -> None:
    """The objective's replay (one instance at a time) at unchanged parameters is the daemon's output."""
    records, setup, _, _ = load_replay(sessions / "user1_exp2.mcap")
    names = bank.names()
    for inst in ("kf_int", "gmo_int", "kfm_int", "sakf_int"):
        i = names.index(inst)
        est = replay_records(records, setup, only=[i])[:, 0]
        logged = records[:, COL[bank.columns()[i]]]
        assert len(est) == 8000
        assert np.array_equal(est, logged, equal_nan=True), inst


def _tune(sessions: Path, out: Path) -> dict:
    res = run_tune(
        [sessions / "user1_exp2.mcap"],
        out,
        eval_sessions=[sessions / "user2_exp2.mcap"],
        params=["kf_int.q", "gmo_int.K_I"],
        n_trials=5,
        seed=7,
        workers=1,
    )
    return {"best": res.best_params(), "res": res}


def test_same_seed_same_best_parameters_and_the_fragment_loads_as_daemon_config(
    sessions: Path, tmp_path: Path
) -> None:
    a, b = _tune(sessions, tmp_path / "a"), _tune(sessions, tmp_path / "b")
    assert a["best"] == b["best"]
    assert set(a["best"]) == {"kf_int", "gmo_int"}
    res = a["res"]
    assert (tmp_path / "a" / "optuna.db").stat().st_size > 0
    text = res.report.read_text()
    for inst in ("kf_int", "gmo_int"):
        assert f"## {inst}: " in text
    assert "| evaluation | 2 | passive |" in text and "| tuning | 2 | passive |" in text
    tuned = {r.instance: r for r in res.results if r.verdict == "tuned"}
    if res.fragment is None:
        assert not tuned
        return
    cfg = load_config(res.fragment)  # the fragment is a daemon config's [observers] table
    for r in tuned.values():
        for fld, v in r.after.items():
            assert getattr(cfg.observers, fld) == v
    for r in res.results:  # an overfitted or unchanged observer keeps the default
        if r.verdict != "tuned":
            for fld in r.after:
                assert getattr(cfg.observers, fld) == getattr(type(cfg.observers)(), fld)


@pytest.fixture(scope="module")
def no_load_cell(sessions: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("nolc") / "user1_exp2.mcap"
    rec = load_records(sessions / "user1_exp2.mcap")
    rec[:, COL["tau_lc_nm"]] = np.nan
    write_records_mcap(path, rec, load_profile(DEFAULT_PROFILE), {"rate_hz": 2000.0})
    return path


@pytest.mark.parametrize(
    ("args", "expect"),
    [
        (["{empty}"], "no sessions found"),
        (["{nolc}", "--eval", "{s}/user2_exp2.mcap"], "no load-cell torque"),
        (["{s}", "--param", "kf_act.q"], "not a tunable parameter"),
        (["{s}", "--param", "kf_int.nope"], "not a tunable parameter"),
        (["{s}", "--scheduler", "tcp://127.0.0.1:9"], "unreachable"),
    ],
)
def test_bad_input_one_line_nonzero_nothing_written(
    sessions: Path, no_load_cell: Path, tmp_path: Path, args: list[str], expect: str
) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "out"
    argv = [a.format(empty=empty, nolc=no_load_cell, s=sessions) for a in args]
    res = CliRunner().invoke(app, ["tune", *argv, "-o", str(out), "--trials", "1"])
    assert res.exit_code == 2, res.output
    err = res.stderr.strip()
    assert expect in err and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_study_with_an_unreachable_scheduler_is_one_line_and_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "study"
    res = CliRunner().invoke(
        app,
        ["study", "-o", str(out), "--users", "1", "--experiments", "2", "--scheduler", "tcp://127.0.0.1:9"],
    )
    assert res.exit_code == 2, res.output
    err = res.stderr.strip()
    assert "scheduler tcp://127.0.0.1:9 unreachable" in err and len(err.splitlines()) == 1, err
    assert not out.exists()
