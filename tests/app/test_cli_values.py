"""Every numeric or spec value on the command line is checked while it is parsed (issue #36, point 7):
a bad one is one ``command line: OPTION: VALUE: reason`` line, exit 2, no traceback, nothing started."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from typer.testing import CliRunner

from anklebot_hil.app.cli import app
from anklebot_hil.device.profile import DEFAULT_PROFILE

RATE = (
    "must be a finite number in [100, 5000] Hz ([loop].rate_hz with [safety].fw_status_timeout_cycles = 100"
)
DURATION = "must be a finite number in (0, 86400] s"
FRF = "must be a finite number in [8, 86400] s (the FRF fit's shortest record)"

# (args after the command, option named, value shown, reason)
BAD = {
    "demo": [
        (["--rate", "0"], "--rate", "0", RATE),
        (["--rate", "-5"], "--rate", "-5", RATE),
        (["--rate", "nan"], "--rate", "nan", RATE),
        (["--rate", "10"], "--rate", "10", RATE),  # the emulated plant diverges (math domain error)
        (["--rate", "inf"], "--rate", "inf", RATE),
        (["--rate", "fast"], "--rate", "'fast'", "not a number"),
        (["--rate", "3000"], "--rate", "3000 Hz", "max control rate for this schedule is 2018 Hz"),
        (["--duration", "-1"], "--duration", "-1", DURATION),
        (["--duration", "0"], "--duration", "0", DURATION),
        (["--duration", "nan"], "--duration", "nan", DURATION),
        (["--fault", "bogus:spec"], "--fault", "'bogus:spec'", "expected KIND[:TARGET]@START[+DURATION]"),
        (["--fault", "freeze:encoder@nan"], "--fault", "'freeze:encoder@nan'", "start must be a finite time"),
        (["--fault", "drop:nothing@1"], "--fault", "'drop:nothing@1'", "target 'nothing' not one of"),
        (["--seed", "-1"], "--seed", "-1", "must be an integer >= 0 (a numpy seed)"),
        (["--experiment", "4"], "--experiment", "4", "must be an integer in [1, 3]"),
        (
            ["--realtime", "--rt-priority", "500"],
            "--rt-priority",
            "500",
            "in [1, 99] (SCHED_FIFO priorities)",
        ),
    ],
    "study": [
        (["--rate", "0"], "--rate", "0", RATE),
        (["--rate", "3000"], "--rate", "3000 Hz", "exceeds the limit of 80 %"),
        (["--duration", "nan"], "--duration", "nan", "must be a finite number in [0.5, 86400] s"),
        (["--duration", "inf"], "--duration", "inf", "must be a finite number in [0.5, 86400] s"),
        (["--seed", "-3"], "--seed", "-3", "a numpy seed"),
        (["--plant-seed", "-3"], "--plant-seed", "-3", "a numpy seed"),
        (["--workers", "0"], "--workers", "0", "must be an integer >= 1"),
    ],
    "monitor": [(["--duration", "-1"], "--duration", "-1", DURATION)],
    "analyze": [(["x.mcap", "--drop", "inf"], "--drop", "inf", "must be a finite number in [0, 86400] s")],
    "replay": [
        (["x.mcap", "--set", "kf_int.q=nan"], "--set 'kf_int.q=nan'", "", "finite number"),
        (["x.mcap", "--set", "kf_int"], "--set 'kf_int'", "", "expected observer.param=value"),
    ],
    "identify impedance": [
        (["--user", "1", "--mode", "passive", "--duration", "nan"], "--duration", "nan", FRF),
        (["--user", "1", "--mode", "passive", "--duration", "5"], "--duration", "5", FRF),
        (["--user", "1", "--mode", "passive", "--amplitude", "nan"], "--amplitude", "nan", "> 0 N m"),
    ],
    "identify friction": [
        (["--slope", "0"], "--slope", "0", "must be a finite number > 0 N m/s"),
        (["--theta-max", "inf"], "--theta-max", "inf", "must be a finite number > 0 rad"),
        (["--seed", "-1"], "--seed", "-1", "a numpy seed"),
    ],
    "identify all": [
        (["--duration", "-1"], "--duration", "-1", FRF),  # refused before the friction ramps ran
        (["--study-duration", "0.1"], "--study-duration", "0.1", "in [0.5, 86400] s"),
    ],
}
CASES = [(cmd, *case) for cmd, cases in BAD.items() for case in cases]


def assert_one_line(res, option: str, value: str, reason: str) -> None:
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, res.output
    head = f"command line: {option}: {value}: " if value else f"command line: {option}: "
    assert lines[0].startswith(head), lines[0]
    assert reason in lines[0], lines[0]


@pytest.mark.parametrize(
    ("cmd", "args", "option", "value", "reason"), CASES, ids=[f"{c[0]} {' '.join(c[1])}" for c in CASES]
)
def test_bad_cli_value_is_one_line_exit_2(
    tmp_path: Path, cmd: str, args: list[str], option: str, value: str, reason: str
) -> None:
    out = ["-o", str(tmp_path / "out")] if cmd not in ("monitor", "replay") else []
    (tmp_path / "x.mcap").write_bytes(b"")  # an existing file: the refusal is the option's
    args = [str(tmp_path / a) if a.endswith(".mcap") else a for a in args]
    res = CliRunner().invoke(app, [*cmd.split(), *args, *out])
    assert_one_line(res, option, value, reason)
    assert not (tmp_path / "out").exists()  # nothing started, no output directory made


def test_real_console_script(tmp_path: Path) -> None:
    """The installed ``anklebot-hil``: exit 2 and the one stderr line, stdout empty."""
    cli = str(Path(sys.executable).with_name("anklebot-hil"))
    for args in (["--rate", "nan"], ["--fault", "bogus:spec"], ["--duration", "-1"]):
        res = subprocess.run([cli, "demo", *args, "-o", str(tmp_path / "o")], capture_output=True, text=True)
        assert res.returncode == 2 and res.stdout == "", (args, res.stdout, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr, res.stderr
        assert res.stderr.startswith(f"command line: {args[0]}: "), res.stderr
    assert not (tmp_path / "o").exists()


def test_run_refuses_a_negative_duration_before_starting(tmp_path: Path) -> None:
    """``run --duration -1`` used to start the service; now refused while parsing, no log dir created."""
    cfg = tmp_path / "daemon.toml"
    cfg.write_text(
        textwrap.dedent(
            f"""
            profile = "{DEFAULT_PROFILE}"
            [bus]
            interface = "virtual"
            channel = "cli-values"
            [zenoh]
            enabled = false
            [log]
            dir = "{tmp_path / "logs"}"
            """
        )
    )
    for bad in ("-1", "0", "nan", "inf"):
        res = CliRunner().invoke(app, ["run", "--config", str(cfg), "--duration", bad])
        assert_one_line(res, "--duration", bad, DURATION)
    assert not (tmp_path / "logs").exists()


def test_rate_bounds_are_the_config_validators(tmp_path: Path) -> None:
    """--rate refuses what ``[loop].rate_hz`` refuses with the default [safety] and runs what it accepts:
    at 99 Hz the 100-cycle FW_STATUS timeout would stop after more than 1 s."""
    from anklebot_hil.app.config import DaemonConfig

    with pytest.raises(ValueError, match=r"100 is outside the allowed range \(0, 99\] cycles"):
        DaemonConfig.model_validate({"loop": {"rate_hz": 99.0}})
    assert DaemonConfig.model_validate({"loop": {"rate_hz": 100.0}}).loop.rate_hz == 100.0
    args = ["demo", "--no-log", "--duration", "0.5", "--fault", "drop:encoder@0.1+0.1", "--json"]
    res = CliRunner().invoke(app, [*args, "--rate", "99", "-o", str(tmp_path)])
    assert_one_line(res, "--rate", "99", RATE)
    res = CliRunner().invoke(app, [*args, "--rate", "100", "-o", str(tmp_path)])
    assert res.exit_code == 0, res.output
    assert '"cycles": 50' in res.output and '"rate_hz": 100.0' in res.output
