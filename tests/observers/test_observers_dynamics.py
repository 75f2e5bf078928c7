"""Analytic tests of GMO, KF and KF-M on an exactly simulated nominal model (deterministic)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from anklebot_hil.core.model import NominalModel, active_model, interaction_model
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.observers import GMO, KFMomentum, KFSine, ObserverParams

TS = 5e-4
W_SINE = 2.0 * math.pi * 0.25  # Table 1, flexion-extension
W_GAIT = tuple(2.0 * math.pi * f for f in (0.000027, 0.25, 0.5001))  # Table 1, gait


def simulate(model: NominalModel, d, n: int, tau_r=None, noise=(0.0, 0.0), seed: int = 0):
    """Exact nominal model, forward Euler at TS (the observers' own discretisation).

    ``I dtheta' = known_torque(theta, dtheta, tau_r) + d``; returns measured theta, dtheta, the
    torque and the true disturbance per cycle. ``noise`` = (sigma_theta, sigma_dtheta).
    """
    rng = np.random.default_rng(seed)
    if tau_r is None:

        def tau_r(t: float) -> float:
            return 6.0 * math.sin(2.0 * math.pi * 0.5 * t)  # above stiction: the joint keeps moving

    th = np.empty(n)
    dth = np.empty(n)
    tr = np.empty(n)
    dd = np.empty(n)
    x, v = 0.0, 0.0
    for k in range(n):
        t = k * TS
        th[k], dth[k], tr[k], dd[k] = x, v, tau_r(t), d(t)
        acc = (model.known_torque(x, v, tr[k]) + dd[k]) / model.inertia
        x, v = x + TS * v, v + TS * acc
    th += rng.normal(0.0, noise[0], n) if noise[0] else 0.0
    dth += rng.normal(0.0, noise[1], n) if noise[1] else 0.0
    return th, dth, tr, dd


def run(obs, th, dth, tr) -> np.ndarray:
    return np.array([obs.update(a, b, c) for a, b, c in zip(th, dth, tr, strict=True)])


def fit_sines(t: np.ndarray, y: np.ndarray, ws) -> list[tuple[float, float]]:
    """Amplitude and phase of the components of ``y`` at ``ws`` (joint least squares with an offset)."""
    x = np.column_stack([f(w * t) for w in ws for f in (np.sin, np.cos)] + [np.ones_like(t)])
    c, *_ = np.linalg.lstsq(x, y, rcond=None)
    return [(math.hypot(c[2 * j], c[2 * j + 1]), math.atan2(c[2 * j + 1], c[2 * j])) for j in range(len(ws))]


def fit_sine(t: np.ndarray, y: np.ndarray, w: float) -> tuple[float, float]:
    return fit_sines(t, y, [w])[0]


# --------------------------------------------------------------------------- GMO
@pytest.mark.parametrize("kind", ["interaction", "active"])
def test_gmo_step_follows_first_order_response(profile, kind):
    """Eq. 10: a constant step d gives r(t) = d (1 - exp(-K_I t)) with K_I = 4."""
    model = interaction_model(profile) if kind == "interaction" else active_model(profile, 1, Mode.RESISTIVE)
    d0 = 1.7
    n = int(3.0 / TS) + 1
    th, dth, tr, _ = simulate(model, lambda t: d0, n)
    r = run(GMO(model, ObserverParams(), TS), th, dth, tr)
    k_i = 4.0
    for t in (0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 3.0):
        k = round(t / TS)
        assert r[k] == pytest.approx(d0 * (1.0 - (1.0 - k_i * TS) ** k), abs=1e-9)  # exact discrete form
        assert r[k] == pytest.approx(d0 * (1.0 - math.exp(-k_i * t)), abs=1e-3 * d0)  # Eq. 10
    assert r[0] == 0.0


def test_gmo_gain_is_a_runtime_parameter(profile):
    model = interaction_model(profile)
    n = int(1.0 / TS) + 1
    th, dth, tr, _ = simulate(model, lambda t: -2.0, n)
    obs = GMO(model, ObserverParams(gmo_k_i=10.0), TS)
    r = run(obs, th, dth, tr)
    k = round(0.2 / TS)
    assert r[k] == pytest.approx(-2.0 * (1.0 - math.exp(-10.0 * 0.2)), abs=2e-3)
    with pytest.raises(ValueError):
        GMO(model, ObserverParams(gmo_k_i=100.0), ts=0.01)  # K_I ts >= 1


# --------------------------------------------------------------------------- KF (sine model)
@pytest.mark.parametrize("kind", ["interaction", "active"])
def test_kf_tracks_sine_at_model_frequency(profile, kind):
    """After convergence the KF estimate of a sine at omega_1 has negligible amplitude/phase error."""
    model = interaction_model(profile) if kind == "interaction" else active_model(profile, 3, Mode.PASSIVE)
    amp, phase = 1.5, 0.4
    n = int(12.0 / TS)
    th, dth, tr, dd = simulate(model, lambda t: amp * math.sin(W_SINE * t + phase), n)
    est = run(KFSine(model, ObserverParams(), TS, (W_SINE,)), th, dth, tr)
    t = np.arange(n) * TS
    sel = t >= 6.0
    a_est, p_est = fit_sine(t[sel], est[sel], W_SINE)
    a_ref, p_ref = fit_sine(t[sel], dd[sel], W_SINE)
    assert a_ref == pytest.approx(amp, rel=1e-9)
    assert a_est == pytest.approx(a_ref, rel=1e-3)
    assert abs(p_est - p_ref) < 2e-3  # rad (0.5 ms of lag at 0.25 Hz is 8e-4 rad)
    assert np.sqrt(np.mean((est[sel] - dd[sel]) ** 2)) < 0.01 * amp


def test_kf_gait_model_tracks_gait_disturbance(profile):
    """n_d = 3 with Table 1's near-zero frequency: offset + two sines are tracked after convergence."""
    model = active_model(profile, 1, Mode.PASSIVE)

    def d(t: float) -> float:
        return 0.5 + 1.0 * math.sin(W_GAIT[1] * t - 0.36) + 0.6 * math.sin(W_GAIT[2] * t + 2.56)

    n = int(60.0 / TS)
    th, dth, tr, dd = simulate(model, d, n)
    est = run(KFSine(model, ObserverParams(), TS, W_GAIT), th, dth, tr)
    t = np.arange(n) * TS
    sel = t >= 40.0  # the 0.5 Hz mode of the gait KF converges with a time constant of ~18 s
    err = est[sel] - dd[sel]
    assert np.sqrt(np.mean(err**2)) < 0.01 * (dd.max() - dd.min())
    fits = zip(fit_sines(t[sel], est[sel], W_GAIT[1:]), fit_sines(t[sel], dd[sel], W_GAIT[1:]), strict=True)
    for (a_e, p_e), (a_r, p_r) in fits:
        assert a_r > 0.5
        assert a_e == pytest.approx(a_r, rel=5e-3)
        assert abs(p_e - p_r) < 5e-3


# --------------------------------------------------------------------------- plain filterpy reference
def _plain_kf_sine(model: NominalModel, w: float) -> KalmanFilter:
    """Eqs. 11-12 and 18 for n_d = 1, written out by hand (d enters with +1/I, our sign)."""
    i, b, k = model.inertia, model.damping, model.stiffness
    ac = np.array(
        [
            [-b / i, -k / i, 0.0, 1.0 / i],
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, -(w**2)],
            [0.0, 0.0, 1.0, 0.0],
        ]
    )
    kf = KalmanFilter(dim_x=4, dim_z=2, dim_u=1)
    kf.F = np.eye(4) + ac * TS
    kf.B = np.array([[TS / i], [0.0], [0.0], [0.0]])
    kf.H = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    kf.Q = 0.1 * np.eye(4)
    kf.R = 0.001 * np.eye(2)
    return kf


