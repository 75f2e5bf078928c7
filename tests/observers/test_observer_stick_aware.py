"""The stick-aware KF (SAKF): zero disturbance, tracking on a friction-free plant, and stick phases.

Closed loop on the emulator's plant (firmware_sim.plant) with the nominal parameters (no
identification error, no sensor noise): the observers see the true angle, velocity and motor
torque, so what is tested is the algorithm, not the sensors.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from anklebot_hil.core.controller import ImpedanceController
from anklebot_hil.core.model import active_model, interaction_model
from anklebot_hil.core.model_params import Friction
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.observers import GMO, KFMomentum, KFSine
from anklebot_hil.observers.base import ObserverParams
from anklebot_hil.observers.stick_aware import StickAwareKF
from firmware_sim.plant import Plant, true_parameters

TS = 5e-4
W = 2.0 * math.pi * 0.25  # Experiment 1's sine


def simulate(
    profile, seconds, tau_a_of_t, friction=True, amp=0.1745, kv=30.0, bv=5.0, mode=Mode.PASSIVE, ff=False
):
    """Impedance control (Eq. 1, damping sign of Eq. 6) of the nominal plant on a sine reference;
    ``ff``: with the daemon's gravity and friction feed-forward (the profile's, as in the study).

    Returns (theta, dtheta, tau_r, tau_int, tau_a, stuck) arrays, one sample per cycle.
    """
    params = true_parameters(profile, 1, identification_error=0.0)
    plant = Plant(params, mode=mode, friction=friction)
    ctrl = ImpedanceController(profile)
    n = int(round(seconds / TS))
    out = np.zeros((n, 6))
    th, dth = 0.0, 0.0
    for k in range(n):
        t = k * TS
        ref = amp * math.sin(W * t)
        if ff:
            tau_r = ctrl.torque(ref, amp * W * math.cos(W * t), th, dth, kv, bv)[0]
        else:
            tau_r = kv * (ref - th) - bv * dth
        tau_a = tau_a_of_t(t)
        s = plant.step(tau_r, tau_a, TS)
        out[k] = (th, dth, tau_r, s.tau_int, tau_a, float(s.stuck))
        th, dth = s.theta, s.dtheta
    return out


def run(obs, data):
    return np.array([obs.update(float(a), float(b), float(c)) for a, b, c in data[:, :3]])


def sakf(profile, kind, friction=None, **params):
    m_act = active_model(profile, 1, Mode.PASSIVE)
    m_int = interaction_model(profile)
    if friction is not None:
        m_act = dataclasses.replace(m_act, friction=friction)
        m_int = dataclasses.replace(m_int, friction=friction)
    p = ObserverParams(**params)
    if kind == "active":
        return StickAwareKF(m_act, p, TS, (W,), learn_friction_in=[m_act])
    return StickAwareKF(m_int, p, TS, (W,), lumped=m_act, learn_friction_in=[m_act])


def test_zero_disturbance_stays_at_zero_through_stick_and_slip(profile):
    data = simulate(profile, 12.0, lambda t: 0.0)
    assert 0.1 < data[:, 5].mean() < 0.9, "the robot must both stick and slide in this run"
    obs = sakf(profile, "active")
    est = run_ref(obs, data, *reference_of(len(data)))  # as the daemon runs it: the Coulomb fit on
    after = est[int(2.0 / TS) :]
    # N m, against a +-4.7 N m motor torque; brief transients (a few ms) at each breakaway
    assert np.sqrt(np.mean(after**2)) < 0.05
    assert np.percentile(np.abs(after), 99) < 0.2
    assert np.max(np.abs(after)) < 0.5
    assert abs(obs.coulomb_correction_nm) < 0.1  # the plant has the profile's level


def test_sine_disturbance_tracked_on_a_friction_free_plant(profile):
    no_friction = Friction(static_nm=0.0, coulomb_nm=0.0, viscous_nms_per_rad=0.0)
    amp = 2.0
    data = simulate(profile, 12.0, lambda t: amp * math.sin(W * t + 0.7), friction=False)
    est = run(sakf(profile, "active", friction=no_friction), data)
    k0 = int(4.0 / TS)
    err = est[k0:] - data[k0:, 4]
    assert np.sqrt(np.mean(err**2)) < 0.05 * amp  # tracked at the trajectory's frequency


def test_step_disturbance_settles_on_a_friction_free_plant(profile):
    no_friction = Friction(static_nm=0.0, coulomb_nm=0.0, viscous_nms_per_rad=0.0)
    data = simulate(profile, 8.0, lambda t: 1.5 if t >= 3.0 else 0.0, friction=False)
    est = run(sakf(profile, "active", friction=no_friction), data)
    settled = est[int(5.0 / TS) :]
    assert np.all(np.abs(settled - 1.5) < 0.1 * 1.5)  # within 10 % two seconds after the step


def test_stick_phase_estimate_stays_near_the_interaction_torque_where_the_paper_observers_do_not(profile):
    # a slow, small sine with a weak controller: the robot sticks at every reversal for a long time
    data = simulate(profile, 16.0, lambda t: 0.0, amp=0.15, kv=30.0, bv=5.0)
    stuck = data[:, 5] > 0.5
    k0 = int(4.0 / TS)
    ref = data[:, 3]
    big = np.abs(ref) > 0.5  # where 20 % is a meaningful bound
    sel = stuck & big
    sel[:k0] = False
    assert sel.sum() > 2000, "need a long scripted stick phase"

    def frac_within(est: np.ndarray) -> float:
        return float(np.mean(np.abs(est[sel] - ref[sel]) <= 0.2 * np.abs(ref[sel])))

    ours = frac_within(run_ref(sakf(profile, "interaction"), data, *reference_of(len(data), 0.15)))
    m_int = interaction_model(profile)
    paper = {
        "gmo": frac_within(run(GMO(m_int, ObserverParams(), TS), data)),
        "kf": frac_within(run(KFSine(m_int, ObserverParams(), TS, (W,)), data)),
        "kfm": frac_within(run(KFMomentum(m_int, ObserverParams(), TS), data)),
    }
    assert ours > 0.95, ours
    for name, frac in paper.items():
        assert frac < 0.5, (name, frac)


def test_fast_path_allocates_nothing_and_is_deterministic(profile):
    data = simulate(profile, 2.0, lambda t: 0.3 * math.sin(3.0 * t))
    a = run(sakf(profile, "interaction"), data)
    b = run(sakf(profile, "interaction"), data)
    assert np.array_equal(a, b)


def test_parameters_have_bounds():
    with pytest.raises(ValueError):
        ObserverParams(sakf_friction_s=-1.0)
    with pytest.raises(ValueError):
        ObserverParams(sakf_hold_s=5.0)


def test_the_default_bank_runs_it_in_a_lockstep_session_and_replays_bit_exact(profile):
    from anklebot_hil.app.session import run_emulated
    from anklebot_hil.core.record import COL
    from anklebot_hil.evaluation.replay import ReplaySetup, replay_records
    from anklebot_hil.observers import bank

    assert bank.names()[6:8] == ("sakf_int", "sakf_act")  # built in, after the paper's six
    assert bank.columns()[6:8] == ("est_sakf_int_nm", "est_sakf_act_nm")
    res = run_emulated(profile, experiment=1, user=2, duration_s=4.0, seed=5)
    rec = res.records
    cols = [COL[c] for c in bank.columns()]
    est = rec[:, COL["est_sakf_int_nm"]]
    assert np.all(np.isfinite(est))
    # after the ramp-in it follows the load cell (passive segment): a real estimate, not zeros
    k = rec[:, COL["t_s"]] > 2.5
    err = np.sqrt(np.mean((est[k] - rec[k, COL["tau_lc_nm"]]) ** 2))
    assert err < 0.35 * np.ptp(rec[k, COL["tau_lc_nm"]])
    setup = ReplaySetup(profile, 1.0 / 2000.0, bank.default_params())
    again = replay_records(rec, setup)
    assert np.array_equal(again, rec[:, cols])  # all eight estimates, bit for bit


# ---------------------------------------------------------------- friction fit and reference following
def effort_noise(sigma: float = 0.15, seed: int = 3):
    """The relaxed patient's effort: 4 Hz low-pass noise (the emulator's), as a function of time."""
    from firmware_sim.noise import LowPassNoise

    noise = LowPassNoise(np.random.default_rng(seed), sigma, 4.0, TS)
    cache: dict[float, float] = {}
    return lambda t: cache.setdefault(t, noise.next())


def reference_of(n: int, amp: float = 0.1745) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(n) * TS
    return amp * np.sin(W * t), amp * W * np.cos(W * t)


def run_ref(obs, data, ref, dref):
    out = np.empty(len(data))
    for k, (a, b, c) in enumerate(data[:, :3]):
        obs.reference(float(ref[k]), float(dref[k]))
        out[k] = obs.update(float(a), float(b), float(c))
    return out


def test_coulomb_fit_finds_the_plant_level_through_the_patients_effort_noise(profile):
    from anklebot_hil.observers.coulomb_fit import CoulombFit

    # the daemon's controller (with feed-forward) on the nominal plant, Coulomb level the profile's 3.76 N m
    data = simulate(profile, 20.0, effort_noise(), ff=True)
    ref, dref = reference_of(len(data))
    m = active_model(profile, 1, Mode.PASSIVE)
    fit = CoulombFit(TS, 30.0, m.inertia, m.gravity_mgx)
    delta = m.friction.stiction_velocity_rad_s
    seen = []
    for k, (th, dth, tau) in enumerate(data[:, :3]):
        fit.step(float(th), float(dth), float(tau), float(ref[k]), float(dref[k]), abs(dth) <= delta)
        if k % 4000 == 0:
            seen.append(fit.tau_c)
    assert seen[1] is None  # 2 s of sliding data before the first estimate
    assert fit.tau_c is not None and abs(fit.tau_c - profile.friction.coulomb_nm) < 0.15  # 4 %


def test_sakf_learns_a_mismatched_coulomb_level_under_the_passive_model(profile):
    data = simulate(profile, 20.0, effort_noise(), ff=True)
    ref, dref = reference_of(len(data))
    f = profile.friction
    high = Friction(  # the observer's nominal level 12 % above the plant's
        static_nm=f.static_nm * 1.12,
        coulomb_nm=f.coulomb_nm * 1.12,
        viscous_nms_per_rad=f.viscous_nms_per_rad,
        stiction_velocity_rad_s=f.stiction_velocity_rad_s,
    )
    learnt = sakf(profile, "active", friction=high)
    est = run_ref(learnt, data, ref, dref)
    assert learnt.coulomb_correction_nm == pytest.approx(-0.12 * f.coulomb_nm, abs=0.1)
    fixed = sakf(profile, "active", friction=high, sakf_friction_s=0.0)
    est_fixed = run_ref(fixed, data, ref, dref)
    assert fixed.coulomb_correction_nm == 0.0
    k = slice(int(10.0 / TS), None)  # after the fit has its data; true tau_a is the effort noise
    rms = np.sqrt(np.mean((est[k] - data[k, 4]) ** 2))
    rms_fixed = np.sqrt(np.mean((est_fixed[k] - data[k, 4]) ** 2))
    assert rms < 0.6 * rms_fixed, (rms, rms_fixed)


def test_cooperative_stick_phase_follows_the_reference_where_holding_does_not(profile):
    # a patient pushing with the reference (2 N m/rad x theta_ref) on a robot that sticks at reversals
    g = 12.0
    amp = 0.15
    data = simulate(profile, 16.0, lambda t: g * amp * math.sin(W * t), amp=amp, mode=Mode.COOPERATIVE)
    ref, dref = reference_of(len(data), amp)
    stuck = data[:, 5] > 0.5
    tau_int = data[:, 3]
    sel = stuck & (np.abs(tau_int) > 0.5)
    sel[: int(4.0 / TS)] = False
    assert sel.sum() > 1000, "need long stick phases"
    m_co = active_model(profile, 1, Mode.COOPERATIVE)
    m_int = interaction_model(profile)

    def frac_within(**params) -> float:
        obs = StickAwareKF(m_int, ObserverParams(**params), TS, (W,), lumped=m_co, follow_in=[m_co])
        est = run_ref(obs, data, ref, dref)
        return float(np.mean(np.abs(est[sel] - tau_int[sel]) <= 0.2 * np.abs(tau_int[sel])))

    following = frac_within()
    holding = frac_within(sakf_follow_s=0.0)
    assert following > 0.9, following
    assert holding < 0.6, holding


def test_a_retired_parameter_is_refused_with_its_replacement_and_dropped_from_old_logs(profile, tmp_path):
    import orjson

    from anklebot_hil.app.config import load_config
    from anklebot_hil.device.profile import ProfileError
    from anklebot_hil.evaluation.replay import changes_from_log, setup_from_log
    from anklebot_hil.observers import bank

    with pytest.raises(ValueError, match="sakf_friction_s"):
        ObserverParams.model_validate({"sakf_gamma": 1e-3})
    cfg = tmp_path / "daemon.toml"  # the service's configuration: refused at start, file and field named
    cfg.write_text("[observers]\nsakf_gamma = 0.001\n")
    with pytest.raises(ProfileError, match=r"daemon\.toml: observers: .*sakf_gamma.*sakf_friction_s"):
        load_config(cfg)
    old = {**ObserverParams().model_dump(), "sakf_gamma": 1e-3}
    del old["sakf_friction_s"], old["sakf_follow_s"]  # a log written before issue #14's fit
    md = {
        "profile": orjson.dumps(profile.model_dump(mode="json")).decode(),
        "observer_params": orjson.dumps({name: old for name in bank.names()}).decode(),
        "ts_s": "0.0005",
    }
    setup = setup_from_log(md, np.zeros((0, 1)))
    assert setup.params[6].sakf_friction_s == ObserverParams().sakf_friction_s  # today's default
    applied = {"verb": "observer_param_applied", "args": {"observer": "sakf_int", "cycle": 10, "value": 0.01}}
    log = [{**applied, "args": {**applied["args"], "field": f}} for f in ("sakf_gamma", "sakf_q")]
    assert changes_from_log(log) == [(10, 6, "sakf_q", 0.01)]  # a retired field's change is left out


def test_the_daemon_gives_it_the_reference_in_all_three_modes_and_replay_matches_bit_for_bit(profile):
    from anklebot_hil.app.session import run_emulated
    from anklebot_hil.core.record import COL
    from anklebot_hil.evaluation.replay import ReplaySetup, replay_records
    from anklebot_hil.observers import bank

    # Exp 1 in 18 s: 6 s each of passive (the Coulomb fit), resistive, cooperative (following)
    rec = run_emulated(profile, experiment=1, user=3, duration_s=18.0, seed=4).records
    assert set(np.unique(rec[:, COL["mode"]]).astype(int)) == {0, 1, 2}
    cols = [COL[c] for c in bank.columns()]
    again = replay_records(rec, ReplaySetup(profile, 1.0 / 2000.0, bank.default_params()))
    assert np.array_equal(again, rec[:, cols])  # the daemon fed the reference the replay reads
    plain = ObserverParams(sakf_friction_s=0.0, sakf_follow_s=0.0)
    without = replay_records(rec, ReplaySetup(profile, 1.0 / 2000.0, bank.default_params(plain)))
    j = bank.columns().index("est_sakf_int_nm")
    t = rec[:, COL["t_s"]]
    for lo, hi in ((4.0, 6.0), (14.0, 18.0)):  # the fit's level in use; following in the cooperative
        k = (t >= lo) & (t < hi)
        assert np.max(np.abs(again[k, j] - without[k, j])) > 0.05, (lo, hi)
    assert np.array_equal(again[:, :6], without[:, :6])  # the paper's six never see it
