"""Per-flag behaviour of the supervisor: detection cycle, severity, reaction, clearing, reset.

Stated detection latency: every flag is raised in the SAME cycle (latency 0) whose input shows its
condition; CAN_SEND_FAIL / CAN_TX_LOST are seen one cycle after the failing send because the send
follows evaluate() (the loop reports it in the next input). Streak flags (CAN_TX_LOST, *_MISSING,
FW_STATUS_LOST, OVERRUN_STREAK) are raised on the first cycle their count crosses the bound.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields

import pytest

from anklebot_hil.device.profile import load_profile
from anklebot_hil.safety import (
    FLAGS,
    FW_LATCHED_MASK,
    MASK,
    NAMES,
    SafetyConfig,
    SafetyInput,
    Severity,
    Supervisor,
    severity_of,
)
from anklebot_hil.safety.config import MAX_STOP_CYCLES
from anklebot_hil.safety.flags import BY_NAME

TS = 0.0005
PROFILE = load_profile()
TAU_LIM = PROFILE.actuator.torque_limit_nm
STEP = PROFILE.actuator.torque_rate_limit_nm_per_s * TS
BASE_TAU = 2.0  # healthy steady request (constant, so no rate limiting)


#: the frozen-sensor checks are stateful over many new frames of a noisy signal: the constant synthetic
#: input below would *be* a frozen sensor, so they are off here (their largest allowed thresholds, one
#: second of frames at the fastest loop rate: more than any test here runs) and tested with
#: their own inputs and with the emulator (test_safety_plausibility.py, test_faults_lockstep.py); the
#: encoder cross-check (ENC_MISMATCH) pairs frames of two sensors by sequence number and is off here too
#: (no motor angle in the synthetic input), tested in test_encoder_crosscheck.py and
#: test_frozen_encoder_matrix.py
FROZEN = ("ENC_FROZEN", "CUR_FROZEN", "LC_FROZEN", "ENC_MISMATCH")
NO_FROZEN = {"frozen_identical_frames": MAX_STOP_CYCLES, "frozen_encoder_frames": MAX_STOP_CYCLES}
GENERIC = [n for n in NAMES if n not in FROZEN]


def make(**cfg) -> tuple[Supervisor, SafetyInput]:
    config = SafetyConfig(fw_fault_states=(3,), **{**NO_FROZEN, **cfg})
    sup = Supervisor(PROFILE, TS, config)
    inp = sup.new_input()
    healthy(inp)
    # first cycle starts from zero torque: ramps up to BASE_TAU in steps of STEP (1 N m)
    for _ in range(5):
        d = sup.evaluate(inp)
        assert d.flags & ~MASK["TORQUE_RATE"] == 0 and d.motor_enable
        inp.tau_previous = d.tau_out
    d = sup.evaluate(inp)
    assert d.tau_out == BASE_TAU and d.flags == 0
    return sup, inp


def healthy(inp: SafetyInput) -> None:
    """Healthy values everywhere (the cumulative reboot counter keeps its value)."""
    fresh = SafetyInput(dt=TS, tau_requested=BASE_TAU, tau_previous=BASE_TAU, fw_reboots=inp.fw_reboots)
    for name in (f.name for f in fields(SafetyInput)):  # a mypyc-compiled class has no __slots__
        setattr(inp, name, getattr(fresh, name))


def _set(**kw) -> Callable[[SafetyInput], None]:
    def f(inp: SafetyInput) -> None:
        for k, v in kw.items():
            setattr(inp, k, v)

    return f


@dataclass
class Case:
    apply: Callable[[SafetyInput], None]
    cycles: int = 1  # consecutive cycles the condition must be present before the flag is raised


NAN = math.nan
CASES: dict[str, Case] = {
    "ANGLE_SOFT": Case(_set(theta=0.5)),
    "ANGLE_HARD": Case(_set(theta=0.6)),
    "VELOCITY": Case(_set(dtheta=-3.5)),
    "OVERSPEED": Case(_set(dtheta=5.0)),
    "TORQUE_SAT": Case(_set(tau_requested=-20.0)),
    "TORQUE_RATE": Case(_set(tau_requested=5.0)),
    "TORQUE_NONFINITE": Case(_set(tau_requested=NAN)),
    "SENSOR_NONFINITE": Case(_set(theta=NAN)),
    "LC_OVERLOAD": Case(_set(load_cell_force_n=-56.0)),
    "LC_SATURATED": Case(_set(load_cell_saturated=True)),
    "ENC_STALE": Case(_set(age_encoder=SafetyConfig().stale_after_cycles + 1)),
    "ENC_MISSING": Case(_set(age_encoder=SafetyConfig().missing_after_cycles + 1)),
    "ENC_GAP": Case(_set(gaps_encoder=1)),
    "CUR_STALE": Case(_set(age_current=2)),
    "CUR_MISSING": Case(_set(age_current=SafetyConfig().missing_after_cycles + 1)),
    "CUR_GAP": Case(_set(gaps_current=2)),
    "LC_STALE": Case(_set(age_load_cell=SafetyConfig().stale_after_cycles + 1)),
    "LC_MISSING": Case(_set(age_load_cell=50)),
    "LC_GAP": Case(_set(gaps_load_cell=1)),
    "CAN_SEND_FAIL": Case(_set(can_send_failures=1)),
    "CAN_TX_LOST": Case(_set(can_send_failures=1), cycles=10),
    "CAN_BUS_OFF": Case(_set(can_bus_off=True)),
    "CAN_ERROR_FRAME": Case(_set(can_error_frames=3)),
    "CAN_TX_QUEUE_FULL": Case(_set(can_tx_queue_full=1)),
    "FW_FAULT": Case(_set(fw_fault_word=0x4)),
    "FW_FAULT_MINOR": Case(_set(fw_fault_word=1 << 40)),
    "FW_STATE_FAULT": Case(_set(fw_state=3)),
    "FW_ESTOP": Case(_set(fw_estop=True)),
    "FW_REBOOT": Case(_set(fw_reboots=1)),
    "FW_STATUS_LOST": Case(_set(fw_status_age=101)),
    "OBS_NONFINITE": Case(_set(estimates=[0.0, NAN, 0.0, 0.0, 0.0, 0.0])),
    "OBS_DIVERGED": Case(_set(estimates=[0.0, 0.0, 0.0, 0.0, 0.0, -60.0])),
    "LOOP_OVERRUN": Case(_set(overrun_streak=1)),
    "OVERRUN_STREAK": Case(_set(overrun_streak=SafetyConfig().overrun_stop_cycles)),
    "CLOCK_BACKWARDS": Case(_set(dt=-1e-4)),
    "CLOCK_JUMP": Case(_set(dt=(SafetyConfig().clock_jump_periods + 1) * TS)),
    "MALFORMED_FRAME": Case(_set(malformed_frames=2)),
    "STAGING_FAILED": Case(_set(staging_failures=1)),
    "LOG_WRITE_FAILED": Case(_set(log_write_failed=True)),
}


def test_every_flag_has_a_case() -> None:
    assert set(CASES) | set(FROZEN) == set(NAMES)


def _raise(sup: Supervisor, inp: SafetyInput, name: str):
    """Apply the condition; assert it is not raised early and IS raised on the expected cycle."""
    case = CASES[name]
    bit = MASK[name]
    d = None
    for k in range(case.cycles):
        case.apply(inp)
        d = sup.evaluate(inp)
        if k < case.cycles - 1:
            assert not d.flags & bit, f"{name} raised early at cycle {k}"
    assert d is not None
    assert d.raised & bit, f"{name} not raised in the detecting cycle"
    assert d.active & bit and d.flags & bit
    return d


@pytest.mark.parametrize("name", GENERIC)
def test_raised_in_detecting_cycle_with_its_severity(name: str) -> None:
    sup, inp = make()
    spec = BY_NAME[name]
    before = sup.raise_counts[spec.bit]
    d = _raise(sup, inp, name)
    assert d.severity >= spec.severity
    assert d.severity == severity_of(d.flags)
    assert sup.raise_counts[spec.bit] == before + 1


@pytest.mark.parametrize(
    "name",
    [
        f.name
        for f in FLAGS
        if f.severity == Severity.STOP and not MASK[f.name] & FW_LATCHED_MASK and f.name not in FROZEN
    ],
)
def test_stop_zero_torque_and_disable_in_same_cycle_then_latch_and_reset(name: str) -> None:
    sup, inp = make()
    bit = MASK[name]
    d = _raise(sup, inp, name)
    assert d.tau_out == 0.0 and not d.motor_enable and d.severity == Severity.STOP
    assert d.latched & bit
    # reset refused while the cause persists (as of the last evaluated cycle)
    ok, why = sup.request_reset()
    assert not ok and name in why
    assert sup.latched & bit
    # cause removed: still latched, still zero torque and disabled
    healthy(inp)
    inp.tau_previous = 0.0
    d = sup.evaluate(inp)
    assert not d.cleared & bit
    assert d.flags & bit and d.latched & bit and not d.active & bit
    assert d.tau_out == 0.0 and not d.motor_enable
    # now the reset is accepted and takes effect on the next cycle, torque ramps up from zero
    ok, why = sup.request_reset()
    assert ok and name in why
    d = sup.evaluate(inp)
    assert d.cleared & bit and not d.flags & bit and d.latched == 0
    assert d.motor_enable
    assert d.tau_out == pytest.approx(min(BASE_TAU, STEP))


@pytest.mark.parametrize("name", [f.name for f in FLAGS if f.severity != Severity.STOP])
def test_non_stop_flags_self_clear_and_never_disable(name: str) -> None:
    sup, inp = make()
    bit = MASK[name]
    d = _raise(sup, inp, name)
    assert d.motor_enable and d.latched == 0 and d.severity < Severity.STOP
    healthy(inp)
    inp.tau_previous = d.tau_out
    d = sup.evaluate(inp)
    assert d.cleared & bit and not d.flags & bit
    assert d.motor_enable


@pytest.mark.parametrize("name", [f.name for f in FLAGS if f.severity == Severity.WARN])
def test_warn_flags_leave_the_torque_alone(name: str) -> None:
    sup, inp = make()
    d = _raise(sup, inp, name)
    assert d.severity == Severity.WARN
    assert d.tau_out == BASE_TAU


@pytest.mark.parametrize("name", ["FW_FAULT", "FW_STATE_FAULT"])
def test_firmware_latched_fault_reset_is_deferred_until_the_firmware_clears_it(name: str) -> None:
    sup, inp = make(fw_reset_timeout_cycles=5)
    bit = MASK[name]
    d = _raise(sup, inp, name)
    assert d.tau_out == 0.0 and not d.motor_enable and d.latched & bit
    # another latched stop whose cause is gone clears at once; the firmware one is deferred
    inp.fw_reboots += 1
    sup.evaluate(inp)  # the reboot event (its cause lasts this one cycle)
    sup.evaluate(inp)
    ok, why = sup.request_reset()
    assert ok and "FW_REBOOT" in why and name in why and "firmware" in why
    d = sup.evaluate(inp)  # firmware has not cleared it yet: still stopped
    assert d.latched == bit and not d.motor_enable and d.tau_out == 0.0
    healthy(inp)  # firmware reports the fault word / state clear
    inp.tau_previous = 0.0
    d = sup.evaluate(inp)
    assert d.cleared & bit and d.latched == 0 and d.motor_enable


def test_deferred_reset_expires_if_the_firmware_keeps_the_fault() -> None:
    sup, inp = make(fw_reset_timeout_cycles=3)
    bit = MASK["FW_FAULT"]
    _raise(sup, inp, "FW_FAULT")
    assert sup.request_reset()[0]
    for _ in range(4):
        assert sup.evaluate(inp).latched & bit
    healthy(inp)  # clears after the window closed: stays latched, a new reset is needed
    d = sup.evaluate(inp)
    assert d.latched & bit and not d.motor_enable
    ok, why = sup.request_reset()
    assert ok and why.startswith("reset: cleared FW_FAULT")
    assert sup.evaluate(inp).motor_enable


def test_deferred_reset_still_refused_if_a_daemon_side_cause_persists() -> None:
    sup, inp = make()
    inp.fw_fault_word = 0x2  # ESTOP bit latched by the firmware ...
    inp.fw_estop = True  # ... and the button is still pressed
    sup.evaluate(inp)
    ok, why = sup.request_reset()
    assert not ok and "FW_ESTOP" in why and "FW_FAULT" not in why
    assert sup.latched == MASK["FW_FAULT"] | MASK["FW_ESTOP"]


# ----------------------------------------------------------------------------- limit-level policies
def test_soft_range_allows_only_torque_toward_centre() -> None:
    sup, inp = make()
    inp.theta = 0.5  # above soft max
    inp.tau_requested = 3.0  # outward
    d = sup.evaluate(inp)
    assert d.flags == MASK["ANGLE_SOFT"] and d.severity == Severity.LIMIT
    assert d.tau_out == 0.0 and d.motor_enable  # outward clipped, immediately (toward-zero exempt)
    inp.tau_previous = 0.0
    inp.tau_requested = -0.5  # inward: allowed
    assert sup.evaluate(inp).tau_out == -0.5
    # below soft min: only positive torque
    inp.theta = -0.65
    inp.tau_previous = 0.0
    inp.tau_requested = -3.0
    assert sup.evaluate(inp).tau_out == 0.0
    inp.tau_requested = 0.75
    assert sup.evaluate(inp).tau_out == 0.75


def test_soft_range_hysteresis() -> None:
    sup, inp = make()
    bit = MASK["ANGLE_SOFT"]
    inp.theta = 0.4501
    assert sup.evaluate(inp).flags & bit
    inp.theta = 0.448  # back inside, but by less than the 5 mrad hysteresis
    assert sup.evaluate(inp).flags & bit
    inp.theta = 0.444
    assert not sup.evaluate(inp).flags & bit


def test_velocity_limit_allows_only_opposing_torque_with_hysteresis() -> None:
    sup, inp = make()
    bit = MASK["VELOCITY"]
    inp.dtheta = 3.2
    inp.tau_requested = 2.0  # same direction as the motion
    d = sup.evaluate(inp)
    assert d.flags == bit and d.tau_out == 0.0 and d.motor_enable
    inp.tau_previous = 0.0
    inp.tau_requested = -1.0  # braking
    assert sup.evaluate(inp).tau_out == -1.0
    inp.dtheta = 2.9  # inside the 5 % hysteresis band: still limited
    assert sup.evaluate(inp).flags & bit
    inp.dtheta = 2.8
    assert not sup.evaluate(inp).flags & bit


def test_torque_saturation_to_actuator_limit_and_tightened_limit() -> None:
    sup, inp = make()
    inp.tau_previous = TAU_LIM
    inp.tau_requested = 30.0
    d = sup.evaluate(inp)
    assert d.flags == MASK["TORQUE_SAT"] and d.tau_out == TAU_LIM
    inp.tau_previous = -TAU_LIM
    inp.tau_requested = -1e9
    assert sup.evaluate(inp).tau_out == -TAU_LIM
    sup, inp = make(torque_limit_fraction=0.5)
    inp.tau_previous = 6.0
    inp.tau_requested = 7.0
    d = sup.evaluate(inp)
    assert d.tau_out == 6.0 and d.flags & MASK["TORQUE_SAT"]


def test_rate_limit_up_and_exemption_toward_zero() -> None:
    sup, inp = make()
    bit = MASK["TORQUE_RATE"]
    inp.tau_requested = 5.0
    d = sup.evaluate(inp)
    assert d.flags == bit and d.tau_out == pytest.approx(BASE_TAU + STEP)
    # a drop toward zero is not rate limited by default
    inp.tau_previous = 8.0
    inp.tau_requested = 0.0
    d = sup.evaluate(inp)
    assert d.tau_out == 0.0 and not d.flags & bit
    # a reversal goes through zero, then is rate limited
    inp.tau_requested = -8.0
    d = sup.evaluate(inp)
    assert d.tau_out == 0.0 and d.flags & bit
    inp.tau_previous = 0.0
    assert sup.evaluate(inp).tau_out == pytest.approx(-STEP)


def test_rate_limit_without_exemption_limits_reductions() -> None:
    sup, inp = make(rate_limit_exempt_toward_zero=False)
    inp.tau_previous = 8.0
    inp.tau_requested = 0.0
    d = sup.evaluate(inp)
    assert d.tau_out == pytest.approx(8.0 - STEP) and d.flags & MASK["TORQUE_RATE"]


def test_bogus_prev_beyond_limit_still_clipped() -> None:
    sup, inp = make()
    inp.tau_previous = 100.0
    inp.tau_requested = 100.0
    assert sup.evaluate(inp).tau_out == TAU_LIM


# ----------------------------------------------------------------------------- streaks, counters
def test_stale_after_one_period_missing_after_ten() -> None:
    sup, inp = make()
    cfg = SafetyConfig()
    assert (cfg.stale_after_cycles, cfg.missing_after_cycles) == (1, 10)
    for age, stale, missing in ((1, False, False), (2, True, False), (10, True, False), (11, True, True)):
        inp.age_encoder = age
        d = sup.evaluate(inp)
        assert bool(d.flags & MASK["ENC_STALE"]) == stale, age
        assert bool(d.flags & MASK["ENC_MISSING"]) == missing, age
    assert d.tau_out == 0.0 and not d.motor_enable


def test_send_fail_streak_resets_on_success() -> None:
    sup, inp = make()
    for _ in range(9):
        inp.can_send_failures = 1
        sup.evaluate(inp)
    inp.can_send_failures = 0
    sup.evaluate(inp)
    for _ in range(9):
        inp.can_send_failures = 1
        d = sup.evaluate(inp)
    assert not d.flags & MASK["CAN_TX_LOST"]
    d = sup.evaluate(inp)
    assert d.flags & MASK["CAN_TX_LOST"]


def test_malformed_frames_are_counted() -> None:
    sup, inp = make()
    inp.malformed_frames = 2
    sup.evaluate(inp)
    inp.malformed_frames = 3
    d = sup.evaluate(inp)
    assert sup.malformed_total == 5
    assert d.raised == 0  # still raised from the previous cycle, not newly
    assert sup.raise_counts[MASK["MALFORMED_FRAME"].bit_length() - 1] == 1


def test_observer_bad_mask_names_the_estimate() -> None:
    sup, inp = make()
    inp.estimates = [0.0, math.inf, 0.0, 55.0, 0.0, 0.0]
    d = sup.evaluate(inp)
    assert d.obs_bad == (1 << 1) | (1 << 3)
    assert d.flags == MASK["OBS_NONFINITE"] | MASK["OBS_DIVERGED"]


def test_fault_word_split_by_stop_mask() -> None:
    """Bits 0-31 (latched faults) always stop; of the informational bits 32-63 the mask picks."""
    sup, inp = make(fault_stop_mask=0xFFFF_FFFF | 1 << 40)
    inp.fw_fault_word = 1 << 33
    d = sup.evaluate(inp)
    assert d.flags == MASK["FW_FAULT_MINOR"] and d.motor_enable
    inp.fw_fault_word = 1 << 33 | 1 << 40
    d = sup.evaluate(inp)
    assert d.flags & MASK["FW_FAULT"] and not d.motor_enable


def test_first_cycle_dt_is_not_checked() -> None:
    sup = Supervisor(PROFILE, TS)
    inp = sup.new_input()
    inp.dt = 0.0
    assert sup.evaluate(inp).flags == 0
    assert sup.evaluate(inp).flags == MASK["CLOCK_BACKWARDS"]


def test_first_cycle_starts_from_zero_torque() -> None:
    sup = Supervisor(PROFILE, TS)
    inp = sup.new_input()
    inp.tau_requested = 5.0
    inp.tau_previous = 5.0  # ignored: the motor was not enabled before the first cycle
    assert sup.evaluate(inp).tau_out == pytest.approx(STEP)


# ----------------------------------------------------------------------------- reset semantics
def test_reset_with_nothing_latched() -> None:
    sup, _ = make()
    assert sup.request_reset() == (True, "nothing latched")


def test_reset_refused_if_any_cause_persists_and_clears_nothing() -> None:
    sup, inp = make()
    inp.fw_estop = True
    inp.load_cell_force_n = 58.0
    sup.evaluate(inp)
    inp.load_cell_force_n = 0.0  # overload gone, E-stop still pressed
    sup.evaluate(inp)
    ok, why = sup.request_reset()
    assert not ok and "FW_ESTOP" in why and "LC_OVERLOAD" not in why
    assert sup.latched == MASK["FW_ESTOP"] | MASK["LC_OVERLOAD"]
    inp.fw_estop = False
    sup.evaluate(inp)
    ok, why = sup.request_reset()
    assert ok and "FW_ESTOP" in why and "LC_OVERLOAD" in why
    assert sup.evaluate(inp).motor_enable


def test_stop_overrides_limit_and_warn() -> None:
    sup, inp = make()
    inp.theta = 0.5
    inp.gaps_encoder = 1
    inp.fw_estop = True
    d = sup.evaluate(inp)
    assert d.severity == Severity.STOP and d.tau_out == 0.0 and not d.motor_enable
    assert d.flags == MASK["ANGLE_SOFT"] | MASK["ENC_GAP"] | MASK["FW_ESTOP"]


def test_load_cell_saturation_limits_torque_to_the_cells_rating_and_clears():
    sup, inp = make()
    lc = PROFILE.load_cell
    cap = lc.range_n * lc.lever_arm_m * SafetyConfig().saturation_torque_fraction  # 6.75 N m
    inp.tau_previous = 10.0
    inp.tau_requested = 10.0
    inp.load_cell_force_n = lc.range_n
    inp.load_cell_saturated = True
    d = sup.evaluate(inp)
    assert d.flags & MASK["LC_SATURATED"] and d.severity == Severity.LIMIT
    assert d.tau_out == pytest.approx(cap) and d.motor_enable
    inp.load_cell_force_n = 20.0
    inp.load_cell_saturated = False
    inp.tau_previous = d.tau_out
    d = sup.evaluate(inp)
    assert not d.flags & MASK["LC_SATURATED"]
    assert d.tau_out == pytest.approx(cap + STEP)  # released, ramping back up at the rate limit


def test_no_rate_limit_noise_while_stopped():
    sup, inp = make()
    inp.fw_estop = True
    inp.tau_requested = 10.0  # the controller keeps asking; nothing goes out
    for _ in range(3):
        d = sup.evaluate(inp)
        assert d.tau_out == 0.0 and not d.motor_enable
        assert d.flags & MASK["FW_ESTOP"] and not d.flags & MASK["TORQUE_RATE"]
        inp.tau_previous = d.tau_out
