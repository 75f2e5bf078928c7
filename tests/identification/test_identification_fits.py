"""Identification fits on synthetic data (no emulator): Eq. 6 FRF fit and the Eq. 4 friction estimators."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from anklebot_hil.identification import frf as F
from anklebot_hil.identification.friction import direct_estimate, paper_estimate, synthetic_ramp

FS = 2000.0


def _zoh_response(
    u: np.ndarray, inertia: float, damping: float, stiffness: float, method: str = "zoh"
) -> np.ndarray:
    num, den, _ = signal.cont2discrete(([1.0], [inertia, damping, stiffness]), 1.0 / FS, method=method)
    return signal.lfilter(np.ravel(num), den, u)


@pytest.mark.parametrize(("inertia", "damping", "stiffness"), [(0.026, 0.8, 25.0), (0.032, 2.4, 80.0)])
def test_frf_fit_recovers_second_order_system_within_1_percent(
    inertia: float, damping: float, stiffness: float
):
    u = F.random_perturbation(30.0, FS, 7.7, 100.0, seed=3)
    y = _zoh_response(u, inertia, damping, stiffness)
    y += np.random.default_rng(0).normal(0.0, 1e-5, len(y))
    _, fit = F.identify_eq6(u, y, FS, delay_s=0.5 / FS)
    assert fit.inertia == pytest.approx(inertia, rel=0.01)
    assert fit.damping == pytest.approx(damping, rel=0.01)
    assert fit.stiffness == pytest.approx(stiffness, rel=0.01)
    assert fit.ci95["stiffness"] < 0.05 * stiffness


def test_instrumented_ratio_removes_the_feedback_loop():
    """theta / tau_in through the instrument u, tau_in = u - K_v theta (closed loop): the open-loop plant."""
    u = F.random_perturbation(30.0, FS, 7.7, 100.0, seed=4)
    inertia, damping, stiffness, kv = 0.016, 0.6, 20.0, 5.0
    theta = _zoh_response(u, inertia, damping, stiffness + kv, method="bilinear")  # no sampling lag
    tau_in = u - kv * theta
    fit = F.fit_second_order(F.instrumented_ratio(u, theta, tau_in, FS))
    assert fit.stiffness == pytest.approx(stiffness, rel=0.01)
    assert fit.damping == pytest.approx(damping, rel=0.02)


def test_frf_fit_refuses_incoherent_data():
    rng = np.random.default_rng(1)
    with pytest.raises(F.FitFailed, match="coherence too low"):
        F.identify_eq6(rng.standard_normal(40000), rng.standard_normal(40000), FS)


def test_perturbation_is_seeded_bounded_and_rate_limited():
    a = F.random_perturbation(5.0, FS, 7.7, 100.0, seed=7, rate_limit_nm_per_s=1000.0)
    b = F.random_perturbation(5.0, FS, 7.7, 100.0, seed=7, rate_limit_nm_per_s=1000.0)
    assert np.array_equal(a, b)
    assert np.max(np.abs(a)) <= 7.7 + 1e-9
    assert np.max(np.abs(np.diff(a))) <= 1000.0 / FS + 1e-9
    assert a[0] == 0.0 and abs(a[-1]) < 0.01


TRUE = {"static": 3.88, "coulomb": 3.76, "viscous": 0.71, "inertia": 0.010}


@pytest.fixture(scope="module")
def ramps():
    return [synthetic_ramp(h, d, theta_max=0.4, **TRUE) for h in (1.0, 2.0) for d in (1, -1)]


@pytest.mark.parametrize("estimator", [paper_estimate, direct_estimate])
def test_friction_estimators_recover_eq4_from_a_synthetic_ramp(ramps, estimator):
    est = estimator(ramps, 1 << 16, TRUE["inertia"])
    assert est.static_nm == pytest.approx(TRUE["static"], rel=0.01)
    assert est.coulomb_nm == pytest.approx(TRUE["coulomb"], rel=0.01)
    assert est.viscous_total_nms == pytest.approx(TRUE["viscous"], rel=0.02)


def test_friction_regression_refuses_too_few_sliding_samples():
    short = synthetic_ramp(2.0, 1, theta_max=0.002, **TRUE)
    with pytest.raises(F.FitFailed, match="too few sliding samples"):
        paper_estimate([short], 1 << 16, TRUE["inertia"])
