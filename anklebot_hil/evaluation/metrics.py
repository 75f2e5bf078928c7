"""Evaluation metrics (paper Section 3, Eq. 16; design notes "Evaluation").

* :func:`nrmse` - Eq. 16: ``RMSE(ref, est) / (max(ref) - min(ref))``.
* :func:`segment_nrmse` - Eq. 16 per mode segment (a maximal run of equal ``modes``), normalised by
  the reference's range *within that segment*, after dropping the first ``drop_s`` seconds of
  each segment (default 2 s; reports must say so).
* :func:`xcorr_lag` / :func:`segment_lag` - the cross-correlation lag of an estimate against its
  reference, in seconds (peak of the cross-correlation, each lag normalised to a Pearson
  coefficient over its overlap). Sign: **positive = the estimate lags (is delayed behind) the reference**,
  i.e. ``est(t) ~ ref(t - lag)``. Resolution is one sample (no interpolation); the search is
  limited to ``|lag| <= max_lag_s`` (default 2 s) and to half the signal's length.

Samples where either signal is not finite (e.g. ``true_tau_a_nm`` on a real robot) are left out of
the NRMSE; a segment with no finite pair, or a flat reference, gives NaN. Pure numpy/scipy.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike


def nrmse(ref: ArrayLike, est: ArrayLike) -> float:
    """Eq. 16 over finite pairs: RMSE normalised by the reference's range (NaN if flat or empty)."""
    y = np.asarray(ref, dtype=float)
    yh = np.asarray(est, dtype=float)
    if y.shape != yh.shape:
        raise ValueError(f"ref and est differ in shape: {y.shape} vs {yh.shape}")
    ok = np.isfinite(y) & np.isfinite(yh)
    if not ok.any():
        return float("nan")
    y = y[ok]
    rng = float(y.max() - y.min())
    if rng <= 0.0:
        return float("nan")
    return float(np.sqrt(np.mean((y - yh[ok]) ** 2)) / rng)


@dataclass(frozen=True, slots=True)
class Segment:
    """One mode segment: samples ``[start, stop)`` (after the drop), its mode and time span."""

    mode: int
    start: int
    stop: int
    t_start_s: float  # first kept sample
    t_end_s: float  # last kept sample
    dropped_s: float


@dataclass(frozen=True, slots=True)
class SegmentScore:
    """A metric value for one segment."""

    segment: Segment
    value: float

    @property
    def mode(self) -> int:
        return self.segment.mode


def mode_segments(t: ArrayLike, modes: ArrayLike, drop_s: float = 2.0) -> list[Segment]:
    """Maximal runs of equal ``modes``, each with its first ``drop_s`` seconds removed.

    A segment left empty by the drop is omitted. ``t`` must be non-decreasing (seconds).
    """
    tt = np.asarray(t, dtype=float)
    mm = np.asarray(modes)
    if tt.shape != mm.shape or tt.ndim != 1:
        raise ValueError("t and modes must be 1-D arrays of the same length")
    if drop_s < 0:
        raise ValueError("drop_s must be >= 0")
    if tt.size == 0:
        return []
    change = np.flatnonzero(mm[1:] != mm[:-1]) + 1
    bounds = np.concatenate(([0], change, [tt.size]))
    out: list[Segment] = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        start = int(a + np.searchsorted(tt[a:b], tt[a] + drop_s, side="left"))
        if start >= b:
            continue
        out.append(Segment(int(mm[a]), start, int(b), float(tt[start]), float(tt[b - 1]), float(drop_s)))
    return out


def segment_nrmse(
    t: ArrayLike, ref: ArrayLike, est: ArrayLike, modes: ArrayLike, drop_s: float = 2.0
) -> list[SegmentScore]:
    """Eq. 16 per mode segment, the first ``drop_s`` s of each segment dropped (design notes)."""
    y = np.asarray(ref, dtype=float)
    yh = np.asarray(est, dtype=float)
    return [
        SegmentScore(s, nrmse(y[s.start : s.stop], yh[s.start : s.stop]))
        for s in mode_segments(t, modes, drop_s)
    ]


