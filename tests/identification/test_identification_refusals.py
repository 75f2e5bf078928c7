"""Identification requests refused before anything moves; identified.toml round-trips through the loader."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from anklebot_hil.app import identify as ident
from anklebot_hil.app.cli import app
from anklebot_hil.device.profile import load_profile
from anklebot_hil.identification.plan import SOFT_MARGIN
from anklebot_hil.identification.profile_writer import IncompleteIdentification, identified_profile, to_toml


def test_unknown_user_refused(profile):
    with pytest.raises(ident.IdentifyError, match="unknown user '9'"):
        ident.check_impedance(profile, 9, "passive", 7.7)


def test_mode_other_than_passive_or_resistive_refused(profile):
    with pytest.raises(ident.IdentifyError, match="mode 'cooperative'"):
        ident.check_impedance(profile, 1, "cooperative", 7.7)


def test_amplitude_above_torque_limit_refused(profile):
    with pytest.raises(ident.IdentifyError, match="torque limit 12.0"):
        ident.check_impedance(profile, 1, "passive", 12.5)


@pytest.mark.parametrize("theta_max", [0.6, 0.0, -0.1])
def test_theta_max_outside_hard_range_refused(profile, theta_max):
    with pytest.raises(ident.IdentifyError, match="outside the hard range"):
        ident.theta_max_for(profile, theta_max)


def test_theta_max_clipped_to_soft_range_with_margin_and_said(profile):
    th, note = ident.theta_max_for(profile)
    assert th == pytest.approx(0.45 - SOFT_MARGIN)
    assert "soft range" in note and "supervisor stays on" in note


@pytest.mark.parametrize("slope", [0.0, -1.0])
def test_non_positive_slope_refused(profile, slope):
    with pytest.raises(ident.IdentifyError, match="must be > 0"):
        ident.check_slopes(profile, [slope], 0.4)


def test_too_steep_slope_refused(profile):
    with pytest.raises(ident.IdentifyError, match="too steep"):
        ident.check_slopes(profile, [10.0], 0.4)
    ident.check_slopes(profile, list(ident.DEFAULT_SLOPES), 0.4)  # the defaults pass


def test_latched_safety_flag_refused():
    with pytest.raises(ident.IdentifyError, match="latched .*ESTOP"):
        ident.refuse_if_latched(["ESTOP"])
    ident.refuse_if_latched([])


def test_cli_refusal_says_nothing_moved(tmp_path: Path):
    res = CliRunner().invoke(
        app, ["identify", "impedance", "--user", "9", "--mode", "passive", "-o", str(tmp_path)]
    )
    assert res.exit_code == 2
    assert "refused (nothing moved)" in res.output and "unknown user" in res.output
    assert not (tmp_path / "logs").exists()  # no run started, no log


def _fitted(profile):
    fric = {"static_nm": 3.7, "coulomb_nm": 3.55, "viscous_total_nms": 0.65}
    users = {
        u: {
            "passive": {"I_hr": 0.027, "B_hr": 0.7, "K_hr": 18.0 + int(u)},
            "resistive": {"I_hr": 0.029, "B_hr": 2.0, "K_hr": 70.0},
        }
        for u in profile.users
    }
    return fric, users


def test_identified_profile_round_trips_through_the_loader(profile, tmp_path: Path):
    fric, users = _fitted(profile)
    prof, prov = identified_profile(profile, fric, users, robot_inertia=0.0115)
    path = tmp_path / "identified.toml"
    path.write_text(to_toml(prof))
    back = load_profile(path)
    assert back.model_dump(exclude={"source"}) == prof.model_dump(exclude={"source"})
    u3 = back.user(3)
    assert u3.passive.stiffness_nm_per_rad == pytest.approx(21.0)
    assert back.robot.inertia_kgm2 == pytest.approx(0.0115)  # the robot-side fit's I_r
    assert u3.foot_inertia_kgm2 == pytest.approx(0.027 - 0.0115)  # passive I_hr - I_r
    assert u3.passive.damping_nms_per_rad == pytest.approx(0.7 - profile.robot.damping_nms_per_rad)
    assert back.friction.viscous_nms_per_rad == pytest.approx(0.65 - profile.robot.damping_nms_per_rad)
    assert "identified" in prov["robot.inertia_kgm2"]
    assert "input profile" in prov["robot.damping_nms_per_rad"]
    # without a robot-side fit the input profile's I_r stays, and says so
    prof2, prov2 = identified_profile(profile, fric, users)
    assert prof2.robot.inertia_kgm2 == profile.robot.inertia_kgm2
    assert "input profile" in prov2["robot.inertia_kgm2"]


def test_incomplete_identification_writes_no_profile(profile):
    fric, users = _fitted(profile)
    del users["4"]["resistive"]
    with pytest.raises(IncompleteIdentification, match=r"users\.4\.resistive"):
        identified_profile(profile, fric, users)
    with pytest.raises(IncompleteIdentification, match="friction"):
        identified_profile(profile, None, _fitted(profile)[1])
