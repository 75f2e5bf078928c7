"""Offline logs and replay: write_records_mcap round trip, bit-exact replay (offline and live logs), --set."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import orjson
import pytest
from typer.testing import CliRunner

from anklebot_hil.app.cli import app
from anklebot_hil.app.session import run_emulated
from anklebot_hil.core.record import COL
from anklebot_hil.device.profile import load_profile
from anklebot_hil.evaluation.replay import ReplayError, apply_sets, parse_set, replay_file, write_replay
from anklebot_hil.io.mcap_log import build_session_metadata
from anklebot_hil.io.mcap_recover import load_records, read_metadata, read_session_info
from anklebot_hil.io.offline_log import write_records_mcap
from anklebot_hil.observers import ESTIMATE_COLUMNS

EST = [COL[c] for c in ESTIMATE_COLUMNS]


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Experiment 1, 8 s (segments at 0, 2.67, 5.33 s), logged live and written offline afterwards."""
    from anklebot_hil.io.outputs import Outputs

    d = tmp_path_factory.mktemp("offline")
    profile = load_profile()
    md = build_session_metadata(profile, user=1, experiment=1, device_id="live")
    outputs = Outputs(device_id="live", log_dir=d / "live", metadata=md)
    try:
        res = run_emulated(profile, experiment=1, duration_s=8, seed=1, outputs=outputs)
    finally:
        live = Path(outputs.close()["mcap"])
    describe = [o.describe() for o in res.extras["daemon"].observers]
    offline = write_records_mcap(
        d / "offline.mcap", res.records, profile, res.summary, observers_describe=describe
    )
    return {"records": res.records, "summary": res.summary, "live": live, "offline": offline, "dir": d}


def test_session_has_the_mode_switches(session: dict) -> None:
    rec = session["records"]
    switches = np.flatnonzero(np.diff(rec[:, COL["mode"]])) + 1
    assert rec[switches, COL["t_s"]] == pytest.approx([8 / 3, 16 / 3], abs=1e-3)


def test_offline_file_round_trips_and_matches_the_live_layout(session: dict) -> None:
    rec = session["records"]
    assert np.array_equal(load_records(session["offline"]), rec, equal_nan=True)
    off = read_session_info(session["offline"], topics=set())
    live = read_session_info(session["live"], topics=set())
    assert off.complete and set(off.topics) == set(live.topics)
    assert off.schemas == live.schemas  # one definition of channels and schemas (mcap_log)
    md = off.metadata["session"]
    assert set(live.metadata["session"]) <= set(md)
    obs = orjson.loads(md["observers"])
    assert [o["column"] for o in obs] == list(ESTIMATE_COLUMNS)
    assert obs[1]["omegas_rad_s"] and obs[0]["params"]["gmo_k_i"] == 4.0
    assert float(md["ts_s"]) == 5e-4 and md["friction_feedforward"] in ("true", "false")
    assert list(session["dir"].glob(".offline_log_*")) == []  # private temp dir removed


@pytest.mark.parametrize("which", ["offline", "live"])
def test_replay_is_bit_exact(session: dict, which: str) -> None:
    res = replay_file(session[which])
    assert len(res.records) == len(session["records"])
    for j, c in enumerate(ESTIMATE_COLUMNS):
        assert np.array_equal(res.replayed[:, j], session["records"][:, EST[j]]), c
    assert all(res.identical.values())


def test_set_changes_only_its_observer_and_the_output_replays_exactly(session: dict, tmp_path: Path) -> None:
    res = replay_file(session["offline"], ["kf_int.q=0.5", "gmo_act.K_I=8"])
    same = res.identical
    assert not same["est_kf_int_nm"] and not same["est_gmo_act_nm"]
    assert same["est_gmo_int_nm"] and same["est_kfm_int_nm"] and same["est_kf_act_nm"]
    assert same["est_kfm_act_nm"]
    out = write_replay(res, tmp_path / "replayed.mcap")
    md = read_metadata(out)["session"]
    assert orjson.loads(md["replay_sets"]) == ["kf_int.q=0.5", "gmo_act.K_I=8"]
    assert orjson.loads(md["observer_params"])["gmo_act"]["gmo_k_i"] == 8.0
    again = replay_file(out)  # the new parameters come back from the metadata
    assert all(again.identical.values())
    assert np.array_equal(again.replayed, res.replayed)


def test_parse_set_validates_against_param_bounds() -> None:
    assert parse_set("kf_int.q=0.5") == ("kf_int", "q", 0.5)
    assert parse_set("gmo_act.K_I=8") == ("gmo_act", "K_I", 8.0)
    with pytest.raises(ReplayError, match=r"out of bounds \[0.1, 100\]"):
        parse_set("gmo_int.K_I=1000")
    with pytest.raises(ReplayError, match="not tunable"):
        parse_set("kf_int.K_I=5")
    with pytest.raises(ReplayError, match="observer.param=value"):
        parse_set("kf_int=5")
    with pytest.raises(ReplayError, match="not a number"):
        parse_set("kfm_act.r=abc")
    with pytest.raises(ReplayError):
        parse_set("kf_foo.q=0.1")
    from anklebot_hil.observers import ObserverParams

    p = apply_sets([ObserverParams()] * 6, ["kfm_act.r=0.01"])
    assert p[5].kfm_r == 0.01 and p[2].kfm_r == ObserverParams().kfm_r


def test_cli_replay(session: dict, tmp_path: Path) -> None:
    runner = CliRunner()
    r = runner.invoke(app, ["replay", str(session["offline"])])
    assert r.exit_code == 0, r.output
    assert "identical" in r.output and "NRMSE" in r.output
    out = tmp_path / "r.mcap"
    r = runner.invoke(app, ["replay", str(session["offline"]), "--set", "kf_act.r=0.01", "-o", str(out)])
    assert r.exit_code == 0, r.output
    assert "est_kf_act_nm" in r.output and out.exists()
    r = runner.invoke(app, ["replay", str(session["offline"]), "--set", "kf_act.q=99"])
    assert r.exit_code == 2 and "out of bounds" in r.output
