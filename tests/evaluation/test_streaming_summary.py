"""The streamed end-of-session summary equals the batch reference (issue #16: no records held).

Real records of a 60 s lockstep session (experiment 1: passive, resistive, cooperative) fed in blocks
of 1, 7, 1000, 4096 rows and whole; synthetic sessions for a known shift, NaN estimates, short
segments, a repeated mode and no running rows.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from anklebot_hil.app.session import run_emulated
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.record import COL, n_fields
from anklebot_hil.device.profile import load_profile
from anklebot_hil.evaluation.metrics import xcorr_lag
from anklebot_hil.evaluation.streaming_summary import StreamingSummary, SummaryFigures
from anklebot_hil.evaluation.summary import estimators, figures_from_records

TS = 1.0 / 2000.0
EST_COLS = list(estimators())


def _close(a: float, b: float, rel: float = 1e-9) -> bool:
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return a == pytest.approx(b, rel=rel, abs=1e-300)


def assert_same_figures(s: SummaryFigures, b: SummaryFigures) -> None:
    """Tracking and NRMSE to 1e-9 relative, lag to the sample, same rows/keys/order, same counters."""
    assert s.cycles == b.cycles
    assert s.flags_seen == b.flags_seen
    assert list(s.tracking_rms_rad) == list(b.tracking_rms_rad)
    for mode, fig in b.tracking_rms_rad.items():
        got = s.tracking_rms_rad[mode]
        assert list(got) == list(fig)
        for k, v in fig.items():
            assert _close(got[k], v), (mode, k, got[k], v)
    assert len(s.estimators) == len(b.estimators)
    for got, ref in zip(s.estimators, b.estimators, strict=True):
        assert list(got) == list(ref)
        assert [got[k] for k in ("mode", "estimator", "model", "reference")] == [
            ref[k] for k in ("mode", "estimator", "model", "reference")
        ]
        assert _close(got["nrmse"], ref["nrmse"]), (got, ref)
        same_lag = got["lag_s"] == ref["lag_s"] or (math.isnan(got["lag_s"]) and math.isnan(ref["lag_s"]))
        assert same_lag, (got, ref)


def stream(records: np.ndarray, block: int, ts: float = TS, drop_s: float = 2.0) -> SummaryFigures:
    s = StreamingSummary(ts, drop_s)
    for i in range(0, len(records), max(block, 1)):
        s.feed(records[i : i + block])
    return s.result()


@pytest.fixture(scope="module")
def session():
    """One 60 s lockstep session, records kept; its summary was computed by the streaming path."""
    return run_emulated(load_profile(), experiment=1, duration_s=60.0, seed=1)


@pytest.mark.parametrize("block", [1, 7, 1000, 4096, 0])
def test_real_session_any_block_size_equals_batch(session, block):
    rec = session.records
    batch = figures_from_records(rec, TS)
    got = stream(rec, block or len(rec))
    assert_same_figures(got, batch)
    assert len(batch.estimators) == 3 * len(estimators())  # three modes x every estimator, references finite
    assert set(batch.tracking_rms_rad) == {"passive", "resistive", "cooperative"}


def test_session_summary_streamed_equals_the_batch_summary(session):
    """What demo / run --json print (streamed, no records) equals the summary computed from all records."""
    s = session.summary
    batch = figures_from_records(session.records, TS)
    # the summary holds flag names, not the bitmask: compared below
    streamed = SummaryFigures(
        s["cycles"], 0, s["tracking_rms_rad"], s["estimators"], s["transient_dropped_s"]
    )
    assert_same_figures(streamed, _no_flags(batch))
    daemon = session.extras["daemon"]
    assert s["safety"]["flags_seen"] == daemon.supervisor.flag_names(batch.flags_seen)
    assert s["cycles"] == len(session.records) == 120_000


def _no_flags(f: SummaryFigures) -> SummaryFigures:
    return SummaryFigures(f.cycles, 0, f.tracking_rms_rad, f.estimators, f.drop_s)


def test_demo_holds_no_records_and_prints_the_batch_figures(tmp_path):
    """``demo`` (keep_records=False) gives the figures the batch functions give on the same session."""
    from anklebot_hil.app.demo import run_demo

    prof = load_profile()
    demo = run_demo(prof, experiment=2, duration_s=12.0, seed=4, output=tmp_path, log=False, quiet=True)
    kept = run_emulated(prof, experiment=2, duration_s=12.0, seed=4)  # same seed, lockstep: same records
    batch = figures_from_records(kept.records, TS)
    got = SummaryFigures(demo["cycles"], 0, demo["tracking_rms_rad"], demo["estimators"])
    assert_same_figures(got, _no_flags(batch))
    assert len(batch.estimators) == len(estimators())
    nolog = run_emulated(prof, experiment=2, duration_s=1.0, seed=4, keep_records=False)
    assert nolog.records.shape == (0, n_fields())
    assert nolog.summary["cycles"] == 2000


# ---- synthetic sessions ------------------------------------------------------------------------


def synthetic(segments: list[tuple[int, float, bool]], seed: int = 0) -> np.ndarray:
    """Records for (mode, seconds, running) segments: a two-tone reference, estimates = reference."""
    n = int(round(sum(s for _, s, _ in segments) / TS))
    rec = np.zeros((n, n_fields()))
    t = np.arange(n) * TS
    rec[:, COL["t_s"]] = t
    rec[:, COL["cycle"]] = np.arange(n)
    i = 0
    for mode, secs, running in segments:
        k = int(round(secs / TS))
        rec[i : i + k, COL["mode"]] = mode
        rec[i : i + k, COL["kv_nm_per_rad"]] = 30.0 if running else 0.0
        i += k
    rng = np.random.default_rng(seed)
    ref = 2.0 + np.sin(2 * np.pi * 0.7 * t) + 0.4 * np.sin(2 * np.pi * 2.3 * t + 1.0)
    rec[:, COL["theta_ref_rad"]] = 0.2 * np.sin(2 * np.pi * 0.5 * t)
    rec[:, COL["theta_rad"]] = 0.18 * np.sin(2 * np.pi * 0.5 * t - 0.2) + 0.003 * rng.standard_normal(n)
    rec[:, COL["tau_lc_nm"]] = ref
    rec[:, COL["true_tau_a_nm"]] = -ref
    for c in EST_COLS:
        rec[:, COL[c]] = rec[:, COL[estimators()[c][2]]] + 0.05 * rng.standard_normal(n)
    rec[:, COL["flags"]] = 0
    rec[n // 3, COL["flags"]] = 4
    rec[n // 2, COL["flags"]] = 1
    return rec


def shift(x: np.ndarray, d: int) -> np.ndarray:
    """est(n) = x(n - d): delayed by d samples (edge values repeated)."""
    out = np.roll(x, d)
    if d > 0:
        out[:d] = x[0]
    elif d < 0:
        out[d:] = x[-1]
    return out


@pytest.mark.parametrize("d", [37, -120, 0])
def test_pure_shift_gives_lag_d_samples(d):
    rec = synthetic([(0, 12.0, True)])
    col = "est_kf_int_nm"
    rec[:, COL[col]] = shift(rec[:, COL["tau_lc_nm"]], d)
    got = stream(rec, 1000)
    row = next(r for r in got.estimators if r["estimator"] == "KF" and r["model"] == "interaction")
    assert row["lag_s"] == d * TS
    assert_same_figures(got, figures_from_records(rec, TS))


def test_nan_estimates_and_a_nan_reference():
    rec = synthetic([(0, 8.0, True), (1, 9.0, True)], seed=2)
    rng = np.random.default_rng(5)
    rec[rng.random(len(rec)) < 0.05, COL["est_gmo_int_nm"]] = np.nan  # 5 % NaN estimates
    rec[4000:4100, COL["est_kf_act_nm"]] = np.inf
    rec[16_000 + 4000 + 10, COL["true_tau_a_nm"]] = np.nan  # a kept sample of the resistive segment
    rec[16_000 + 10, COL["tau_lc_nm"]] = np.nan  # in its dropped first 2 s: no effect
    got = stream(rec, 7)
    batch = figures_from_records(rec, TS)
    assert_same_figures(got, batch)
    n_act = sum(model == "active" for _, model, _ in estimators().values())
    assert len(batch.estimators) == 2 * len(estimators()) - n_act  # segment 2's active-torque rows skipped
    assert all(math.isfinite(r["nrmse"]) and math.isfinite(r["lag_s"]) for r in batch.estimators)


def test_segment_shorter_than_two_max_lags():
    """1.5 s kept (3000 samples < 2 L = 8000): the lag search is limited to n // 2 = 1500 samples."""
    rec = synthetic([(2, 3.5, True)])
    rec[:, COL["est_kfm_int_nm"]] = shift(rec[:, COL["tau_lc_nm"]], 25)
    got = stream(rec, 4096)
    assert_same_figures(got, figures_from_records(rec, TS))
    row = next(r for r in got.estimators if r["estimator"] == "KF-M" and r["model"] == "interaction")
    assert row["lag_s"] == 25 * TS
    # a true delay beyond n // 2 = 1500 samples is not searched (xcorr_lag's rule): the best lag
    # within +-1500 samples is reported, the same in both
    rec[:, COL["est_kfm_int_nm"]] = shift(rec[:, COL["tau_lc_nm"]], 1700)
    got = stream(rec, 1)
    batch = figures_from_records(rec, TS)
    assert_same_figures(got, batch)
    row = next(r for r in got.estimators if r["estimator"] == "KF-M" and r["model"] == "interaction")
    assert abs(row["lag_s"]) <= 1500 * TS
    kept = rec[4000:]
    assert row["lag_s"] == xcorr_lag(kept[:, COL["tau_lc_nm"]], kept[:, COL["est_kfm_int_nm"]], TS)


