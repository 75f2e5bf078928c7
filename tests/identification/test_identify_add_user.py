"""``identify all --user N`` adds (re-identifies) the named users into an existing profile (issue #39)."""

from __future__ import annotations

from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from anklebot_hil.app.cli import app
from anklebot_hil.app.identify import Protocol, friction_wanted
from anklebot_hil.app.identify_cli import _written
from anklebot_hil.device.profile import DEFAULT_PROFILE, load_profile
from anklebot_hil.identification.profile_writer import identified_profile
from anklebot_hil.identification.report import write_outputs


def test_identify_user_3_only_keeps_the_other_users_of_the_input(tmp_path: Path):
    out = tmp_path / "id"
    args = ["identify", "all", "--user", "3", "--seed", "9", "--duration", "8", "--no-friction"]
    args += ["-o", str(out)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    assert f"profile: anklebot ({DEFAULT_PROFILE})" in res.stderr
    base, new = load_profile(DEFAULT_PROFILE), load_profile(out / "identified.toml")
    assert sorted(new.users) == sorted(base.users)
    for u in ("1", "2", "4", "5", "6"):
        assert new.users[u] == base.users[u], u
    u3, b3 = new.users["3"], base.users["3"]
    assert u3.passive != b3.passive and u3.resistive != b3.resistive
    # the default profile's user 3 within 30 % (the fits are ~1 % against the emulator's drawn truth)
    assert u3.passive.stiffness_nm_per_rad == pytest.approx(b3.passive.stiffness_nm_per_rad, rel=0.3)
    assert new.friction == base.friction  # --no-friction: kept from the input
    report = (out / "report.md").read_text()
    for u in ("1", "2", "4", "5", "6"):
        assert f"| users.{u}.* | kept from the input profile (user not named) |" in report
    assert "| users.3.passive | identified" in report
    assert "| friction.static_nm | kept from the input profile (not re-identified) |" in report
    assert "users identified: 3 (the others kept from the input)" in report


def test_friction_only_when_asked_or_not_identified_yet():
    base = load_profile(DEFAULT_PROFILE)
    fric = {"static_nm": 3.9, "coulomb_nm": 3.7, "viscous_total_nms": 0.7}
    assert friction_wanted(base, None)  # the default profile: its friction was never identified
    once, prov = identified_profile(base, fric, {}, requested_users=[])
    assert prov["friction.static_nm"] == "identified (Eq. 5 ramps)"
    assert once.friction.static_nm == 3.9 and once.users == base.users
    assert not friction_wanted(once, None)  # identified once: the next user added skips the ramps
    assert friction_wanted(once, True) and not friction_wanted(base, False)
    again, prov = identified_profile(once, None, {}, requested_users=[], friction_requested=False)
    assert again.friction == once.friction and again.name == "anklebot-identified"
    assert prov["friction.static_nm"] == "kept from the input profile (identified earlier)"


def test_nothing_written_says_why_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    written = write_outputs(Protocol(users=["3"]), load_profile(DEFAULT_PROFILE), tmp_path, 8.0)
    assert "profile" not in written and not (tmp_path / "identified.toml").exists()
    with pytest.raises(typer.Exit) as exc:
        _written(written)
    assert exc.value.exit_code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["identified.toml not written: not identified: users.3.passive, users.3.resistive"]
