"""Foot impedance by filtered instrumental variables (identification/foot_iv.py).

1. Synthetic, no emulator: an exactly discretised linear robot + foot in closed loop (K_v = 5), the command
   held over each period, the load cell sampled at the period's end, an effort torque the patient adds:
   the foot's I_h, B_h, K_h within 1 %.
2. The emulator's plant (Eq. 4 Karnopp friction, no sensors or daemon): with the stick-capture term the
   fit is within 4 %; without it the inertia comes out > 7 % low (the missed stopping impulses).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import linalg, signal

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.profile import load_profile
from anklebot_hil.identification import frf as F
from anklebot_hil.identification.foot_iv import capture_impulses, fit_foot
from anklebot_hil.loop.command_sources import RandomTorque
from firmware_sim.plant import Plant, true_parameters

FS = 2000.0
T = 1.0 / FS
QUANTUM = 2.0 * np.pi / 65536  # encoder counts per turn of the default profile
KV = 5.0


def _quantise(theta: np.ndarray) -> np.ndarray:
    return np.round(theta / QUANTUM) * QUANTUM


def _linear_closed_loop(u, i_r, b_r, i_h, b_h, k_h, effort):  # noqa: ANN001, ANN202
    """Exact ZOH steps of ``(I_r + I_h) th'' + (B_r + B_h) th' + K_h th = tau_m + tau_a``; the command
    ``tau_m = u - K_v th`` uses the angle of the period before; ``tau_int`` = the robot side at the
    period's end (left limit: this period's command)."""
    i_t, b_t = i_r + i_h, b_r + b_h
    a = np.array([[0.0, 1.0], [-k_h / i_t, -b_t / i_t]])
    b = np.array([[0.0], [1.0 / i_t]])
    m = linalg.expm(np.block([[a, b], [np.zeros((1, 3))]]) * T)
    ad, bd = m[:2, :2], m[:2, 2]
    x = np.zeros(2)
    n = len(u)
    theta, tau_int = np.zeros(n), np.zeros(n)
    meas = 0.0
    for k in range(n):
        tau_m = u[k] - KV * meas
        f = tau_m + effort[k]
        x = ad @ x + bd * f
        acc = (f - b_t * x[1] - k_h * x[0]) / i_t
        theta[k] = x[0]
        tau_int[k] = i_r * acc + b_r * x[1] - tau_m
        meas = _quantise(np.array([x[0]]))[0]
    return theta, tau_int


@pytest.mark.parametrize(
    ("i_h", "b_h", "k_h"),
    [(0.017, 0.53, 19.5), (0.0177, 3.05, 94.9)],  # a relaxed foot; a stiff, damped (resistive) one
)
def test_foot_fit_recovers_a_linear_foot_within_1_percent(i_h: float, b_h: float, k_h: float):
    u = F.random_perturbation(40.0, FS, 7.7, 100.0, seed=11)
    rng = np.random.default_rng(5)
    theta, tau_int = _linear_closed_loop(u, 0.012, 0.1, i_h, b_h, k_h, np.zeros_like(u))
    lc = tau_int + rng.normal(0.0, 0.02, len(u))  # load-cell noise, N m
    fit = fit_foot(u, _quantise(theta), -lc, FS, robot=(0.012, 0.1))
    assert fit.inertia == pytest.approx(i_h, rel=0.01)
    assert fit.damping == pytest.approx(b_h, rel=0.01)
    assert fit.stiffness == pytest.approx(k_h, rel=0.01)
    assert fit.ci95["stiffness"] < 0.02 * k_h
    # without the robot side's (I_r, c_v) the held-command bias stays: -T B_tot / (2 I_tot) on I_h
    raw = fit_foot(u, _quantise(theta), -lc, FS, n_split=0)
    expected = -0.5 / FS * (b_h + 0.1) / (i_h + 0.012)
    assert raw.inertia / i_h - 1 == pytest.approx(expected, abs=0.005)


def test_foot_fit_sees_through_the_patients_effort_torque():
    """The effort torque moves the joint (correlated with the regressors, not with the perturbation):
    the instruments keep the fit within its noise; a plain least squares fit is pulled off."""
    u = F.random_perturbation(40.0, FS, 7.7, 100.0, seed=12)
    sos = signal.butter(1, 4.0, fs=FS, output="sos")
    effort = signal.sosfilt(sos, np.random.default_rng(6).standard_normal(len(u)))
    effort *= 0.3 / effort.std()  # N m rms, twice the emulator's passive effort noise
    i_h, b_h, k_h = 0.017, 0.53, 19.5
    theta, tau_int = _linear_closed_loop(u, 0.011, 0.1, i_h, b_h, k_h, effort)
    fit = fit_foot(u, _quantise(theta), -tau_int, FS, robot=(0.011, 0.1))
    for got, want, key in (
        (fit.inertia, i_h, "inertia"),
        (fit.damping, b_h, "damping"),
        (fit.stiffness, k_h, "stiffness"),
    ):
        assert got == pytest.approx(want, rel=0.05)
        assert abs(got - want) < fit.ci95[key] + 0.01 * want


def _karnopp_run(seconds: float):  # noqa: ANN202
    """The emulator's plant alone (friction on, gravity off), RandomTorque with Coulomb compensation."""
    prof = load_profile()
    p = true_parameters(prof, 1, seed=0, identification_error=0.0)
    plant = Plant(p, prof.emulator.substeps, gravity=False)
    u = F.random_perturbation(seconds, FS, 7.7, 100.0, seed=21, rate_limit_nm_per_s=5000.0)
    src = RandomTorque(u, FS, p.coulomb_friction)
    n = len(u)
    theta, tau_int = np.zeros(n), np.zeros(n)
    meas = 0.0
    for k in range(n):
        tau, _ = src.command(k * T, meas, 0.0, -KV * meas, 0.0)
        s = plant.step(tau, 0.0, T)
        theta[k], tau_int[k] = s.theta, s.tau_int
        meas = _quantise(np.array([s.theta]))[0]
    b_h, k_h = p.impedance[Mode.PASSIVE]
    return (
        u,
        _quantise(theta),
        tau_int,
        (p.foot_inertia, b_h, k_h),
        (p.robot_inertia, p.robot_damping + p.viscous_friction),
    )


def test_stick_captures_are_modelled_and_matter():
    u, theta, tau_int, (i_h, b_h, k_h), robot = _karnopp_run(30.0)
    assert np.count_nonzero(capture_impulses(theta, FS)) > 20 * 30  # the joint sticks often
    fit = fit_foot(u, theta, -tau_int, FS, robot=robot)
    assert fit.inertia == pytest.approx(i_h, rel=0.04)
    assert fit.damping == pytest.approx(b_h, rel=0.04)
    assert fit.stiffness == pytest.approx(k_h, rel=0.04)
    assert fit.gamma < 0.0  # impulses oppose the motion
    naive = fit_foot(u, theta, -tau_int, FS, impulses=False)
    assert naive.inertia < 0.93 * i_h  # the missed stopping impulses read as less inertia ...
    assert naive.damping > 1.02 * b_h  # ... and more damping
    assert abs(naive.inertia - i_h) > 2.5 * abs(fit.inertia - i_h)


def test_foot_fit_refuses_a_record_without_motion():
    u = F.random_perturbation(10.0, FS, 1.0, 100.0, seed=1)
    with pytest.raises(F.FitFailed, match="did not move"):
        fit_foot(u, np.zeros_like(u), -u, FS)
    with pytest.raises(F.FitFailed, match="too short"):
        fit_foot(u[:2000], np.arange(2000) * 1e-4, -u[:2000], FS)
