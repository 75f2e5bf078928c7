"""Emulator sensors: encoder quantisation, current/torque-gain error and noise, load cell tare/saturation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from anklebot_hil.device.profile import Profile, load_profile
from anklebot_hil.device.protocol import counts_to_rad
from firmware_sim.sensors import Sensors

PROFILE = load_profile()
Q = 2.0 * math.pi / 65536


def _profile(**emulator_sensors: float) -> Profile:
    data = PROFILE.model_dump()
    data["emulator"]["sensors"].update(emulator_sensors)
    data["encoder"]["zero_offset_counts"] = 100
    return Profile.model_validate(data)


def test_encoder_quantises_to_counts_and_wraps() -> None:
    s = Sensors(PROFILE, rng=0)
    assert s.encoder_counts(0.0) == 0
    assert s.encoder_counts(Q * 1234) == 1234
    assert s.encoder_counts(-Q * 77) == -77
    for th in np.linspace(-0.75, 0.55, 1001):
        assert abs(counts_to_rad(s.encoder_counts(float(th))) - th) <= Q / 2 + 1e-15
    assert s.encoder_counts(Q * 0.4999) == 0 and s.encoder_counts(Q * 0.5001) == 1
    assert s.encoder_counts(math.pi + 10 * Q) == -32768 + 10  # one revolution, signed int16
    off = Sensors(_profile(), rng=0)
    assert off.encoder_counts(Q * 5) == 105
    assert off.counts_to_theta(105) == pytest.approx(Q * 5)


def test_motor_current_gain_error_and_noise() -> None:
    gains = [Sensors(PROFILE, rng=i).torque_gain for i in range(200)]
    assert all(0.97 <= g <= 1.03 for g in gains) and max(gains) - min(gains) > 0.04
    s = Sensors(PROFILE, rng=1)
    assert s.applied_torque(5.0) == pytest.approx(5.0 * s.torque_gain)
    i = np.array([s.motor_current(4.0) for _ in range(50_000)])
    kn = PROFILE.actuator.joint_nm_per_a
    assert i.mean() == pytest.approx(4.0 / kn, abs=2e-4)
    assert i.std() * kn == pytest.approx(0.03, rel=0.05)  # 0.03 N m equivalent
    quiet = Sensors(PROFILE, rng=1, noise=False)
    assert quiet.motor_current(3.0) == 3.0 / kn


def test_load_cell_scale_tare_noise_and_saturation() -> None:
    s = Sensors(PROFILE, rng=2)
    f = np.array([s.load_cell(1.5)[0] for _ in range(50_000)])
    assert f.mean() == pytest.approx(1.5 / 0.15 + 0.4, abs=0.005)  # tau / lever + tare
    assert f.std() == pytest.approx(0.15, rel=0.05)
    assert s.load_cell(7.0) == (pytest.approx(7.0 / 0.15 + 0.4, abs=1.0), False)
    assert s.load_cell(7.6) == (50.0, True)
    assert s.load_cell(-9.0) == (-50.0, True)
    quiet = Sensors(_profile(load_cell_tare_n=0.0), rng=2, noise=False)
    assert quiet.load_cell(-3.0) == (pytest.approx(-20.0), False)


def test_sensors_are_seeded() -> None:
    a, b, c = Sensors(PROFILE, rng=9), Sensors(PROFILE, rng=9), Sensors(PROFILE, rng=10)
    xa = [a.motor_current(1.0) + a.load_cell(1.0)[0] for _ in range(100)]
    xb = [b.motor_current(1.0) + b.load_cell(1.0)[0] for _ in range(100)]
    xc = [c.motor_current(1.0) + c.load_cell(1.0)[0] for _ in range(100)]
    assert xa == xb and xa != xc
