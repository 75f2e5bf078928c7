"""Encoder sample spacing for the velocity filter: never zero (was a ZeroDivisionError in the realtime
demo when a backlog of exactly 256 encoder frames, a full turn of the uint8 seq, drained in one cycle)."""

from __future__ import annotations

import math

import can

from anklebot_hil.core.controller import VelocityFilter, butter2_lowpass
from anklebot_hil.device.profile import load_profile
from anklebot_hil.device.protocol import Protocol, rad_to_counts
from anklebot_hil.loop.daemon import Daemon


def test_filter_holds_its_output_on_a_zero_period_sample():
    f = VelocityFilter(1 / 2000, 50.0)
    ramp = [0.001 * k for k in range(200)]  # 2 rad/s
    for th in ramp:
        v = f.update(th, 1)
    assert abs(v - 2.0) < 0.05
    assert f.value == v
    assert f.update(ramp[-1], 0) == v  # repeat: no division by zero, output held
    assert abs(f.update(ramp[-1] + 0.002, 2) - 2.0) < 0.05  # a 2-period gap is bridged, no spike


def test_daemon_survives_a_full_seq_turn_backlog_and_reads_256_periods():
    profile = load_profile()
    proto = Protocol()
    ch = "velperiods-test"
    tx = can.Bus(interface="virtual", channel=ch)
    rx = can.Bus(interface="virtual", channel=ch)
    try:
        d = Daemon(profile, rx, rate_hz=2000.0, protocol=proto, autostart=False)
        zero = profile.encoder.zero_offset_counts
        rate = 1.0  # rad/s true velocity, sampled at the firmware's 2 kHz

        def send(k: int) -> None:
            counts = rad_to_counts(rate * k / 2000.0) + zero
            tx.send(proto.encode("ENCODER", angle_counts=counts, seq=k & 0xFF))

        for k in range(40):  # steady state: one sample per cycle
            send(k)
            d.cycle(k / 2000.0)
        assert abs(d.dtheta - rate) < 0.05
        for k in range(40, 40 + 256):  # daemon stalled 256 ticks: the backlog drains in one cycle
            send(k)
        d.cycle(295 / 2000.0)
        assert d._slots["encoder"].periods == 256
        assert math.isfinite(d.dtheta) and abs(d.dtheta - rate) < 0.1
    finally:
        tx.shutdown()
        rx.shutdown()


def test_butterworth_design_is_scipys_bit_for_bit_and_minus_3_db_at_the_cutoff():
    """The loop designs its velocity low-pass without importing scipy.signal (start-up cost); the
    coefficients must be exactly scipy's, and the filter must be the 50 Hz Butterworth it claims."""
    import numpy as np
    import scipy.signal

    for wn in np.random.default_rng(3).uniform(1e-4, 0.99, 2000).tolist() + [0.05, 0.1, 0.5]:
        b, a = scipy.signal.butter(2, wn)
        bb, aa = butter2_lowpass(wn)
        assert np.array_equal(b, bb) and np.array_equal(a, aa), wn
    (b0, b1, b2), (_, a1, a2) = butter2_lowpass(50.0 / 1000.0)  # 50 Hz at 2 kHz
    z = np.exp(1j * 2 * math.pi * 50.0 / 2000.0)
    gain = abs((b0 + b1 / z + b2 / z**2) / (1 + a1 / z + a2 / z**2))
    assert abs(gain - 2**-0.5) < 1e-12
    assert abs(b0 + b1 + b2 - (1 + a1 + a2)) < 1e-15  # unit DC gain