def test_repeated_mode_later_segment_overwrites_and_short_segments():
    rec = synthetic([(0, 5.0, True), (1, 5.0, True), (0, 6.0, True), (2, 2.002, True), (1, 1.0, False)])
    got = stream(rec, 1000)
    batch = figures_from_records(rec, TS)
    assert_same_figures(got, batch)
    assert list(got.tracking_rms_rad) == ["passive", "resistive", "cooperative"]  # 4 rows kept: tracked
    first_rows = got.estimators[:: len(estimators())]
    assert [r["mode"] for r in first_rows] == ["passive", "resistive", "passive"]  # < 10 rows: none
    first_passive = stream(rec[: int(5.0 / TS)], 1000).tracking_rms_rad["passive"]
    assert got.tracking_rms_rad["passive"] != first_passive  # the later passive segment's figures
    assert got.flags_seen == 5


def test_no_running_rows_gives_empty_results():
    rec = synthetic([(0, 3.0, False)])
    got = stream(rec, 1000)
    assert got == SummaryFigures(len(rec), 5, {}, [], 2.0)
    assert_same_figures(got, figures_from_records(rec, TS))
    assert StreamingSummary(TS).result() == SummaryFigures(0, 0, {}, [], 2.0)


def test_memory_does_not_grow_with_the_segment():
    """The state is the same size after 20 s and after 200 s of one segment (O(lags x estimators))."""
    s = StreamingSummary(TS)
    rec = synthetic([(Mode.PASSIVE, 20.0, True)])

    def state_bytes() -> int:
        seg = s._seg
        assert seg is not None
        arrays = [s._stage, s._tail, seg.lag_sums, seg.sse, seg.ymin, seg.ymax, seg.n_ok, seg.m2, seg.mean]
        return sum(a.nbytes for a in arrays)

    s.feed(rec)
    small = state_bytes()
    for k in range(1, 10):
        more = rec.copy()
        more[:, COL["t_s"]] += 20.0 * k
        s.feed(more)
    assert state_bytes() == small
    assert s.result().tracking_rms_rad["passive"]["ref_rms_rad"] == pytest.approx(
        0.2 / math.sqrt(2), rel=1e-3
    )
