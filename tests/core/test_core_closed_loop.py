"""Closed-loop checks of the daemon against the emulator in lockstep (simulated clock)."""

import math

import can
import numpy as np
import pytest

from anklebot_hil.app.session import Collector, run_emulated, run_lockstep, virtual_buses
from anklebot_hil.core.experiments import Experiment, Segment
from anklebot_hil.core.protocol_of_use import Controller, Mode
from anklebot_hil.core.record import COL
from anklebot_hil.core.trajectory import SineComponent
from anklebot_hil.device.profile import load_profile
from anklebot_hil.loop.daemon import Daemon
from firmware_sim.firmware import Firmware
from firmware_sim.patient import PatientParams


def _step_experiment(theta_ref: float, kv: float, bv: float, duration_s: float) -> Experiment:
    # a "sine" of zero frequency and phase pi/2 is a constant: with ramp_s = 0 it is a step at t = 0
    return Experiment(
        99,
        "step",
        (SineComponent(theta_ref, 0.0, math.pi / 2),),
        duration_s,
        (Segment(0.0, Mode.PASSIVE, kv, bv),),
    )


def test_step_settles_to_eq1_steady_state_against_stiffness():
    base = load_profile()
    prof = base.model_copy(
        update={"controller": Controller(friction_feedforward=False, gravity_feedforward=False)}
    )
    d_bus, f_bus, _, _, _ = virtual_buses()
    try:
        fw = Firmware(
            prof,
            1,
            f_bus,
            seed=1,
            identification_error=0.0,
            friction=False,
            gravity=False,
            patient_params=PatientParams.from_profile(prof, effort_noise_nm=0.0),
        )
        kv, bv, ref = 30.0, 5.0, 0.1
        exp = _step_experiment(ref, kv, bv, 3.0)
        daemon = Daemon(prof, d_bus, experiment=exp, user=1, ramp_s=0.0, sim_link=fw)
        col = Collector(daemon.ring)
        run_lockstep(daemon, fw, int(3.0 * 2000), lambda t: col.drain())
        rec = col.records()
    finally:
        d_bus.shutdown()
        f_bus.shutdown()
    k_h = prof.user(1).passive.stiffness_nm_per_rad
    expected = kv * ref / (kv + k_h)  # Eq. 1 at rest against the foot stiffness: K_v (ref - th) = K_h th
    final = rec[-1000:, COL["theta_rad"]]
    assert np.mean(final) == pytest.approx(expected, rel=0.01)
    assert np.mean(rec[-1000:, COL["true_theta_rad"]]) == pytest.approx(expected, rel=0.01)
    # torque at rest = K_v (ref - th), measured through the motor current (3 % gain error allowed)
    assert np.mean(rec[-1000:, COL["tau_r_nm"]]) == pytest.approx(kv * (ref - expected), rel=0.04)


def test_demo_lockstep_follows_reference_in_every_mode_without_gaps():
    res = run_emulated(load_profile(), experiment=1, user=1, duration_s=15.0, seed=3)
    s = res.summary
    assert s["cycles"] == 30000
    fr = s["frames"]
    assert fr["dropped"] == 0 and fr["malformed"] == 0 and sum(fr["seq_gaps"].values()) == 0
    track = s["tracking_rms_rad"]
    for mode in ("passive", "resistive", "cooperative"):
        assert track[mode]["correlation"] > 0.9, (mode, track[mode])
        assert track[mode]["amplitude_ratio"] > 0.2, (mode, track[mode])
    # relaxed and cooperating patients are moved close to the reference; a resisting one much less
    assert track["passive"]["relative_error"] < 0.6
    assert track["cooperative"]["relative_error"] < 0.6
    assert track["resistive"]["amplitude_ratio"] < track["passive"]["amplitude_ratio"]
    # sequence numbers in the record advance by exactly one per cycle
    seq = res.records[:, COL["seq_enc"]].astype(int)
    assert np.all((np.diff(seq) % 256) == 1)


def test_sim_channel_on_a_second_virtual_bus_carries_truth():
    res = run_emulated(load_profile(), experiment=2, user=2, duration_s=3.0, seed=5, sim_channel=True)
    rec = res.records
    assert np.all(np.isfinite(rec[10:, COL["true_tau_int_nm"]]))
    # truth and encoder agree to within quantisation + one sample
    err = np.abs(rec[10:, COL["true_theta_rad"]] - rec[10:, COL["theta_rad"]])
    assert np.max(err) < 2 * 2 * math.pi / 65536 + 1e-3
    assert res.summary["frames"]["malformed"] == 0


def test_virtual_bus_isolated_per_session():
    a = virtual_buses("x1")
    b = virtual_buses("x2")
    try:
        a[0].send(can.Message(arbitration_id=0x100, data=b"\\x00\\x00\\x00\\x00", is_extended_id=False))
        assert b[1].recv(0.05) is None
        assert a[1].recv(0.5) is not None
    finally:
        for bus in (*a[:4], *b[:4]):
            bus.shutdown()