def _plain_kf_m() -> KalmanFilter:
    """Eqs. 14-15 by hand: x = [p, d], p' = tau_bar + d, random walk d."""
    kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
    kf.F = np.array([[1.0, TS], [0.0, 1.0]])
    kf.B = np.array([[TS], [0.0]])
    kf.H = np.array([[1.0, 0.0]])
    kf.Q = 1e-4 * np.eye(2)
    kf.R = np.array([[1e-5]])
    return kf


def _run_plain_kf_sine(model, kf, th, dth, tr):
    out = np.empty(len(th))
    kf.x = np.array([[dth[0]], [th[0]], [0.0], [0.0]])
    for j in range(len(th)):
        kf.update(np.array([[dth[j]], [th[j]]]))
        out[j] = kf.x[3, 0]
        u = tr[j] - model.gravity_torque(th[j]) - model.friction_torque(dth[j], tr[j])
        kf.predict(u=u)
    return out


def _run_plain_kf_m(model, kf, th, dth, tr):
    out = np.empty(len(th))
    kf.x = np.array([[model.inertia * dth[0]], [0.0]])
    for j in range(len(th)):
        kf.update(model.inertia * dth[j])
        out[j] = kf.x[1, 0]
        kf.predict(u=model.known_torque(th[j], dth[j], tr[j]))
    return out


@pytest.mark.parametrize("kind", ["interaction", "active"])
def test_full_recursion_matches_plain_filterpy(profile, kind):
    """KF and KF-M (fast_path=False) equal a hand-built filterpy predict/update run to 1e-9."""
    model = interaction_model(profile) if kind == "interaction" else active_model(profile, 4, Mode.RESISTIVE)
    n = 4000
    th, dth, tr, _ = simulate(
        model, lambda t: 1.2 * math.sin(W_SINE * t) + 0.3, n, noise=(1e-4, 2e-3), seed=3
    )
    full = ObserverParams(fast_path=False)
    ref_kf = _run_plain_kf_sine(model, _plain_kf_sine(model, W_SINE), th, dth, tr)
    ref_kfm = _run_plain_kf_m(model, _plain_kf_m(), th, dth, tr)
    np.testing.assert_allclose(
        run(KFSine(model, full, TS, (W_SINE,)), th, dth, tr), ref_kf, rtol=0, atol=1e-9
    )
    np.testing.assert_allclose(run(KFMomentum(model, full, TS), th, dth, tr), ref_kfm, rtol=0, atol=1e-9)


