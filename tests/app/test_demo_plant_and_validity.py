"""``demo --plant-seed / --emulator-profile``, the profile each command says it uses, and the end summary's
metrics marked void when a stop latched, cycles overran or the loop fell behind real time (issue #39)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from anklebot_hil.app.cli import app
from anklebot_hil.device.profile import DEFAULT_PROFILE, Profile, load_profile
from anklebot_hil.evaluation.summary import metrics_validity
from anklebot_hil.identification.profile_writer import to_toml

SAID = f"profile: anklebot ({DEFAULT_PROFILE})"


def _demo(tmp_path: Path, *extra: str) -> tuple[dict, str]:
    """A 3 s lockstep Experiment 2 demo; (summary.json, stderr)."""
    out = tmp_path / f"d{len(list(tmp_path.iterdir()))}"
    res = CliRunner().invoke(app, ["demo", "-e", "2", "--duration", "3", "--no-log", "-o", str(out), *extra])
    assert res.exit_code == 0, res.output
    return json.loads((out / "summary.json").read_text()), res.stderr


def _tracking(s: dict) -> float:
    return s["tracking_rms_rad"]["passive"]["rms_error_rad"]


def test_demo_plant_seed_and_emulator_profile_choose_the_emulated_robot(tmp_path: Path):
    base, err = _demo(tmp_path)
    assert SAID in err.splitlines()
    same, _ = _demo(tmp_path, "--plant-seed", "0")  # the plant drawn from --seed 0 anyway: bit-identical
    assert _tracking(same) == _tracking(base)
    other, _ = _demo(tmp_path, "--plant-seed", "9")
    assert abs(_tracking(other) - _tracking(base)) > 1e-3
    d = load_profile(DEFAULT_PROFILE).model_dump(exclude={"source"})
    d["name"] = "stiff-user-1"
    d["users"]["1"]["passive"]["stiffness_nm_per_rad"] *= 3.0
    stiff = tmp_path / "stiff.toml"
    stiff.write_text(to_toml(Profile.model_validate(d)))
    emu, err = _demo(tmp_path, "--emulator-profile", str(stiff))
    assert f"emulated plant from: stiff-user-1 ({stiff})" in err.splitlines() and SAID in err.splitlines()
    assert abs(_tracking(emu) - _tracking(base)) > 1e-3


def test_demo_plant_seed_refused_with_the_emulator_process():
    res = CliRunner().invoke(app, ["demo", "--realtime", "--plant-seed", "3", "--no-log"])
    assert res.exit_code == 2 and "--plant-seed needs an in-process emulator" in res.stderr


def test_study_and_run_say_their_profile(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    import anklebot_hil.app.service as service
    import anklebot_hil.app.study as study

    monkeypatch.setattr(study, "run_study", lambda *a, **k: tmp_path / "report.md")
    res = CliRunner().invoke(app, ["study", "--users", "1", "--experiments", "1", "-o", str(tmp_path)])
    assert res.exit_code == 0 and SAID in res.stderr.splitlines(), res.output
    cfg = tmp_path / "daemon.toml"
    cfg.write_text(f'profile = "{DEFAULT_PROFILE}"\n[zenoh]\nenabled = false\n[log]\ndir = "{tmp_path}"\n')
    monkeypatch.setattr(service, "run_service", lambda *a, **k: 0)
    res = CliRunner().invoke(app, ["run", "--config", str(cfg)])
    assert res.exit_code == 0 and SAID in res.stderr.splitlines(), res.output


def test_a_latched_stop_voids_the_metrics_and_a_clean_run_does_not(tmp_path: Path):
    clean, _ = _demo(tmp_path)
    assert clean["metrics"] == {"valid": True, "void_because": []}
    out = tmp_path / "fault"
    args = [
        "demo",
        "-e",
        "2",
        "--duration",
        "3",
        "--no-log",
        "-o",
        str(out),
        "--fault",
        "drop:encoder@1.0+0.5",
    ]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    s = json.loads((out / "summary.json").read_text())
    assert s["metrics"]["valid"] is False
    assert s["metrics"]["void_because"][0].startswith("a safety stop latched (ENC_MISSING")
    assert "metrics VOID" in res.stderr and "ENC_MISSING" in res.stderr
    assert "Estimators: NRMSE" not in res.stderr  # no table of figures that do not stand
    res = CliRunner().invoke(
        app, ["demo", "-e", "2", "--duration", "3", "--no-log", "-o", str(tmp_path / "c")]
    )
    assert "Estimators: NRMSE" in res.stderr and "VOID" not in res.stderr


def test_metrics_validity_thresholds():
    ok = {"stops_latched": [], "cycles": 6000, "realtime": True}
    assert metrics_validity(**ok, overruns=60, speed_vs_realtime=0.95)["valid"]
    over = metrics_validity(**ok, overruns=61, speed_vs_realtime=0.95)
    assert over["void_because"] == ["61 of 6000 cycles overran (> 1%)"]
    slow = metrics_validity(**ok, overruns=0, speed_vs_realtime=0.85)
    assert slow["void_because"] == ["realtime factor 0.85 < 0.9"]
    lockstep = dict(ok, realtime=False)  # a lockstep run's speed says nothing about the loop
    assert metrics_validity(**lockstep, overruns=0, speed_vs_realtime=0.5)["valid"]
