"""Frozen-sensor plausibility checks (safety/plausibility.py): pure checks, and no false positive in
emulated sessions of every experiment and mode, including a joint held at rest by friction."""

from __future__ import annotations

import numpy as np
import pytest

from anklebot_hil.app.session import run_emulated
from anklebot_hil.core.experiments import get_experiment
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.record import COL
from anklebot_hil.device.profile import load_profile
from anklebot_hil.safety import MASK, STOP_MASK, SafetyConfig, Supervisor
from anklebot_hil.safety.plausibility import repeat_probability

PROFILE = load_profile()
TS = 1.0 / 2000.0
FROZEN = MASK["ENC_FROZEN"] | MASK["CUR_FROZEN"] | MASK["LC_FROZEN"]


def _sup(**cfg: object) -> Supervisor:
    sup = Supervisor(PROFILE, TS, SafetyConfig.model_validate(cfg))
    inp = sup.input
    inp.motor_enabled_fw = True
    return sup


def test_noise_figures_make_the_repeat_bound_safe() -> None:
    """The emulator's current and load-cell noise is 15 quanta rms: a healthy sensor repeating its value
    20 times in a row is below 1e-28 per frame (less than once in 1e18 hours at 2 kHz)."""
    s = PROFILE.emulator.sensors
    n = SafetyConfig().frozen_identical_frames
    p_cur = repeat_probability(s.current_noise_nm / PROFILE.actuator.joint_nm_per_a, 0.001, n)
    p_lc = repeat_probability(s.load_cell_noise_n, 0.01, n)
    assert p_cur < 1e-28 and p_lc < 1e-28
    assert repeat_probability(15.0, 1.0, 2) == pytest.approx(1 / (np.sqrt(2 * np.pi) * 15 * np.sqrt(2)))


def test_current_repeats_flag_at_the_bound_only_while_enabled() -> None:
    sup = _sup()
    inp = sup.input
    n = sup.config.frozen_identical_frames
    inp.motor_current_a = 0.123
    for i in range(n - 1):
        inp.load_cell_force_n = 0.01 * i  # a live load cell
        assert not sup.evaluate(inp).active & MASK["CUR_FROZEN"], i
    inp.load_cell_force_n = -1.0
    d = sup.evaluate(inp)  # the n-th identical frame
    assert d.active & MASK["CUR_FROZEN"] and d.tau_out == 0.0 and not d.motor_enable
    assert d.latched & MASK["CUR_FROZEN"]
    assert sup.request_reset()[0] is False  # cause persists
    inp.motor_current_a = 0.124
    inp.load_cell_force_n = -1.01
    sup.evaluate(inp)
    ok, why = sup.request_reset()
    assert ok, why
    # a disabled drive reporting a clean constant is no evidence
    sup2 = _sup()
    sup2.input.motor_enabled_fw = False
    for i in range(5 * n):
        sup2.input.load_cell_force_n = 0.01 * i
        assert not sup2.evaluate(sup2.input).flags & FROZEN


def test_stale_cycles_neither_count_nor_reset() -> None:
    """Only new frames (age 0) count; a cycle without a new frame is the stale/missing checks' business."""
    sup = _sup()
    inp = sup.input
    inp.motor_enabled_fw = False  # (a constant current of a disabled drive is no evidence)
    n = sup.config.frozen_identical_frames
    inp.load_cell_force_n = 1.5
    for i in range(n - 1):
        inp.age_load_cell = 0
        sup.evaluate(inp)
        inp.age_load_cell = 1  # one stale cycle between frames
        assert not sup.evaluate(inp).active & MASK["LC_FROZEN"], i
    inp.age_load_cell = 0
    assert sup.evaluate(inp).active & MASK["LC_FROZEN"]


def test_saturated_load_cell_is_not_frozen() -> None:
    sup = _sup()
    inp = sup.input
    inp.motor_enabled_fw = False
    inp.load_cell_force_n = PROFILE.load_cell.range_n
    inp.load_cell_saturated = True
    for _ in range(100):
        assert not sup.evaluate(inp).flags & MASK["LC_FROZEN"]


