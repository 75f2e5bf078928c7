"""The flag table: invariants, masks, names, docs in sync."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from anklebot_hil.core.record import COL, RECORD_FIELDS
from anklebot_hil.device.profile import load_profile
from anklebot_hil.safety import (
    FLAGS,
    LATCH_MASK,
    LIMIT_MASK,
    MASK,
    MASK_NAMES,
    NAMES,
    STOP_MASK,
    WARN_MASK,
    SafetyConfig,
    SafetyInput,
    Severity,
    Supervisor,
    flag_names,
    mask_of,
    severity_of,
)

DOC = Path(__file__).resolve().parents[2] / "docs" / "safety.md"


def test_bits_dense_unique_and_fit_float64() -> None:
    assert [f.bit for f in FLAGS] == list(range(len(FLAGS)))
    assert len(set(NAMES)) == len(NAMES)
    assert len(FLAGS) <= 53
    full = (1 << len(FLAGS)) - 1
    assert int(float(full)) == full  # exact in the float64 "flags" record column
    assert "flags" in RECORD_FIELDS and "severity" in COL


def test_severity_masks_partition_the_table() -> None:
    assert WARN_MASK & LIMIT_MASK == 0 and WARN_MASK & STOP_MASK == 0 and LIMIT_MASK & STOP_MASK == 0
    assert (1 << len(FLAGS)) - 1 == WARN_MASK | LIMIT_MASK | STOP_MASK


def test_stop_level_latches_and_nothing_else_does() -> None:
    assert LATCH_MASK == STOP_MASK
    for f in FLAGS:
        assert f.latching == (f.severity == Severity.STOP)
        assert 0 <= f.latency_cycles <= 2


def test_required_checks_present() -> None:
    required = {
        "ANGLE_SOFT": Severity.LIMIT,
        "ANGLE_HARD": Severity.STOP,
        "VELOCITY": Severity.LIMIT,
        "TORQUE_SAT": Severity.LIMIT,
        "TORQUE_RATE": Severity.LIMIT,
        "LC_OVERLOAD": Severity.STOP,
        "LC_SATURATED": Severity.LIMIT,
        "ENC_STALE": Severity.WARN,
        "ENC_MISSING": Severity.STOP,
        "ENC_GAP": Severity.WARN,
        "CUR_STALE": Severity.WARN,
        "CUR_MISSING": Severity.STOP,
        "CUR_GAP": Severity.WARN,
        "LC_STALE": Severity.WARN,
        "LC_MISSING": Severity.STOP,
        "LC_GAP": Severity.WARN,
        "CAN_SEND_FAIL": Severity.WARN,
        "CAN_BUS_OFF": Severity.STOP,
        "CAN_ERROR_FRAME": Severity.WARN,
        "CAN_TX_QUEUE_FULL": Severity.WARN,
        "FW_FAULT": Severity.STOP,
        "FW_ESTOP": Severity.STOP,
        "FW_REBOOT": Severity.STOP,
        "OBS_NONFINITE": Severity.WARN,
        "OBS_DIVERGED": Severity.WARN,
        "OVERRUN_STREAK": Severity.STOP,
        "CLOCK_BACKWARDS": Severity.STOP,
        "CLOCK_JUMP": Severity.STOP,
        "MALFORMED_FRAME": Severity.WARN,
    }
    by = {f.name: f.severity for f in FLAGS}
    for name, sev in required.items():
        assert by[name] == sev, name


def test_names_masks_severity_helpers() -> None:
    m = mask_of("ANGLE_SOFT", "FW_ESTOP")
    assert m == MASK["ANGLE_SOFT"] | MASK["FW_ESTOP"]
    assert flag_names(m) == ["ANGLE_SOFT", "FW_ESTOP"]
    assert flag_names(0) == []
    assert flag_names(1 << 60) == []  # unknown bits are ignored
    assert severity_of(0) == Severity.OK
    assert severity_of(MASK["ENC_GAP"]) == Severity.WARN
    assert severity_of(MASK["ENC_GAP"] | MASK["TORQUE_SAT"]) == Severity.LIMIT
    assert severity_of(m) == Severity.STOP
    with pytest.raises(KeyError):
        mask_of("NO_SUCH_FLAG")
    assert Supervisor.flag_names(m) == ["ANGLE_SOFT", "FW_ESTOP"]


def test_config_bounds_and_strictness() -> None:
    SafetyConfig()
    for bad in (
        {"overload_fraction": 3.5},
        {"overload_fraction": 1.0},
        {"torque_limit_fraction": 1.2},
        {"missing_after_cycles": 0},
        {"overspeed_factor": 0.9},
        {"clock_jump_periods": 1.0},
        {"shutdown_ramp_s": -1.0},
        {"no_such_field": 1},
    ):
        with pytest.raises(ValidationError):
            SafetyConfig(**bad)


def test_supervisor_rejects_bad_period() -> None:
    prof = load_profile()
    for ts in (0.0, -1e-3, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            Supervisor(prof, ts)


def test_describe_lists_every_flag_and_readme_is_in_sync() -> None:
    text = Supervisor(load_profile(), 0.0005).describe()
    for f in FLAGS:
        assert f"`{f.name}`" in text
    assert "measured detection latency (cycles)" in text
    assert text in DOC.read_text(), "docs/safety.md safety flag table is out of date: paste describe()"


def test_defaults_match_the_protocol() -> None:
    from anklebot_hil.device.protocol import FaultBit, FwState

    cfg = SafetyConfig()
    assert cfg.fw_fault_states == (int(FwState.FAULT),)
    for bit in FaultBit:
        assert int(bit) & cfg.fault_stop_mask, f"{bit.name} must stop by default"
    assert SafetyInput().fw_state == int(FwState.READY)


def test_mask_names_for_decoders() -> None:
    assert MASK_NAMES[MASK["FW_ESTOP"]] == "FW_ESTOP"
    assert len(MASK_NAMES) == len(FLAGS)
