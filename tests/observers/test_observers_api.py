"""Interface tests: default set, model switching, parameters, determinism and replay."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pydantic import ValidationError

import anklebot_hil.observers.base as base
from anklebot_hil.core.model import active_model, interaction_model
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.record import ESTIMATE_FIELDS, RECORD_FIELDS
from anklebot_hil.observers import (
    ESTIMATE_COLUMNS,
    GMO,
    INPUT_FIELDS,
    TRAJECTORY_FIELDS,
    KFMomentum,
    KFSine,
    ObserverParams,
    default_observers,
    disturbance_companion,
    run_offline,
    set_user_mode,
)
from anklebot_hil.observers.base import ModelConsts, gravity_friction

TS = 5e-4
W_SINE = 2.0 * math.pi * 0.25
W_GAIT = tuple(2.0 * math.pi * f for f in (0.000027, 0.25, 0.5001))


def inputs(n: int, seed: int = 0):
    """Deterministic, plausible per-cycle inputs (theta, dtheta, tau_r) with noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * TS
    th = 0.17 * np.sin(W_SINE * t) + rng.normal(0, 1e-4, n)
    dth = 0.17 * W_SINE * np.cos(W_SINE * t) + rng.normal(0, 2e-3, n)
    tr = 5.0 * np.sin(W_SINE * t + 0.3) + rng.normal(0, 0.03, n)
    return th, dth, tr


def test_default_set_order_matches_record_columns(profile):
    obs = default_observers(profile, 1, Mode.PASSIVE, (W_SINE,), TS)
    assert tuple(o.column for o in obs) == ESTIMATE_COLUMNS == ESTIMATE_FIELDS
    assert [o.name for o in obs] == ["gmo", "kf", "kfm"] * 2 + ["sakf"] * 2
    assert [o.kind for o in obs] == ["interaction"] * 3 + ["active"] * 3 + ["interaction", "active"]
    assert obs[0].model == interaction_model(profile)
    assert obs[3].model == active_model(profile, 1, Mode.PASSIVE)
    for o in obs:
        assert all(f in RECORD_FIELDS for f in o.inputs_used)
        # the SAKF also reads the daemon's reference (cooperative stick phases), the paper's three do not
        assert o.inputs_used == (INPUT_FIELDS + TRAJECTORY_FIELDS if o.name == "sakf" else INPUT_FIELDS)
        json.dumps(o.describe())  # log metadata is plain data
    assert obs[1].n == 4 and default_observers(profile, 1, Mode.PASSIVE, W_GAIT, TS)[1].n == 8


def test_set_user_mode_is_a_cached_switch(profile, monkeypatch):
    obs = default_observers(profile, 1, Mode.PASSIVE, W_GAIT, TS)

    def boom(*a, **k):
        raise AssertionError("DARE solved at run time")

    for mod in ("kf_sine", "kf_momentum"):
        monkeypatch.setattr(f"anklebot_hil.observers.{mod}.steady_state_gain", boom)
    for uid in profile.users:
        for mode in Mode:
            set_user_mode(obs, profile, uid, mode)
            assert obs[4].model == active_model(profile, uid, mode)
            assert obs[1].model == interaction_model(profile)
            for o in obs:
                o.update(0.05, 0.3, 1.0)


