"""Bad profiles, configs, missing files and unusable output dirs: one "FILE: field: reason" line, exit 2,
nothing started (issue #16, and #13 point 4: typed ``[safety]`` / ``[observers]`` tables)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import can
import pytest
from pydantic import ValidationError
from typer.testing import CliRunner

from anklebot_hil.app.cli import app
from anklebot_hil.app.config import load_config
from anklebot_hil.app.doctor import run_doctor
from anklebot_hil.app.preflight import check_dbc
from anklebot_hil.device.profile import DEFAULT_PROFILE, ProfileError, load_profile
from anklebot_hil.safety import SafetyConfig

CLI = str(Path(sys.executable).with_name("anklebot-hil"))
BASE = DEFAULT_PROFILE.read_text()


def profile_with(tmp: Path, section: str, key: str, value: str) -> Path:
    """The default profile with ``[section] key = value`` replaced (value is TOML source text)."""
    lines, cur, done = [], None, False
    for line in BASE.splitlines():
        s = line.strip()
        if s.startswith("["):
            cur = s.split("]")[0].strip("[")
        if cur == section and s.split("=")[0].strip() == key:
            line, done = f"{key} = {value}", True
        lines.append(line)
    assert done, (section, key)
    p = tmp / "profile.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


BAD_PROFILES = [  # (section, key, TOML value, field path in the message, words of the reason)
    ("range_of_motion", "velocity_limit_rad_s", "inf", "range_of_motion.velocity_limit_rad_s", "finite"),
    ("range_of_motion", "hard_min_rad", "-inf", "range_of_motion.hard_min_rad", "finite"),
    ("range_of_motion", "hard_max_rad", "inf", "range_of_motion.hard_max_rad", "finite"),
    ("load_cell", "range_n", "inf", "load_cell.range_n", "finite"),
    ("actuator", "torque_rate_limit_nm_per_s", "inf", "actuator.torque_rate_limit_nm_per_s", "finite"),
    ("load_cell", "offset_n", "nan", "load_cell.offset_n", "finite"),
    ("encoder", "counts_per_rev", '"65536"', "encoder.counts_per_rev", "valid integer"),
    ("actuator", "torque_limit_nm", '"12"', "actuator.torque_limit_nm", "valid number"),
    ("controller", "friction_feedforward", '"off"', "controller.friction_feedforward", "valid boolean"),
    ("range_of_motion", "soft_max_rad", "0.6", "range_of_motion", "hard_min_rad < soft_min_rad"),
    # issue #36: values that switched a check off, now outside their physical range (device/bounds.py)
    (
        "range_of_motion",
        "velocity_limit_rad_s",
        "1e300",
        "range_of_motion.velocity_limit_rad_s",
        "1e+300 is outside the allowed range (0, 6] rad/s",
    ),
    (
        "range_of_motion",
        "hard_max_rad",
        "1e9",
        "range_of_motion.hard_max_rad",
        "1e+09 is outside the allowed range (0, 0.61] rad",
    ),
    ("load_cell", "offset_n", "1e12", "load_cell.offset_n", "1e+12 is outside the allowed range [-50, 50] N"),
    (
        "encoder",
        "zero_offset_counts",
        "99999999999",
        "encoder.zero_offset_counts",
        "99999999999 is outside the allowed range (-65536, 65536) counts",
    ),
    (
        "actuator",
        "torque_rate_limit_nm_per_s",
        "1e300",
        "actuator.torque_rate_limit_nm_per_s",
        "1e+300 is outside the allowed range (0, 12000] N m/s",
    ),
    ("friction", "static_nm", "7.0", "friction.static_nm", "7 is outside the allowed range [0, 6] N m"),
]


def one_error_line(text: str, path: Path | str, field: str, reason: str) -> None:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, text
    assert lines[0].startswith(f"{path}: {field}"), lines[0]
    assert reason in lines[0], lines[0]
    assert "Traceback" not in text


@pytest.mark.parametrize(
    ("section", "key", "value", "field", "reason"), BAD_PROFILES, ids=[b[1] for b in BAD_PROFILES]
)
def test_bad_profile_refused(
    tmp_path: Path, section: str, key: str, value: str, field: str, reason: str
) -> None:
    p = profile_with(tmp_path, section, key, value)
    with pytest.raises(ProfileError) as exc:
        load_profile(p)
    one_error_line(str(exc.value), p, field, reason)
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["demo", "--profile", str(p), "-o", str(out), "--duration", "1"])
    assert res.exit_code == 2
    one_error_line(res.output, p, field, reason)
    assert not out.exists()  # nothing started, nothing written


def test_good_profile_still_loads() -> None:
    prof = load_profile(DEFAULT_PROFILE)
    assert prof.encoder.counts_per_rev == 65536 and prof.actuator.torque_limit_nm == 12.0


def write_config(
    tmp: Path, extra: str = "", *, user: int = 1, zenoh: str = "enabled = false", log_dir: str | None = None
) -> Path:
    cfg = tmp / "daemon.toml"
    cfg.write_text(
        textwrap.dedent(
            f"""
            profile = "{DEFAULT_PROFILE}"
            [bus]
            interface = "virtual"
            channel = "strict-{os.getpid()}"
            [experiment]
            user = {user}
            [zenoh]
            {zenoh}
            [log]
            dir = "{log_dir or tmp / "logs"}"
            """
        )
        + textwrap.dedent(extra)
    )
    return cfg


BAD_CONFIGS = [  # (extra TOML, field, reason)
    ("[safety]\noverspeed_factr = 2.0\n", "safety.overspeed_factr", "Extra inputs are not permitted"),
    (
        "[safety]\noverspeed_factor = 9.0\n",
        "safety.overspeed_factor",
        "9 is outside the allowed range [1, 2]",
    ),
    ("[safety]\nshutdown_ramp_s = inf\n", "safety.shutdown_ramp_s", "finite"),
    ('[safety]\nstale_after_cycles = "3"\n', "safety.stale_after_cycles", "valid integer"),
    ("[observers]\ngmo_ki = 5.0\n", "observers.gmo_ki", "Extra inputs are not permitted"),
    ("[observers]\nkf_q = -1.0\n", "observers.kf_q", "greater than or equal to"),
    ("[observers]\nkf_r = nan\n", "observers.kf_r", "finite"),
    ('[loop]\nrate_hz = "2000"\n', "loop.rate_hz", "valid number"),
    # issue #36: [safety] values that switched the supervisor off, now outside their physical range
    (
        "[safety]\nfault_stop_mask = 0\n",
        "safety.fault_stop_mask",
        "0x0 is outside the allowed range masks containing 0xFFFFFFFF",
    ),
    (
        "[safety]\nfw_fault_states = []\n",
        "safety.fw_fault_states",
        "[] is outside the allowed range lists containing 3",
    ),
    (
        "[safety]\nfrozen_encoder_margin_nm = 50.0\n",
        "safety.frozen_encoder_margin_nm",
        "50 is outside the allowed range [0, 1] N m",
    ),
    (
        "[safety]\nclock_jump_periods = 1e6\n",
        "safety.clock_jump_periods",
        "1e+06 is outside the allowed range [1.5, 5000] periods",
    ),
    (
        "[safety]\nclock_jump_periods = 1e300\n",
        "safety.clock_jump_periods",
        "1e+300 is outside the allowed range [1.5, 5000] periods",
    ),
    (
        "[safety]\noverrun_stop_cycles = 10000\n",
        "safety.overrun_stop_cycles",
        "10000 is outside the allowed range [1, 5000] cycles",
    ),
    (  # within the absolute maximum (1 s at 5 kHz) but 4 s at this loop rate
        "[loop]\nrate_hz = 500.0\n[safety]\nfw_status_timeout_cycles = 2000\n",
        "safety.fw_status_timeout_cycles",
        "2000 is outside the allowed range (0, 500] cycles (a stop within 1 s at loop.rate_hz = 500)",
    ),
]


@pytest.mark.parametrize(("extra", "field", "reason"), BAD_CONFIGS, ids=[b[1] for b in BAD_CONFIGS])
def test_bad_config_refused_by_run_and_doctor(tmp_path: Path, extra: str, field: str, reason: str) -> None:
    cfg = write_config(tmp_path, extra)
    with pytest.raises(ProfileError) as exc:
        load_config(cfg)
    one_error_line(str(exc.value), cfg, field, reason)
    res = CliRunner().invoke(app, ["run", "--config", str(cfg)])
    assert res.exit_code == 2
    one_error_line(res.output, cfg, field, reason)
    assert not (tmp_path / "logs").exists()
    code, lines = run_doctor(cfg)
    assert code != 0
    fail = [ln for ln in lines if ln.startswith("[FAIL] config:")]
    assert fail == [f"[FAIL] config: {res.output.strip()}"], lines


def test_typed_tables_reach_the_daemon(tmp_path: Path) -> None:
    cfg = load_config(write_config(tmp_path, "[safety]\noverspeed_factor = 2.0\n[observers]\ngmo_k_i = 8\n"))
    assert cfg.safety.overspeed_factor == 2.0 and cfg.observers.gmo_k_i == 8.0


def start_refusals(tmp: Path) -> list[tuple[str, list[str], str, str]]:
    """(case, CLI args, expected message start, reason) for files and dirs that cannot be used."""
    afile = tmp / "afile"
    afile.write_text("x")
    missing_zenoh = tmp / "nope.json5"
    cases = [
        (
            "demo user 9",
            ["demo", "-u", "9", "-o", str(tmp / "o1")],
            f"{DEFAULT_PROFILE}: --user",
            "user 9 is not in profile",
        ),
        (
            "demo -o file",
            ["demo", "-o", str(afile)],
            "command line: --output",
            "exists and is not a directory",
        ),
        (
            "demo -o under file",
            ["demo", "-o", str(afile / "x")],
            "command line: --output",
            "a parent is a file",
        ),
        ("demo -o /proc", ["demo", "-o", "/proc"], "command line: --output", "not writable"),
        ("demo -o /proc/x", ["demo", "-o", "/proc/anklebot-x"], "command line: --output", "cannot create"),
        (
            "demo missing profile",
            ["demo", "--profile", str(tmp / "none.toml")],
            f"{tmp / 'none.toml'}",
            "file not found",
        ),
        (
            "demo missing zenoh config",
            ["demo", "--zenoh", "--zenoh-config", str(missing_zenoh), "-o", str(tmp / "o2")],
            "command line: --zenoh-config",
            "file not found",
        ),
    ]
    run_cases = [
        ("run user 9", write_config(tmp / "c1", user=9), "experiment.user", "user 9 is not in profile"),
        (
            "run zenoh missing",
            write_config(tmp / "c2", zenoh=f'config = "{missing_zenoh}"'),
            "zenoh.config",
            "file not found",
        ),
        (
            "run log dir file",
            write_config(tmp / "c3", log_dir=str(afile)),
            "log.dir",
            "exists and is not a directory",
        ),
        (
            "run log dir /proc",
            write_config(tmp / "c4", log_dir="/proc/anklebot-x"),
            "log.dir",
            "cannot create",
        ),
    ]
    missing_dbc = write_config(tmp / "c6")
    missing_dbc.write_text(missing_dbc.read_text().replace("[bus]\n", f'[bus]\ndbc = "{tmp / "nope.dbc"}"\n'))
    run_cases.append(("run missing bus.dbc", missing_dbc, "bus.dbc", f"{tmp / 'nope.dbc'}: file not found"))
    for name, cfg, field, reason in run_cases:
        cases.append((name, ["run", "--config", str(cfg)], f"{cfg}: {field}", reason))
    missing_profile = write_config(tmp / "c5")
    missing_profile.write_text(
        missing_profile.read_text().replace(str(DEFAULT_PROFILE), str(tmp / "none.toml"))
    )
    cases.append(
        (
            "run missing profile",
            ["run", "--config", str(missing_profile)],
            str(tmp / "none.toml"),
            "file not found",
        )
    )
    return cases


def test_unusable_files_and_dirs_refused_before_anything_starts(tmp_path: Path) -> None:
    for d in ("c1", "c2", "c3", "c4", "c5", "c6"):
        (tmp_path / d).mkdir()
    for name, args, start, reason in start_refusals(tmp_path):
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 2, (name, res.output)
        lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith(start) and reason in lines[0], (name, res.output)
    assert not list(tmp_path.rglob("*.mcap"))  # no logger ever ran


def test_missing_dbc_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(ProfileError) as exc:
        check_dbc(tmp_path / "anklebot.dbc")
    assert str(exc.value) == f"installation: protocol DBC: {tmp_path / 'anklebot.dbc'}: file not found"
    broken = tmp_path / "broken.dbc"
    broken.write_text("BO_ this is not a DBC\n")
    with pytest.raises(ProfileError) as exc:
        check_dbc(broken)
    assert str(exc.value).startswith(f"installation: protocol DBC: {broken}: cannot load DBC")
    assert "\n" not in str(exc.value)


def test_missing_bus_dbc_names_the_config_file_and_field(tmp_path: Path) -> None:
    """``[bus].dbc`` that does not exist: ``run`` and ``doctor`` say FILE: bus.dbc: PATH: file not found."""
    cfg = write_config(tmp_path)
    cfg.write_text(cfg.read_text().replace("[bus]\n", '[bus]\ndbc = "nope.dbc"\n'))  # relative to cfg
    want = f"{cfg}: bus.dbc: {tmp_path / 'nope.dbc'}: file not found"
    res = CliRunner().invoke(app, ["run", "--config", str(cfg)])
    assert res.exit_code == 2 and res.output.strip() == want, res.output
    code, lines = run_doctor(cfg)
    assert code != 0 and f"[FAIL] config: {want}" in lines, lines
    assert f"[ OK ] python-can: version {can.__version__}, interface 'virtual'" in lines  # the file's bus


def test_real_process_exit_code_and_no_traceback(tmp_path: Path) -> None:
    """The real console script: exit 2 and one stderr line, no child process, within seconds."""
    cfg = write_config(tmp_path, "[safety]\noverspeed_factr = 2.0\n")
    for args in (["run", "--config", str(cfg)], ["demo", "-u", "9", "-o", str(tmp_path / "o")]):
        res = subprocess.run([CLI, *args], capture_output=True, text=True, timeout=120)
        assert res.returncode == 2, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr, res.stderr


UNSAFE_REASON = "true is outside the allowed range [false]"
UNSAFE_LINE = f"unsafe_for_testing: {UNSAFE_REASON}"


def rig_profile(tmp: Path, *, unsafe: bool) -> Path:
    """The default profile with a velocity limit beyond the ankle's (8 rad/s > 6), optionally marked
    ``unsafe_for_testing = true`` (a top-level key, so before the first table)."""
    tmp.mkdir()
    p = profile_with(tmp, "range_of_motion", "velocity_limit_rad_s", "8.0")
    if unsafe:
        p.write_text("unsafe_for_testing = true\n" + p.read_text())
    return p


def test_unsafe_for_testing_lifts_the_bounds_for_demo(tmp_path: Path) -> None:
    bounded, lifted = rig_profile(tmp_path / "a", unsafe=False), rig_profile(tmp_path / "b", unsafe=True)
    res = CliRunner().invoke(
        app, ["demo", "--profile", str(bounded), "-o", str(tmp_path / "o1"), "--duration", "1"]
    )
    assert res.exit_code == 2
    one_error_line(
        res.output,
        bounded,
        "range_of_motion.velocity_limit_rad_s",
        "8 is outside the allowed range (0, 6] rad/s",
    )
    prof = load_profile(lifted)
    assert prof.unsafe_for_testing and prof.range_of_motion.velocity_limit_rad_s == 8.0
    out = tmp_path / "o2"
    res = CliRunner().invoke(
        app, ["demo", "--profile", str(lifted), "-o", str(out), "--duration", "1", "--no-log"]
    )
    assert res.exit_code == 0, res.output
    assert (out / "summary.json").is_file()


def test_run_refuses_an_unsafe_profile_and_doctor_fails_it(tmp_path: Path) -> None:
    prof = rig_profile(tmp_path / "p", unsafe=True)
    cfg = write_config(tmp_path)
    cfg.write_text(cfg.read_text().replace(str(DEFAULT_PROFILE), str(prof)))
    res = CliRunner().invoke(app, ["run", "--config", str(cfg)])
    assert res.exit_code == 2
    one_error_line(res.output, prof, "unsafe_for_testing", UNSAFE_REASON)
    assert not (tmp_path / "logs").exists()  # nothing started
    code, lines = run_doctor(cfg)
    assert code == 1
    assert f"[FAIL] config: {res.output.strip()}" in lines, lines
    # the real service process: one stderr line, exit 2
    proc = subprocess.run([CLI, "run", "--config", str(cfg)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.startswith(f"{prof}: {UNSAFE_LINE}"), proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


def test_a_test_profile_lifts_the_safety_bounds_of_its_daemon_only() -> None:
    from anklebot_hil.app.session import virtual_buses
    from anklebot_hil.loop.daemon import Daemon

    relaxed = {"clock_jump_periods": 1e6, "overrun_stop_cycles": 10_000, "fault_stop_mask": 0}
    prof = load_profile()
    *buses, _ = virtual_buses()
    d_bus = buses[0]
    try:
        with pytest.raises(ValidationError) as exc:
            Daemon(prof, d_bus, safety=relaxed)
        assert {e["loc"][0] for e in exc.value.errors()} == set(relaxed)
        daemon = Daemon(prof.model_copy(update={"unsafe_for_testing": True}), d_bus, safety=relaxed)
        cfg = daemon.supervisor.config
        assert (cfg.clock_jump_periods, cfg.overrun_stop_cycles, cfg.fault_stop_mask) == (1e6, 10_000, 0)
        with pytest.raises(ValidationError):  # the switch does not leak out of the daemon's construction
            SafetyConfig(clock_jump_periods=1e6)
    finally:
        for bus in buses:
            bus.shutdown()


def test_bounds_table_in_docs_is_in_sync() -> None:
    from anklebot_hil.device.bounds import bounds_table
    from anklebot_hil.device.profile import Profile

    table = bounds_table(("profile ", Profile), ("[safety] ", SafetyConfig))
    assert "`range_of_motion.velocity_limit_rad_s` | (0, 6] rad/s" in table
    assert "`clock_jump_periods` | [1.5, 5000] periods" in table
    doc = Path(__file__).resolve().parents[2] / "docs" / "safety.md"
    assert table in doc.read_text(), "docs/safety.md 'Bounded settings' is out of date: paste bounds_table()"


def test_the_issue_36_safety_table_is_refused_one_line_per_field(tmp_path: Path) -> None:
    """The whole ``[safety]`` table that switched the supervisor off: every field refused, one line each."""
    extra = (
        "[safety]\nfault_stop_mask = 0\nfw_fault_states = []\nfrozen_encoder_margin_nm = 50.0\n"
        "clock_jump_periods = 1e6\noverrun_stop_cycles = 10000\n"
    )
    cfg = write_config(tmp_path, extra)
    res = CliRunner().invoke(app, ["run", "--config", str(cfg)])
    assert res.exit_code == 2 and "Traceback" not in res.output
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    fields = ["fault_stop_mask", "fw_fault_states", "frozen_encoder_margin_nm", "clock_jump_periods"]
    fields.append("overrun_stop_cycles")
    assert sorted(ln.split(": ")[1] for ln in lines) == sorted(f"safety.{f}" for f in fields), lines
    assert all(ln.startswith(f"{cfg}: ") and "is outside the allowed range" in ln for ln in lines), lines
    assert not (tmp_path / "logs").exists()
