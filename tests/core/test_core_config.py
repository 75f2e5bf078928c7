from pathlib import Path

import pytest

from anklebot_hil.app.config import load_config
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.profile import DEFAULT_PROFILE, ProfileError, load_profile


def test_default_profile_loads_with_six_users():
    p = load_profile()
    assert sorted(p.users) == ["1", "2", "3", "4", "5", "6"]
    u1 = p.user(1)
    coop = u1.impedance(Mode.COOPERATIVE)
    assert coop.stiffness_nm_per_rad == pytest.approx((20 + 75) / 2)
    assert coop.damping_nms_per_rad == pytest.approx((0.6 + 1.8) / 2)
    assert p.gravity.com_m == 0.05  # metres, not the paper's "0.05 cm"
    assert p.actuator.joint_nm_per_a == pytest.approx(2.0)


def _write(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    return f


def test_malformed_profile_names_file_field_and_reason(tmp_path):
    text = DEFAULT_PROFILE.read_text().replace("counts_per_rev = 65536", "counts_per_rev = -4")
    f = _write(tmp_path, text)
    with pytest.raises(ProfileError) as exc:
        load_profile(f)
    msg = str(exc.value)
    assert str(f) in msg
    assert "encoder.counts_per_rev" in msg
    assert "greater than 0" in msg


def test_profile_unknown_field_and_inconsistent_limits(tmp_path):
    text = DEFAULT_PROFILE.read_text().replace(
        "torque_limit_nm = 12.0", "torque_limit_nm = 40.0\ntypo_field = 1"
    )
    f = _write(tmp_path, text)
    with pytest.raises(ProfileError) as exc:
        load_profile(f)
    msg = str(exc.value)
    assert "actuator.typo_field" in msg and "Extra inputs are not permitted" in msg


def test_profile_not_toml(tmp_path):
    f = _write(tmp_path, "this is = = not toml")
    with pytest.raises(ProfileError, match="not valid TOML"):
        load_profile(f)


def test_config_errors_name_field(tmp_path):
    f = tmp_path / "daemon.toml"
    f.write_text('[loop]\nrate_hz = 100000\nclock = "fast"\n')
    with pytest.raises(ProfileError) as exc:
        load_config(f)
    msg = str(exc.value)
    assert f"{f}: loop.rate_hz" in msg and f"{f}: loop.clock" in msg


def test_config_relative_paths_resolve_next_to_file(tmp_path):
    f = tmp_path / "daemon.toml"
    f.write_text('profile = "p.toml"\n[log]\ndir = "logs"\n')
    cfg = load_config(f)
    assert cfg.profile == tmp_path / "p.toml"
    assert cfg.log.dir == tmp_path / "logs"