@pytest.mark.parametrize("cls", [KFSine, KFMomentum])
def test_fast_path_matches_full_recursion_after_convergence(profile, cls):
    """From filterpy's P0 = I the full recursion converges to the DARE gain; estimates then agree."""
    model = active_model(profile, 2, Mode.COOPERATIVE)
    n = int(30.0 / TS)
    th, dth, tr, _ = simulate(model, lambda t: math.sin(W_SINE * t), n, noise=(1e-4, 2e-3), seed=5)
    kw = {"omegas": (W_SINE,)} if cls is KFSine else {}
    fast = cls(model, ObserverParams(fast_path=True), TS, **kw)
    full = cls(model, ObserverParams(fast_path=False), TS, **kw)
    e_fast, e_full = run(fast, th, dth, tr), run(full, th, dth, tr)
    np.testing.assert_allclose(full._kf.K, fast._plan.K, rtol=1e-9)  # converged filterpy gain == DARE gain
    scale = np.abs(e_full).max()
    early = np.abs(e_fast[: int(1.0 / TS)] - e_full[: int(1.0 / TS)]).max()
    late = np.abs(e_fast[int(25.0 / TS) :] - e_full[int(25.0 / TS) :]).max()
    assert early > 1e-3 * scale  # they do differ during the covariance transient ...
    assert late < 1e-9 * scale  # ... and agree to round-off after convergence


@pytest.mark.parametrize("omegas", [(W_SINE,), W_GAIT], ids=["sine", "gait"])
def test_fast_path_equals_full_recursion_started_at_steady_state(profile, omegas):
    """With P0 = the DARE solution, filterpy's recursion stays at that fixed point and equals the fast path.

    (For the gait model, the recursion from P0 = I needs minutes of simulated time to converge: the
    steady-state covariance is ~2.6e5 in the companion coordinate d^(5).)
    """
    model = interaction_model(profile)
    n = int(5.0 / TS)
    th, dth, tr, _ = simulate(model, lambda t: math.sin(W_SINE * t) + 0.2, n, noise=(1e-4, 2e-3), seed=7)
    for cls, kw in ((KFSine, {"omegas": omegas}), (KFMomentum, {})):
        fast = cls(model, ObserverParams(fast_path=True), TS, **kw)
        full = cls(model, ObserverParams(fast_path=False), TS, **kw)
        full.p0 = None
        full.reset()
        e_fast, e_full = run(fast, th, dth, tr), run(full, th, dth, tr)
        p_ss = fast._plan.P
        np.testing.assert_allclose(full._kf.P, p_ss, rtol=0, atol=1e-9 * np.abs(p_ss).max())
        np.testing.assert_allclose(e_fast, e_full, rtol=0, atol=1e-9 * np.abs(e_full).max())


# --------------------------------------------------------------------------- no disturbance
@pytest.mark.parametrize("kind", ["interaction", "active"])
def test_zero_disturbance_gives_zero_estimates(profile, kind):
    model = interaction_model(profile) if kind == "interaction" else active_model(profile, 5, Mode.PASSIVE)
    n = int(6.0 / TS)
    th, dth, tr, _ = simulate(model, lambda t: 0.0, n)
    obs = [
        GMO(model, ObserverParams(), TS),
        KFSine(model, ObserverParams(), TS, W_GAIT),
        KFMomentum(model, ObserverParams(), TS),
    ]
    for o in obs:
        assert np.abs(run(o, th, dth, tr)).max() < 1e-9, o.name
    # with encoder/velocity noise (sigma 1e-4 rad, 2e-3 rad/s): small and zero-mean after 2 s
    th, dth, tr, _ = simulate(model, lambda t: 0.0, n, noise=(1e-4, 2e-3), seed=11)
    for o in obs:
        o.reset()
        e = run(o, th, dth, tr)[int(2.0 / TS) :]
        assert abs(e.mean()) < 0.02, o.name
        assert np.sqrt(np.mean(e**2)) < 0.2, o.name


def test_kfm_is_a_slow_low_pass_of_about_one_second(profile):
    """Paper: KF-M lags by about 1 s. With Q = 1e-4 I, R = 1e-5 the step reaches 63 % in ~0.5-1.5 s."""
    model = interaction_model(profile)
    n = int(6.0 / TS)
    th, dth, tr, _ = simulate(model, lambda t: 1.0, n)
    e = run(KFMomentum(model, ObserverParams(), TS), th, dth, tr)
    t63 = np.argmax(e >= 0.632) * TS
    assert 0.5 < t63 < 1.5
    assert e[-1] == pytest.approx(1.0, abs=0.02)