def test_run_offline_replays_the_loop_bit_for_bit(profile):
    """Inputs + the model in force per cycle (user, mode) reproduce every estimate exactly."""
    n = 6000
    th, dth, tr = inputs(n, seed=1)
    modes = np.repeat([Mode.PASSIVE, Mode.RESISTIVE, Mode.COOPERATIVE], n // 3)
    obs = default_observers(profile, 2, Mode.PASSIVE, W_GAIT, TS)
    live = np.empty((n, len(obs)))
    for k in range(n):  # the loop: switch first, then update
        if k == 0 or modes[k] != modes[k - 1]:
            set_user_mode(obs, profile, 2, Mode(modes[k]))
        for j, o in enumerate(obs):
            live[k, j] = o.update(th[k], dth[k], tr[k])
    fresh = default_observers(profile, 2, Mode.PASSIVE, W_GAIT, TS)
    for j, o in enumerate(fresh):
        follows = o.kind == "active" or o.follows_user_model  # the SAKF runs on the user's lumped model
        models = [active_model(profile, 2, Mode(m)) if follows else o.model for m in modes]
        assert np.array_equal(run_offline(o, th, dth, tr, models), live[:, j])
    # and an observer reused after reset() equals a fresh one
    assert np.array_equal(run_offline(obs[0], th, dth, tr), run_offline(fresh[0], th, dth, tr))


def test_reset_and_first_sample(profile):
    th, dth, tr = inputs(2000, seed=2)
    for o in default_observers(profile, 3, Mode.RESISTIVE, (W_SINE,), TS):
        a = run_offline(o, th, dth, tr)
        # the SAKF starts at tau_a = 0 too, but publishes tau_int = tau_a - the foot's nominal torque
        # (or, if the first sample is in the stick band, the clamp of a stuck joint)
        assert a[0] == 0.0 or o.name == "sakf"
        o.reset()
        assert o.d_hat == 0.0
        assert np.array_equal(run_offline(o, th, dth, tr, reset=False), a)


def test_non_finite_inputs_hold_the_estimate(profile):
    th, dth, tr = inputs(500, seed=3)
    for o in default_observers(profile, 1, Mode.PASSIVE, (W_SINE,), TS):
        run_offline(o, th, dth, tr)
        last = o.d_hat
        state = getattr(o, "state", None)
        for bad in ((math.nan, 0.1, 1.0), (0.0, math.inf, 1.0), (0.0, 0.1, -math.inf)):
            assert o.update(*bad) == last
        if state is not None:
            assert np.array_equal(o.state, state)


def test_mode_switch_is_bumpless(profile):
    """A mode change keeps the estimator state: no jump beyond what the new model explains."""
    th, dth, tr = inputs(4000, seed=4)
    for cls, kw in ((GMO, {}), (KFSine, {"omegas": (W_SINE,)}), (KFMomentum, {})):
        models = [active_model(profile, 1, m) for m in Mode]
        o = cls(models[0], ObserverParams(), TS, models=models, **kw)
        run_offline(o, th[:3000], dth[:3000], tr[:3000])
        before = o.d_hat
        o.set_model(models[1])
        after = o.update(th[3000], dth[3000], tr[3000])
        assert abs(after - before) < 0.5, cls.__name__


def test_user_change_rescales_momentum_states(profile):
    """GMO and KF-M keep momentum states consistent when the inertia changes (user change)."""
    m1, m2 = active_model(profile, 1, Mode.PASSIVE), active_model(profile, 6, Mode.PASSIVE)
    assert m1.inertia != m2.inertia
    for cls in (GMO, KFMomentum):
        o = cls(m1, ObserverParams(), TS, models=[m2])
        for _ in range(2000):
            o.update(0.0, 0.5, 0.0)  # steady velocity, stuck-free
        before = o.d_hat
        o.set_model(m2)
        assert abs(o.update(0.0, 0.5, 0.0) - before) < 0.05 * max(1.0, abs(before)), cls.__name__


def test_params_bounds_and_runtime_change(profile):
    with pytest.raises(ValidationError):
        ObserverParams(gmo_k_i=0.0)
    with pytest.raises(ValidationError):
        ObserverParams(kfm_a_d=1.0)  # an unstable disturbance model
    with pytest.raises(ValidationError):
        ObserverParams(kf_q=-1.0)
    with pytest.raises(ValidationError):
        ObserverParams(k_i=4.0)  # unknown field
    p = ObserverParams()
    assert (p.gmo_k_i, p.kf_q, p.kf_r, p.kfm_q, p.kfm_r, p.kfm_a_d, p.fast_path) == (
        4.0,
        0.1,
        1e-3,
        1e-4,
        1e-5,
        0.0,
        True,
    )
    m = interaction_model(profile)
    o = KFMomentum(m, p, TS)
    k_before = o._plan.K.copy()
    plans = o.prepare_params(ObserverParams(kfm_a_d=-2.0, kfm_q=1e-3))
    o.apply_params(ObserverParams(kfm_a_d=-2.0, kfm_q=1e-3), plans)
    assert o._plan.F[1, 1] == pytest.approx(1.0 - 2.0 * TS)
    assert not np.allclose(o._plan.K, k_before)


@pytest.mark.parametrize("cls", [KFSine, KFMomentum])
def test_toggle_fast_path_at_run_time(profile, cls):
    """fast -> full continues from the same prior with the steady-state covariance: same outputs."""
    m = active_model(profile, 1, Mode.COOPERATIVE)
    kw = {"omegas": (W_SINE,)} if cls is KFSine else {}
    th, dth, tr = inputs(4000, seed=5)
    ref = cls(m, ObserverParams(), TS, **kw)
    a = run_offline(ref, th, dth, tr)
    o = cls(m, ObserverParams(), TS, **kw)
    run_offline(o, th[:2000], dth[:2000], tr[:2000])
    o.set_params(ObserverParams(fast_path=False))
    b = run_offline(o, th[2000:], dth[2000:], tr[2000:], reset=False)
    np.testing.assert_allclose(b, a[2000:], rtol=0, atol=1e-9)
    o.set_params(ObserverParams(fast_path=True))
    assert o.update(th[0], dth[0], tr[0]) == pytest.approx(o.d_hat)


def test_companion_form_matches_eqs_18_to_20():
    w = W_SINE
    np.testing.assert_array_equal(disturbance_companion([w]), [[0.0, -(w**2)], [1.0, 0.0]])
    w1, w2, w3 = W_GAIT
    a = disturbance_companion(W_GAIT)
    d1 = w1**2 + w2**2 + w3**2
    d2 = w1**2 * w2**2 + w1**2 * w3**2 + w2**2 * w3**2
    d3 = w1**2 * w2**2 * w3**2
    np.testing.assert_allclose(a[0], [0.0, -d1, 0.0, -d2, 0.0, -d3], rtol=1e-14)
    np.testing.assert_array_equal(a[1:, :-1], np.eye(5))
    np.testing.assert_array_equal(a[1:, -1], 0.0)
    assert d3 == pytest.approx(7.0e-7, rel=0.05)  # the f = 0.000027 Hz component, kept as data
    # eigenvalues are +- i omega_n (the ~1.7e-4 pair is ill-conditioned as eigenvalues, not as a model)
    ev = np.sort(np.abs(np.linalg.eigvals(a)))
    np.testing.assert_allclose(ev[2:], np.repeat(W_GAIT[1:], 2), rtol=1e-9)
    with pytest.raises(ValueError):
        disturbance_companion([])
    with pytest.raises(ValueError):
        disturbance_companion([math.nan])


def test_dare_solution_and_fallback(profile):
    """scipy's DARE and the doubling fallback agree; the gait gain solves the filtering DARE."""
    m = active_model(profile, 1, Mode.PASSIVE)
    o = KFSine(m, ObserverParams(), TS, W_GAIT)
    f, h, q, r = o._plan.F, o._plan.H, o._plan.Q, o._plan.R
    p_dare = o._plan.P
    p_sda = base._iterate_riccati(f, h, q, r)
    assert np.abs(p_sda - p_dare).max() < 1e-8 * np.abs(p_dare).max()
    assert base._dare_residual(p_dare, f, h, q, r) < 1e-12 * np.abs(p_dare).max()
    # the closed-loop filter is stable
    assert np.abs(np.linalg.eigvals(f @ (np.eye(8) - o._plan.K @ h))).max() < 1.0


def test_inlined_known_torque_is_bit_identical(profile):
    """The hot-path friction/gravity code equals NominalModel's (Eq. 4), including the edges."""
    rng = np.random.default_rng(9)
    models = [interaction_model(profile)] + [active_model(profile, 1, m) for m in Mode]
    fr = profile.friction
    edge_v = [0.0, fr.stiction_velocity_rad_s, -fr.stiction_velocity_rad_s, 1e-9, -0.3, 2.0]
    edge_t = [0.0, fr.static_nm, -fr.static_nm, 3.0, -5.0, 1e-12]
    cases = [(0.1, v, t) for v in edge_v for t in edge_t] + [
        (float(a), float(b), float(c))
        for a, b, c in zip(
            rng.normal(0, 0.3, 500), rng.normal(0, 0.5, 500), rng.normal(0, 5, 500), strict=True
        )
    ]
    for m in models:
        c = ModelConsts.of(m)
        for th, v, t in cases:
            g, f = gravity_friction(c, th, v, t)
            assert g == m.gravity_torque(th) and f == m.friction_torque(v, t)
            tau_bar = t - c.damping * v - c.stiffness * th - g - f
            assert tau_bar == m.known_torque(th, v, t)
