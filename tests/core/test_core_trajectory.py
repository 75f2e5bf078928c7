import math

import pytest

from anklebot_hil.core.experiments import EXPERIMENTS, get_experiment
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.trajectory import GAIT, SINE, Trajectory


def test_sine_matches_eq2_after_ramp():
    tr = Trajectory(SINE, ramp_s=2.0)
    for t in (2.0, 3.3, 10.1, 59.9):
        th, dth = tr(t)
        assert th == pytest.approx(0.1745 * math.sin(2 * math.pi * 0.25 * t), abs=1e-12)
        assert dth == pytest.approx(0.1745 * 2 * math.pi * 0.25 * math.cos(2 * math.pi * 0.25 * t), abs=1e-12)


def test_ramp_starts_from_rest_without_step():
    tr = Trajectory(GAIT, ramp_s=2.0)
    assert tr(0.0) == (0.0, 0.0)
    # the unramped gait starts at ~0.105 rad: the ramp removes that step
    raw = sum(c.amplitude_rad * math.sin(c.phase_rad) for c in GAIT)
    assert raw == pytest.approx(0.1052, abs=1e-3)
    th, dth = tr(1e-3)
    assert abs(th) < 1e-5 and abs(dth) < 0.02
    # rate is continuous: finite differences stay bounded across the ramp end
    prev = tr(0.0)[0]
    for k in range(1, 6000):
        cur = tr(k * 5e-4)[0]
        assert abs(cur - prev) < 5e-4
        prev = cur


def test_derivative_consistent_with_finite_difference():
    tr = Trajectory(GAIT, ramp_s=2.0)
    h = 1e-6
    for t in (0.5, 1.7, 2.5, 7.0):
        fd = (tr(t + h)[0] - tr(t - h)[0]) / (2 * h)
        assert tr(t)[1] == pytest.approx(fd, rel=1e-5, abs=1e-7)


def test_gait_keeps_table1_frequencies_as_data():
    tr = Trajectory(GAIT)
    assert tr.omegas[0] == pytest.approx(2 * math.pi * 0.000027)
    assert tr.omegas[1:] == pytest.approx((2 * math.pi * 0.25, 2 * math.pi * 0.5001))


def test_experiment_protocols():
    e1 = EXPERIMENTS[1]
    assert e1.duration_s == 60
    assert [s.mode for s in e1.segments] == [Mode.PASSIVE, Mode.RESISTIVE, Mode.COOPERATIVE]
    assert e1.segment_at(19.999).mode == Mode.PASSIVE
    assert e1.segment_at(20.0).mode == Mode.RESISTIVE
    coop = e1.segment_at(45.0)
    assert (coop.kv_nm_per_rad, coop.bv_nms_per_rad) == (15.0, 2.5)
    assert EXPERIMENTS[2].segments[0].kv_nm_per_rad == 60.0
    assert EXPERIMENTS[3].segments[0].mode == Mode.RESISTIVE
    assert EXPERIMENTS[2].duration_s == EXPERIMENTS[3].duration_s == 30.0
    short = get_experiment(1, 6.0)
    assert [s.start_s for s in short.segments] == [0.0, 2.0, 4.0]
    with pytest.raises(ValueError, match="unknown experiment"):
        get_experiment(4)