def test_constant_encoder_needs_torque_evidence() -> None:
    """A constant count within the friction band is a joint at rest; beyond it, the joint cannot be."""
    sup = _sup()
    inp = sup.input
    bound = sup.frozen.torque_bound_nm
    assert bound == pytest.approx(1.15 * PROFILE.friction.static_nm + 0.35)
    nm_per_a = PROFILE.actuator.joint_nm_per_a
    lc_per_nm = 1.0 / (PROFILE.load_cell.lever_arm_m * PROFILE.load_cell.scale)
    n = sup.config.frozen_encoder_frames
    inp.theta = 0.1
    k = 0
    for k in range(400):  # motor holds 6 N m, patient pushes back 2 N m: net 4 N m < bound (at rest)
        inp.motor_current_a = 6.0 / nm_per_a + (1e-3 if k % 2 else 0.0)
        inp.load_cell_force_n = -2.0 * lc_per_nm + (1e-2 if k % 3 else 0.0)
        assert not sup.evaluate(inp).flags & FROZEN, k
    inp.load_cell_force_n = -0.5 * lc_per_nm  # net 5.5 N m > bound: cannot be at rest
    for k in range(n):
        inp.motor_current_a = 6.0 / nm_per_a + (1e-3 if k % 2 else 0.0)
        d = sup.evaluate(inp)
        assert bool(d.active & MASK["ENC_FROZEN"]) == (k == n - 1), k
    assert d.tau_out == 0.0 and not d.motor_enable


def _longest_repeat(x: np.ndarray, mask: np.ndarray) -> int:
    best = run = 0
    for same in (x[1:] == x[:-1]) & mask[1:]:
        run = run + 1 if same else 0
        best = max(best, run)
    return best


@pytest.mark.parametrize(
    ("experiment", "duration_s", "user", "seed"),
    [(1, 6.0, 1, 0), (2, 3.0, 3, 1), (3, 3.0, 6, 2)],
    ids=["exp1-passive-resistive-cooperative", "exp2-gait-passive", "exp3-gait-resistive"],
)
def test_no_false_positive_in_normal_sessions(experiment, duration_s, user, seed) -> None:
    """Lockstep sessions of Exp 1-3 (every mode): no frozen-sensor flag, no stop at all, and the evidence
    stays far from the bounds (current/load-cell repeats, encoder torque balance while the count repeats)."""
    res = run_emulated(PROFILE, experiment=experiment, user=user, seed=seed, duration_s=duration_s)
    rec = res.records
    fl = rec[:, COL["flags"]].astype(np.int64)
    assert not (fl & FROZEN).any() and not (fl & STOP_MASK).any()
    modes = set(rec[:, COL["mode"]].astype(int))
    assert modes == {int(s.mode) for s in get_experiment(experiment).segments}
    if experiment == 1:
        assert modes == {int(m) for m in Mode}
    cfg = SafetyConfig()
    unsat = (fl & MASK["LC_SATURATED"]) == 0  # a saturated cell reports its range, bit-identical (excluded)
    on = rec[:, COL["motor_enabled"]] == 1.0
    assert _longest_repeat(rec[:, COL["tau_r_nm"]], on) < cfg.frozen_identical_frames // 3
    assert _longest_repeat(rec[:, COL["tau_lc_nm"]], unsat) < cfg.frozen_identical_frames // 3
    # encoder: the joint does sit still (stuck by friction at reversals, during the start ramp) ...
    theta = rec[:, COL["theta_rad"]]
    assert _longest_repeat(theta, np.ones(len(rec), bool)) >= cfg.frozen_encoder_frames
    # ... but never with a torque balance beyond the bound over frozen_encoder_frames repeats
    r = np.abs(rec[:, COL["tau_r_nm"]] + rec[:, COL["tau_lc_nm"]])
    bound = Supervisor(PROFILE, TS).frozen.torque_bound_nm
    n = cfg.frozen_encoder_frames
    same = np.r_[False, theta[1:] == theta[:-1]]
    worst, run = 0.0, 0
    for k in range(len(rec)):
        run = run + 1 if same[k] else 0
        if run >= n:
            worst = max(worst, float(r[k - n + 1 : k + 1].min()))
    assert worst < bound - 0.1, (worst, bound)  # (Exp 1, 60 s, user 1: 4.26 vs 4.81 N m)