def xcorr_lag(ref: ArrayLike, est: ArrayLike, dt: float, max_lag_s: float = 2.0) -> float:
    """Lag (s) maximising the normalised cross-correlation; positive = est lags ref.

    Pairs with a non-finite sample are left out of every lag's sums. NaN if either signal is flat
    or has fewer than two finite samples.
    """
    return xcorr_lags(ref, [est], dt, max_lag_s)[0]


def xcorr_lags(ref: ArrayLike, ests: Sequence[ArrayLike], dt: float, max_lag_s: float = 2.0) -> list[float]:
    """:func:`xcorr_lag` of each of ``ests`` against one ``ref``, the same numbers: the correlations
    that do not depend on an estimate's values (its pair counts and the reference's sums over its
    finite samples) are computed once per pattern of finite samples, not once per estimate (half of
    the correlations of the study's eight estimates per segment)."""
    if not dt > 0:
        raise ValueError("dt must be > 0")
    y0 = np.asarray(ref, dtype=float)
    if y0.ndim != 1:
        raise ValueError("ref and est must be 1-D arrays of the same length")
    oy = np.isfinite(y0)
    y = np.where(oy, y0 - y0[oy].mean(), 0.0) if oy.sum() >= 2 else None
    wy = oy.astype(float)
    import scipy.signal  # here, not at module level: the daemon imports this module, never this function

    def xc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return scipy.signal.correlate(a, b, mode="full", method="auto")

    n = y0.size
    lags = scipy.signal.correlation_lags(n, n, mode="full")
    max_lag = min(int(np.floor(max_lag_s / dt + 1e-9)), n // 2)  # keep at least half the overlap
    sel = np.abs(lags) <= max_lag
    by_mask: dict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    out = []
    for est in ests:
        yh = np.asarray(est, dtype=float)
        if yh.shape != y0.shape:
            raise ValueError("ref and est must be 1-D arrays of the same length")
        oe = np.isfinite(yh)
        if y is None or oe.sum() < 2:
            out.append(float("nan"))
            continue
        yh = np.where(oe, yh - yh[oe].mean(), 0.0)
        we = oe.astype(float)
        # c[l] = sum_n est[n + l] ref[n] peaks at l = +D when est(n) = ref(n - D). Each lag is
        # normalised to a Pearson coefficient over the finite pairs of its own overlap, so a pure
        # shift gives exactly 1 at l = D: no pull towards 0 from the shrinking overlap, no bias from
        # partial periods of slow signals or from missing samples.
        key = oe.tobytes()
        if key not in by_mask:
            by_mask[key] = (np.rint(xc(we, wy)), xc(we, y), xc(we, y * y))
        m, sy, syy = by_mask[key]
        sxy = xc(yh, y)
        se, see = xc(yh, wy), xc(yh * yh, wy)
        with np.errstate(invalid="ignore", divide="ignore"):
            var = np.maximum(see - se * se / m, 0.0) * np.maximum(syy - sy * sy / m, 0.0)
            c = np.where((m >= 2) & (var > 0.0), (sxy - se * sy / m) / np.sqrt(var), -np.inf)
        cs = c[sel]
        out.append(float(lags[sel][int(np.argmax(cs))] * dt) if np.isfinite(cs).any() else float("nan"))
    return out


def segment_lag(
    t: ArrayLike,
    ref: ArrayLike,
    est: ArrayLike,
    modes: ArrayLike,
    drop_s: float = 2.0,
    max_lag_s: float = 2.0,
) -> list[SegmentScore]:
    """:func:`xcorr_lag` per mode segment (``dt`` = median sample spacing of ``t``)."""
    tt = np.asarray(t, dtype=float)
    y = np.asarray(ref, dtype=float)
    yh = np.asarray(est, dtype=float)
    if tt.size < 2:
        return []
    dt = float(np.median(np.diff(tt)))
    return [
        SegmentScore(s, xcorr_lag(y[s.start : s.stop], yh[s.start : s.stop], dt, max_lag_s))
        for s in mode_segments(tt, modes, drop_s)
    ]
