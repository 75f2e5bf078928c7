"""Simulated patient: delay line, effort noise, and the three modes differing as paper Sec. 2.2 says."""

from __future__ import annotations

import math
import statistics

import numpy as np
import pytest

from anklebot_hil.core.controller import ImpedanceController
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.trajectory import SINE, Trajectory
from anklebot_hil.device.profile import load_profile
from firmware_sim.patient import Patient, PatientParams
from firmware_sim.plant import Plant, true_parameters

DT = 5e-4
PROFILE = load_profile()
PARAMS = true_parameters(PROFILE, 1, seed=11)


def test_delay_line_delays_intent_and_mode_exactly() -> None:
    pp = PatientParams(delay_s=0.12, effort_noise_nm=0.0)
    pat = Patient(pp, PARAMS, DT, rng=0)
    n = pat.delay_samples
    assert n == 240
    out = [pat.update(0.1, 0.0, 0.0, Mode.RESISTIVE) for _ in range(n + 3)]
    assert all(x == 0.0 for x in out[:n]) and pat.mode == Mode.RESISTIVE
    k_r = pp.resist_stiffness_fraction * PARAMS.impedance[Mode.RESISTIVE][1]
    assert out[n] == pytest.approx(-k_r * 0.1)
    # the foot impedance starts blending to the resistive one only after the delay
    pat2 = Patient(pp, PARAMS, DT, rng=0)
    for _ in range(n):
        pat2.update(0.0, 0.0, 0.0, Mode.RESISTIVE)
    assert pat2.stiffness == PARAMS.impedance[Mode.PASSIVE][1]
    for _ in range(round(1.0 / DT)):
        pat2.update(0.0, 0.0, 0.0, Mode.RESISTIVE)
    assert pat2.stiffness == pytest.approx(PARAMS.impedance[Mode.RESISTIVE][1], rel=1e-2)


def test_effort_noise_std_lowpass_and_seeded() -> None:
    pp = PatientParams.from_profile(PROFILE)
    a = Patient(pp, PARAMS, DT, rng=5)
    x = np.array([a.update(0.0, 0.0, 0.0, Mode.PASSIVE) for _ in range(200_000)])
    assert x.std() == pytest.approx(PROFILE.emulator.effort_noise_nm, rel=0.15)
    assert np.corrcoef(x[:-40], x[40:])[0, 1] == pytest.approx(math.exp(-2 * math.pi * 4.0 * 0.02), abs=0.05)
    b = Patient(pp, PARAMS, DT, rng=5)
    c = Patient(pp, PARAMS, DT, rng=6)
    ys = [b.update(0.0, 0.0, 0.0, Mode.PASSIVE) for _ in range(1000)]
    zs = [c.update(0.0, 0.0, 0.0, Mode.PASSIVE) for _ in range(1000)]
    assert ys == x[:1000].tolist() and ys != zs


def _session(mode: Mode, kv: float, bv: float, seconds: float = 10.0) -> dict[str, float]:
    """Robot (Eq. 1 + feed-forward) tracking the Table 1 sine with the patient in ``mode``."""
    plant = Plant(PARAMS, PROFILE.emulator.substeps)
    pat = Patient(PatientParams.from_profile(PROFILE), PARAMS, DT, rng=2, mode=mode)
    ctl = ImpedanceController(PROFILE)
    traj = Trajectory(SINE)
    s = plant.state
    err, ta, th, ref, ti = [], [], [], [], []
    for k in range(round(seconds / DT)):
        r, dr = traj(k * DT)
        tau, _ = ctl.torque(r, dr, s.theta, s.dtheta, kv, bv)
        tau_a = pat.update(s.theta, s.dtheta, r, mode)
        plant.foot_damping, plant.foot_stiffness = pat.damping, pat.stiffness
        s = plant.step(tau, tau_a, DT)
        if k * DT > 4.0:
            err.append(r - s.theta)
            ta.append(pat.intent)
            th.append(s.theta)
            ref.append(r)
            ti.append(abs(s.tau_int))
    return {
        "rms_err": math.sqrt(statistics.fmean(e * e for e in err)),
        "amp": max(abs(x) for x in th),
        "corr_tau_a_theta": float(np.corrcoef(ta, th)[0, 1]) if any(ta) else 0.0,
        "corr_tau_a_ref": float(np.corrcoef(ta, ref)[0, 1]) if any(ta) else 0.0,
        "mean_abs_tau_int": statistics.fmean(ti),
        "rms_tau_a": math.sqrt(statistics.fmean(x * x for x in ta)),
    }


def test_three_modes_differ_as_the_paper_describes() -> None:
    passive = _session(Mode.PASSIVE, 30.0, 5.0)
    resistive = _session(Mode.RESISTIVE, 30.0, 5.0)
    coop_reduced = _session(Mode.COOPERATIVE, 15.0, 2.5)
    passive_reduced = _session(Mode.PASSIVE, 15.0, 2.5)
    # passive: relaxed, (almost) no intended torque
    assert passive["rms_tau_a"] == 0.0
    # resistive: co-contraction + active resistance: tau_a pushes against the displacement,
    # the robot moves far less and the load cell sees more torque
    assert resistive["corr_tau_a_theta"] < -0.9
    assert resistive["amp"] < 0.5 * passive["amp"]
    assert resistive["mean_abs_tau_int"] > 1.3 * passive["mean_abs_tau_int"]
    # cooperative: follows the reference; with halved gains it tracks far better than a passive user
    assert coop_reduced["corr_tau_a_ref"] > 0.9
    assert coop_reduced["rms_err"] < 0.4 * passive_reduced["rms_err"]
    assert coop_reduced["rms_err"] < passive["rms_err"]
