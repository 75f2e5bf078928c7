"""`study`, `identify` and `replay` on the CANopen profile (``--profile .../anklebot_canopen.toml``),
lockstep against the emulated CiA 402 drive and force sensor, compared with the DBC profile's results."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
from helpers.identification_cases import check_friction, check_impedance
from typer.testing import CliRunner

from anklebot_hil.app import identify as ident
from anklebot_hil.app.cli import app
from anklebot_hil.device.profile import load_profile

CANOPEN = "device_profiles/anklebot_canopen.toml"
DBC = "device_profiles/anklebot.toml"
KEY = ["user", "experiment", "trajectory", "mode", "estimator", "model"]


@pytest.fixture(scope="module")
def studies(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The same tiny study (user 1, Experiment 1, 8 s, seed 0) on both profiles, through the CLI."""
    out = {}
    for name, profile in (("canopen", CANOPEN), ("dbc", DBC)):
        d = tmp_path_factory.mktemp(f"study-{name}")
        args = ["study", "-o", str(d), "--users", "1", "--experiments", "1", "--duration", "8"]
        r = CliRunner().invoke(app, [*args, "--workers", "1", "--profile", profile])
        assert r.exit_code == 0, r.output
        out[name] = d
    return out


def test_study_on_the_canopen_profile_writes_the_dbc_profiles_observations(studies: dict[str, Path]) -> None:
    co = pd.read_csv(studies["canopen"] / "observations.csv")
    dbc = pd.read_csv(studies["dbc"] / "observations.csv")
    assert list(co.columns) == list(dbc.columns)
    assert len(co) == len(dbc) == 24  # 3 modes x (4 estimators x 2 models)
    pd.testing.assert_frame_equal(co[KEY], dbc[KEY])
    # the same robot and seed behind another bus: the same figures within 10 % (an 8 s session; the 60 s
    # demo agrees within 3 %, tests/device/test_canopen_daemon.py)
    assert (co["nrmse"] / dbc["nrmse"] - 1).abs().max() < 0.10, (co["nrmse"] / dbc["nrmse"]).describe()
    assert [p.name for p in (studies["canopen"] / "logs").glob("*.mcap")] == ["user1_exp1.mcap"]


def test_replay_of_a_canopen_study_log_is_bit_exact(studies: dict[str, Path]) -> None:
    log = studies["canopen"] / "logs" / "user1_exp1.mcap"
    r = CliRunner().invoke(app, ["replay", str(log)], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    assert "16000 cycles replayed: all 8 estimates identical to the recorded ones (bit for bit)" in r.output
    assert "anklebot-canopen" in r.output


def test_identify_on_the_canopen_profile_recovers_friction_and_impedance() -> None:
    """The DBC identification test's tolerances (friction 10 %, passive impedance 5 %), seed 1, through
    the CANopen daemon and emulator (NMT/SDO start-up, CiA 402 enable, torque in per mille)."""
    profile = load_profile(CANOPEN)
    fr = ident.identify_friction(profile, seed=1)
    assert fr.run.daemon.hw.name == "canopen"
    check_friction(profile, fr)
    check_impedance(profile, fr, 1, "passive")
