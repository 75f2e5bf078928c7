"""Property tests: arbitrary (also hostile) inputs never break the supervisor's guarantees."""

from __future__ import annotations

import dataclasses
import math

from hypothesis import given, settings
from hypothesis import strategies as st

from anklebot_hil.device.profile import load_profile
from anklebot_hil.safety import MASK, STOP_MASK, SafetyConfig, SafetyInput, Supervisor
from anklebot_hil.safety.ramp import ShutdownRamp

TS = 0.0005
PROFILE = load_profile()
TAU_LIM = PROFILE.actuator.torque_limit_nm
STEP = PROFILE.actuator.torque_rate_limit_nm_per_s * TS

any_float = st.floats(allow_nan=True, allow_infinity=True)


def near(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Mostly plausible values, sometimes anything (NaN, inf, huge)."""
    return st.one_of(st.floats(lo, hi), st.floats(lo, hi), st.floats(lo, hi), any_float)


small_int = st.one_of(st.just(0), st.integers(-3, 5), st.integers(-(1 << 70), 1 << 70))
boolean = st.one_of(st.just(False), st.booleans())

FIELD_STRATEGIES = {
    "t": near(0.0, 100.0),
    "theta": near(-1.0, 1.0),
    "dtheta": near(-6.0, 6.0),
    "tau_requested": near(-30.0, 30.0),
    "tau_previous": near(-15.0, 15.0),
    "load_cell_force_n": near(-60.0, 60.0),
    "load_cell_saturated": boolean,
    "motor_current_a": near(-10.0, 10.0),
    "motor_enabled_fw": boolean,
    "motor_angle_rad": st.one_of(st.just(float("nan")), near(-40.0, 40.0)),  # NaN: no motor encoder
    "seq_encoder": st.one_of(st.just(-1), st.integers(0, 255), small_int),
    "seq_current": st.one_of(st.just(-1), st.integers(0, 255), small_int),
    "age_encoder": small_int,
    "age_current": small_int,
    "age_load_cell": small_int,
    "gaps_encoder": small_int,
    "gaps_current": small_int,
    "gaps_load_cell": small_int,
    "can_send_failures": small_int,
    "can_error_frames": small_int,
    "can_tx_queue_full": small_int,
    "can_bus_off": boolean,
    "malformed_frames": small_int,
    "staging_failures": small_int,
    "log_write_failed": boolean,
    "fw_fault_word": small_int,
    "fw_state": small_int,
    "fw_estop": boolean,
    "fw_reboots": st.one_of(st.just(0), st.integers(0, 3)),
    "fw_status_age": small_int,
    "estimates": st.lists(near(-60, 60), min_size=6, max_size=6),
    "overrun_streak": small_int,
    "dt": near(-1e-3, 2e-2),
}
assert set(FIELD_STRATEGIES) == {f.name for f in dataclasses.fields(SafetyInput)}

inputs = st.fixed_dictionaries(FIELD_STRATEGIES)
steps = st.lists(st.tuples(inputs, st.booleans()), min_size=1, max_size=25)
configs = st.builds(
    SafetyConfig,
    torque_limit_fraction=st.floats(0.05, 1.0),
    rate_limit_exempt_toward_zero=st.booleans(),
    # any allowed config: the FAULT state and the 32 latched-fault bits always stop (safety/config.py)
    fw_fault_states=st.lists(st.integers(0, 8), max_size=3).map(lambda s: (3, *s)),
    fault_stop_mask=st.integers(0, (1 << 32) - 1).map(lambda hi: hi << 32 | 0xFFFF_FFFF),
)


@settings(max_examples=300, deadline=None)
@given(steps=steps, config=configs)
def test_random_inputs_never_raise_never_exceed_limit_never_torque_while_stopped(steps, config) -> None:
    sup = Supervisor(PROFILE, TS, config)
    lim = PROFILE.actuator.torque_limit_nm * config.torque_limit_fraction
    inp = sup.new_input()
    was_enabled = False
    for fields, reset in steps:
        for k, v in fields.items():
            setattr(inp, k, v)
        if reset:
            ok, why = sup.request_reset()
            assert isinstance(ok, bool) and isinstance(why, str)
        d = sup.evaluate(inp)
        tau = d.tau_out
        assert isinstance(tau, float) and math.isfinite(tau)
        assert abs(tau) <= lim
        assert d.flags == d.active | d.latched
        assert d.latched & ~STOP_MASK == 0
        if d.latched & STOP_MASK or d.flags & STOP_MASK:
            assert tau == 0.0 and d.motor_enable is False and d.severity == 3
        else:
            assert d.motor_enable is True
            # never grows faster than the rate limit (from 0 if the motor was off last cycle)
            prev = inp.tau_previous if was_enabled else 0.0
            if math.isfinite(prev):
                assert abs(tau) <= abs(prev) + STEP + 1e-12
            # soft-range policy: never pushes further out
            if d.flags & MASK["ANGLE_SOFT"]:
                centre = 0.5 * (PROFILE.range_of_motion.soft_min_rad + PROFILE.range_of_motion.soft_max_rad)
                assert (tau >= 0.0) if inp.theta < centre else (tau <= 0.0)
            if d.flags & MASK["VELOCITY"]:
                assert tau * inp.dtheta <= 0.0
        was_enabled = d.motor_enable


@settings(max_examples=100, deadline=None)
@given(
    taus=st.lists(near(-30.0, 30.0), min_size=1, max_size=60),
    ramp_s=st.floats(0.0, 0.02),
    start_at=st.integers(0, 10),
)
def test_shutdown_ramp_never_exceeds_request_and_ends_disabled(taus, ramp_s, start_at) -> None:
    ramp = ShutdownRamp(TS, ramp_s)
    n_ramp = round(ramp_s / TS)
    last_factor = 1.0
    for k, t in enumerate(taus):
        if k == start_at:
            ramp.start()
        out = ramp.step(t)
        if not ramp.active:
            assert out is t or (math.isnan(t) and math.isnan(out))
            continue
        assert ramp.factor <= last_factor
        last_factor = ramp.factor
        if ramp.done:
            assert out == 0.0 and not ramp.motor_enable
        else:
            assert abs(out) <= abs(t) or math.isnan(t)
            assert ramp.motor_enable
    if len(taus) > start_at + n_ramp:
        assert ramp.done
