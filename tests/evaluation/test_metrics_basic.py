"""Metrics on known signals: NRMSE (Eq. 16), per-segment NRMSE, cross-correlation lag."""

from __future__ import annotations

import math

import numpy as np
import pytest

from anklebot_hil.evaluation.metrics import mode_segments, nrmse, segment_lag, segment_nrmse, xcorr_lag

DT = 5e-4


def test_nrmse_known_values():
    t = np.arange(0, 4.0, DT)
    ref = np.sin(2 * math.pi * 0.25 * t)  # range 2
    assert nrmse(ref, ref) == 0.0
    assert nrmse(ref, ref + 0.1) == pytest.approx(0.05, rel=1e-12)
    # est = 0: RMSE of a sine over whole periods is 1/sqrt(2)
    assert nrmse(ref, np.zeros_like(ref)) == pytest.approx(1 / math.sqrt(2) / 2, rel=1e-6)
    assert math.isnan(nrmse(np.ones(10), np.zeros(10)))  # flat reference
    with pytest.raises(ValueError):
        nrmse(ref, ref[:-1])


def test_nrmse_ignores_non_finite_pairs():
    ref = np.array([0.0, 1.0, 2.0, np.nan, 4.0])
    est = np.array([0.0, 1.0, 2.0, 3.0, np.inf])
    assert nrmse(ref, est) == 0.0  # only the first three pairs remain, all exact
    assert math.isnan(nrmse(np.full(4, np.nan), np.zeros(4)))


def test_segment_nrmse_per_mode_with_drop():
    """Three 20 s segments; each normalised by its own range; the first 2 s (a transient) dropped."""
    t = np.arange(0, 60.0, DT)
    modes = (t // 20).astype(int)
    amp = np.array([1.0, 2.0, 4.0])[modes]
    ref = amp * np.sin(2 * math.pi * 0.25 * t)
    err = np.array([0.1, 0.2, 0.8])[modes]
    est = ref + err
    est[(t % 20) < 2.0] += 100.0  # garbage in the dropped windows
    scores = segment_nrmse(t, ref, est, modes, drop_s=2.0)
    assert [s.mode for s in scores] == [0, 1, 2]
    for s, a, e in zip(scores, (1.0, 2.0, 4.0), (0.1, 0.2, 0.8), strict=True):
        assert s.value == pytest.approx(e / (2 * a), rel=1e-9)
        assert s.segment.t_start_s == pytest.approx(20 * s.mode + 2.0, abs=DT)
        assert s.segment.dropped_s == 2.0
    # without the drop the transient dominates
    assert segment_nrmse(t, ref, est, modes, drop_s=0.0)[0].value > 1.0


def test_mode_segments_repeated_and_short():
    t = np.arange(10) * 1.0
    modes = np.array([0, 0, 0, 1, 1, 0, 0, 0, 0, 2])
    segs = mode_segments(t, modes, drop_s=1.0)
    # the second 0-run is a separate segment; [1, 1] keeps 1 sample; the single 2 is dropped entirely
    assert [(s.mode, s.start, s.stop) for s in segs] == [(0, 1, 3), (1, 4, 5), (0, 6, 9)]
    assert mode_segments(np.array([]), np.array([])) == []


@pytest.mark.parametrize("shift_s", [0.3, -0.2, 1.0, 0.0])
def test_xcorr_lag_recovers_known_shift(shift_s):
    """est(t) = ref(t - shift): positive shift = estimate lags the reference."""
    rng = np.random.default_rng(1)
    t = np.arange(0, 30.0, DT)

    def ref_fn(x):
        return np.sin(2 * math.pi * 0.25 * x) + 0.5 * np.sin(2 * math.pi * 0.5001 * x + 2.56)

    est = 0.7 * ref_fn(t - shift_s) + 0.3  # gain and offset do not matter
    assert xcorr_lag(ref_fn(t), est, DT, max_lag_s=2.0) == pytest.approx(shift_s, abs=1e-9)  # exact
    # with noise (SNR ~ 20 dB on both) the peak moves by a few samples only
    noisy = xcorr_lag(ref_fn(t) + rng.normal(0, 0.05, t.size), est + rng.normal(0, 0.05, t.size), DT)
    assert noisy == pytest.approx(shift_s, abs=0.01)


def test_xcorr_lag_respects_max_lag_and_nan():
    t = np.arange(0, 20.0, DT)
    ref = np.sin(2 * math.pi * 0.1 * t) * np.exp(-(((t - 10) / 3) ** 2))
    est = np.sin(2 * math.pi * 0.1 * (t - 1.5)) * np.exp(-(((t - 11.5) / 3) ** 2))
    assert xcorr_lag(ref, est, DT, max_lag_s=2.0) == pytest.approx(1.5, abs=1e-9)
    assert abs(xcorr_lag(ref, est, DT, max_lag_s=1.0)) <= 1.0
    est_nan = est.copy()
    est_nan[::97] = np.nan
    assert xcorr_lag(ref, est_nan, DT) == pytest.approx(1.5, abs=1e-9)
    assert math.isnan(xcorr_lag(np.ones(100), np.arange(100.0), DT))


def test_segment_lag():
    t = np.arange(0, 40.0, DT)
    modes = (t // 20).astype(int)
    ref = np.sin(2 * math.pi * 0.25 * t)
    est = np.where(modes == 0, np.sin(2 * math.pi * 0.25 * (t - 0.2)), np.sin(2 * math.pi * 0.25 * (t - 0.9)))
    lags = segment_lag(t, ref, est, modes, drop_s=2.0, max_lag_s=1.5)
    assert [s.value for s in lags] == pytest.approx([0.2, 0.9], abs=1e-9)
