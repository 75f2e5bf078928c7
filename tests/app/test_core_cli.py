"""The command line refuses bad input at start with a reason (no emulator or daemon started)."""

from typer.testing import CliRunner

from anklebot_hil.app.cli import app

runner = CliRunner()


def test_demo_refuses_a_rate_above_the_bus_load_limit():
    res = runner.invoke(app, ["demo", "--rate", "4000", "--no-log", "--duration", "1"])
    assert res.exit_code == 2
    assert res.output.startswith("command line: --rate: 4000 Hz: CAN bus load 157.3 %"), res.output
    assert "max control rate for this schedule is 2018 Hz" in res.output


def test_run_with_a_bad_config_names_file_field_and_reason(tmp_path):
    cfg = tmp_path / "daemon.toml"
    cfg.write_text('[loop]\nrate_hz = "fast"\n')
    res = runner.invoke(app, ["run", "--config", str(cfg)])
    assert res.exit_code == 2
    assert f"{cfg}: loop.rate_hz" in res.output and "valid number" in res.output


def test_demo_with_a_bad_profile_names_the_field(tmp_path):
    from anklebot_hil.device.profile import DEFAULT_PROFILE

    bad = tmp_path / "p.toml"
    bad.write_text(DEFAULT_PROFILE.read_text().replace("lever_arm_m = 0.15", "lever_arm_m = -0.15"))
    res = runner.invoke(app, ["demo", "--profile", str(bad), "--no-log"])
    assert res.exit_code == 2 and "load_cell.lever_arm_m" in res.output
