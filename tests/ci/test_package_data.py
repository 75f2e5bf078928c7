"""Package data: the DBC, default profile and Zenoh config come from ``anklebot_hil/data`` (one copy:
symlinks to ``device_profiles/`` and ``config/``); ``[bus].dbc`` names another DBC; doctor says which."""

from __future__ import annotations

from pathlib import Path

from anklebot_hil.app.config import load_config
from anklebot_hil.app.doctor import Host, Settings, check_device_files, run_doctor
from anklebot_hil.device import resources
from anklebot_hil.device.profile import load_profile
from anklebot_hil.device.protocol import Protocol

REPO = Path(__file__).resolve().parents[2]


def test_packaged_files_are_the_one_editable_copy():
    for name, src in (
        ("anklebot.dbc", "device_profiles/anklebot.dbc"),
        ("anklebot.toml", "device_profiles/anklebot.toml"),
        ("zenoh-default.json5", "config/zenoh-default.json5"),
    ):
        link = REPO / "anklebot_hil" / "data" / name
        assert link.is_symlink(), f"{link} must be a symlink (one copy of each file)"
        assert link.resolve() == (REPO / src).resolve()
        assert resources.data_path(name).read_bytes() == (REPO / src).read_bytes()
    assert {m.name for m in Protocol().db.messages} >= {"ENCODER", "MOTOR_CMD", "LOAD_CELL"}
    assert load_profile().name == "anklebot"
    assert (resources.SCHEMA_DIR / "status.json").is_file()


def _dbc_with_motor_cmd_renamed(tmp_path: Path) -> Path:
    bad = tmp_path / "other.dbc"
    bad.write_text(resources.DEFAULT_DBC.read_text().replace(" MOTOR_CMD:", " MOTOR_COMMAND:"))
    return bad


def test_bus_dbc_key_is_relative_to_the_config_and_reported_by_doctor(tmp_path):
    (tmp_path / "other.dbc").write_text(resources.DEFAULT_DBC.read_text())
    cfg_file = tmp_path / "daemon.toml"
    cfg_file.write_text('[bus]\ninterface = "virtual"\ndbc = "other.dbc"\n[zenoh]\nenabled = false\n')
    cfg = load_config(cfg_file)
    assert cfg.bus.dbc == (tmp_path / "other.dbc").resolve()
    _, lines = run_doctor(cfg_file)
    dbc_line = next(ln for ln in lines if "DBC:" in ln)
    assert dbc_line.startswith("[ OK ]") and str(tmp_path / "other.dbc") in dbc_line
    assert "packaged default" not in dbc_line
    prof_line = next(ln for ln in lines if "device profile:" in ln)
    assert str(resources.DEFAULT_PROFILE) in prof_line


def test_doctor_fails_on_a_dbc_without_the_protocol_frames(tmp_path):
    bad = _dbc_with_motor_cmd_renamed(tmp_path)
    host = Host(read=lambda p: bad.read_text() if p == str(bad) else None)
    (c_dbc, c_prof) = check_device_files(host, Settings(dbc=bad))
    assert c_dbc.status == "fail" and str(bad) in c_dbc.detail and "MOTOR_CMD" in c_dbc.detail
    assert c_prof.status == "ok"
    (c_dbc, c_prof) = check_device_files(host, Settings(profile=tmp_path / "missing.toml"))
    assert c_dbc.status == "ok" and "packaged default" in c_dbc.detail
    assert c_prof.status == "fail" and "missing.toml" in c_prof.detail


def test_doctor_warns_when_a_compiled_install_runs_frames_of_another_dbc_interpreted(tmp_path, monkeypatch):
    """A lab DBC with MOTOR_CMD's torque rescaled: in a compiled install, doctor says that frame's codec
    is not the compiled one (and how to regenerate); the package DBC, or a pure-Python install, says
    nothing."""
    from anklebot_hil import hot_path

    lab = tmp_path / "lab.dbc"
    lab.write_text(
        resources.DEFAULT_DBC.read_text().replace('(0.001,0) [-20|20] "N.m"', '(0.002,0) [-40|40] "N.m"')
    )
    host = Host(read=lambda p: lab.read_text() if p == str(lab) else None)
    monkeypatch.setattr(hot_path, "build_kind", lambda: "mypyc")
    checks = check_device_files(host, Settings(dbc=lab))
    assert [c.name for c in checks] == ["DBC", "DBC codecs", "device profile"]
    warn = checks[1]
    assert warn.status == "warn" and "1 of 10 frames" in warn.detail and "(MOTOR_CMD)" in warn.detail
    assert "python -m anklebot_hil.device.codegen" in warn.fix
    assert [c.name for c in check_device_files(host, Settings())] == ["DBC", "device profile"]
    monkeypatch.setattr(hot_path, "build_kind", lambda: "python")
    assert [c.name for c in check_device_files(host, Settings(dbc=lab))] == ["DBC", "device profile"]
