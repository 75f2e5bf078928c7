"""Closing the loop: the emulator's plant seed and the default-vs-identified NRMSE comparison."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from anklebot_hil.app.identify_compare import (
    Comparison,
    compare_tables,
    comparison_section,
    run_comparison,
    true_profile,
)
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.inproc_bus import inproc_pair
from anklebot_hil.device.profile import load_profile
from firmware_sim.firmware import Firmware


@pytest.fixture
def firmware():
    buses = []

    def make(seed: int, plant_seed: int | None) -> Firmware:
        bus, peer = inproc_pair()
        buses.extend((bus, peer))
        return Firmware(load_profile(), 2, bus, seed=seed, plant_seed=plant_seed)

    yield make
    for b in buses:
        b.shutdown()


def test_plant_seed_keeps_one_robot_and_user_across_session_seeds(firmware):
    _fw = firmware
    a, b = _fw(11, plant_seed=3), _fw(12, plant_seed=3)
    assert a.params == b.params  # same robot + user: what identify --seed 3 measured
    assert _fw(3, None).params == a.params  # = the plant of a session seeded 3
    assert _fw(11, None).params != _fw(12, None).params  # default: a plant per session seed
    for fw in (a, b):
        for _ in range(400):  # 0.2 s, past the patient's 0.12 s muscle delay
            fw.tick()
    assert a.truth.tau_a != b.truth.tau_a  # the patient's effort noise still follows seed


def test_true_profile_is_the_emulators_plant_for_that_seed(firmware):
    prof = true_profile(load_profile(), plant_seed=3)
    p = firmware(11, plant_seed=3).params  # user 2
    assert prof.robot.inertia_kgm2 == p.robot_inertia
    assert prof.robot.damping_nms_per_rad == p.robot_damping
    assert prof.friction.coulomb_nm == p.coulomb_friction
    assert prof.friction.static_nm == p.static_friction
    u2 = prof.user(2)
    assert u2.foot_inertia_kgm2 == p.foot_inertia
    assert (u2.resistive.damping_nms_per_rad, u2.resistive.stiffness_nm_per_rad) == p.impedance[
        Mode.RESISTIVE
    ]
    assert prof.robot.inertia_kgm2 != load_profile().robot.inertia_kgm2  # the seeded error is there


def _obs(values: dict[tuple[str, str, str], list[float]]) -> pd.DataFrame:
    rows = [
        {"trajectory": t, "mode": m, "estimator": e, "model": model, "nrmse": v}
        for (t, m, e), vs in values.items()
        for v in vs
        for model in ("interaction", "active")
    ]
    return pd.DataFrame(rows)


def test_comparison_is_per_condition_and_estimator_on_the_interaction_model():
    default = _obs({("sine", "passive", "GMO"): [0.2, 0.3, 0.4], ("sine", "passive", "KF"): [0.2, 0.2, 0.2]})
    ident = _obs({("sine", "passive", "GMO"): [0.1, 0.15, 0.2], ("sine", "passive", "KF"): [0.1, 0.3, 0.25]})
    ident.loc[ident["model"] == "active", "nrmse"] = 9.0  # the active model is not compared
    table = compare_tables(default, ident)
    assert list(table["estimator"]) == ["GMO", "KF"]
    assert table["default"].tolist() == [0.3, 0.2]
    assert table["identified"].tolist() == [0.15, 0.25]
    assert table["ratio"].tolist() == pytest.approx([0.5, 1.25])
    c = Comparison(table, Path("study-default"), Path("study-identified"))
    assert not c.never_worse
    assert c.mean_ratio == pytest.approx(0.875)
    text = "\n".join(comparison_section(c, plant_seed=3, seed=3))
    assert "| sine | passive | KF | 0.200 | 0.250 | 1.25 (worse) |" in text
    assert "worse than default in 1 of 2 cells" in text


def test_run_comparison_runs_three_studies_on_one_emulated_robot(tmp_path):
    """Short sessions (user 1, Exp 1-3, 3 s): the plumbing, not the figures (docs/identification.md)."""
    from anklebot_hil.device.profile import DEFAULT_PROFILE

    c = run_comparison(
        DEFAULT_PROFILE, DEFAULT_PROFILE, tmp_path, plant_seed=2, seed=2, users=[1], duration_s=3.0
    )
    # the same profile twice: the same sessions, bit for bit, so every ratio is exactly 1
    assert len(c.table) > 0 and (c.table["ratio"] == 1.0).all()
    assert (tmp_path / "emulator-truth.toml").exists()
    assert (
        load_profile(tmp_path / "emulator-truth.toml").robot.inertia_kgm2
        == true_profile(load_profile(), 2).robot.inertia_kgm2
    )
    for name in ("default", "identified", "truth"):
        assert (tmp_path / f"study-{name}" / "report.md").exists()
    assert "plant_seed" in (tmp_path / "study-truth" / "report.md").read_text()
    assert (c.table["truth"] != c.table["default"]).any()  # the daemon's model changed, the robot did not
