"""End-of-session summary figures from streaming accumulators (issue #16: memory flat in long sessions).

:class:`StreamingSummary` is fed the session's records block by block, in cycle order (any block size,
as :meth:`~anklebot_hil.core.record.RingReader.read` returns them), and gives the same figures as the
batch reference functions of :mod:`anklebot_hil.evaluation.summary` on all records at once:
``tracking_by_mode`` (RMS error, correlation, amplitude ratio per mode segment), ``estimator_table``
(NRMSE, Eq. 16, and the cross-correlation lag of :func:`~anklebot_hil.evaluation.metrics.xcorr_lag`
per estimator and segment), the cycle count and the OR of every cycle's safety flags.

Memory is O(lags x estimators), independent of session and segment length: per open segment
Chan-merged means / co-moments for tracking, sums and the reference's min/max for NRMSE, and for the
lag six per-lag sums over ``|l| <= L`` (``L`` = ``max_lag_s`` in samples) per estimator, plus a tail of
the last ``L`` kept rows and a staging buffer of ``chunk`` rows. The per-lag Pearson coefficient of
``xcorr_lag`` is invariant to a constant shift of either signal, so the raw sums (``m``, ``sxy``, ``se``,
``see``, ``sy``, ``syy``: finite pairs only, as there) are accumulated around an offset (the first
chunk's mean, to keep the cancellation small) and the same formula and ``min(L, n // 2)`` lag rule
are applied when the segment ends. Each chunk adds the pairs that involve at least one new sample:
``new x (tail + new)`` plus ``tail x new``, one FFT correlation (scipy.fft, which releases the GIL)
per sum. Rows are staged in fixed chunks, so the figures do not depend on how the records were cut
into blocks. Pure: no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.fft

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.record import COL
from anklebot_hil.evaluation import summary
from anklebot_hil.evaluation.summary import SummaryFigures

#: (est-side signal, ref-side signal) of the six per-lag sums; signals 0 = weight, 1 = value, 2 = value^2
_PAIRS = ((0, 0), (1, 1), (1, 0), (2, 0), (0, 1), (0, 2))  # m, sxy, se, see, sy, syy
_M, _SXY, _SE, _SEE, _SY, _SYY = range(6)


@dataclass(slots=True)
class _Segment:
    """Accumulators of one open mode segment (kept rows only, i.e. after the first ``drop_s``)."""

    mode: int
    t0: float
    n_refs: int
    n_est: int
    n_lags: int
    n: int = 0
    # tracking (theta_ref, theta): Chan et al. pairwise-merged means and (co-)moments
    mean: np.ndarray = field(default_factory=lambda: np.zeros(2))
    m2: np.ndarray = field(default_factory=lambda: np.zeros(2))
    cxy: float = 0.0
    sse_track: float = 0.0
    ss_ref: float = 0.0
    lo: np.ndarray = field(default_factory=lambda: np.full(2, np.inf))
    hi: np.ndarray = field(default_factory=lambda: np.full(2, -np.inf))
    offset: np.ndarray | None = None
    ref_alive: np.ndarray = field(init=False)
    n_ref_finite: np.ndarray = field(init=False)
    n_ok: np.ndarray = field(init=False)
    sse: np.ndarray = field(init=False)
    ymin: np.ndarray = field(init=False)
    ymax: np.ndarray = field(init=False)
    lag_sums: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.ref_alive = np.ones(self.n_refs, dtype=bool)
        self.n_ref_finite = np.zeros(self.n_refs, dtype=np.int64)
        self.n_ok = np.zeros(self.n_est, dtype=np.int64)
        self.sse = np.zeros(self.n_est)
        self.ymin = np.full(self.n_est, np.inf)
        self.ymax = np.full(self.n_est, -np.inf)
        self.lag_sums = np.zeros((6, self.n_est, self.n_lags))


class StreamingSummary:
    """Summary figures of a session fed block by block; see the module docstring.

    ``estimators``: estimate column -> (display name, nominal model, reference column), default
    :func:`~anklebot_hil.evaluation.summary.estimators` at construction. ``chunk``: rows per FFT step
    (default ``2 L``).
    """

    def __init__(
        self,
        ts: float,
        drop_s: float = summary.DEFAULT_DROP_S,
        estimators: dict[str, tuple[str, str, str]] | None = None,
        *,
        max_lag_s: float = 2.0,
        chunk: int | None = None,
    ) -> None:
        if not ts > 0:
            raise ValueError("ts must be > 0")
        self.ts = float(ts)
        self.drop_s = float(drop_s)
        self.estimators = dict(estimators if estimators is not None else summary.estimators())
        self.max_lag = int(np.floor(max_lag_s / ts + 1e-9))  # as metrics.xcorr_lag
        refs = list(dict.fromkeys(ref for _, _, ref in self.estimators.values()))
        self._refs = refs
        self._est_ref = np.array([refs.index(ref) for _, _, ref in self.estimators.values()], dtype=int)
        # staged columns: theta_ref, theta, the references, the estimates
        self._cols = np.array(
            [
                COL["theta_ref_rad"],
                COL["theta_rad"],
                *(COL[r] for r in refs),
                *(COL[c] for c in self.estimators),
            ]
        )
        self._r0, self._e0 = 2, 2 + len(refs)
        self._c_mode, self._c_kv, self._c_t, self._c_flags = (
            COL["mode"],
            COL["kv_nm_per_rad"],
            COL["t_s"],
            COL["flags"],
        )
        self.chunk = int(chunk) if chunk is not None else max(2 * self.max_lag, 256)
        k = len(self._cols)
        self._stage = np.empty((self.chunk, k))
        self._n_stage = 0
        self._tail = np.empty((self.max_lag, k))
        self._n_tail = 0
        self._seg: _Segment | None = None
        self._cycles = 0
        self._flags = 0
        self._tracking: dict[str, dict[str, float]] = {}
        self._rows: list[dict] = []
        self._result: SummaryFigures | None = None

    # ---- feeding -------------------------------------------------------------------------------
    def feed(self, rows: np.ndarray) -> None:
        """Add records (rows of the record layout, in cycle order, continuing the previous block)."""
        if self._result is not None:
            raise RuntimeError("StreamingSummary: feed() after result()")
        rows = np.asarray(rows, dtype=float)
        if rows.ndim != 2:
            raise ValueError(f"StreamingSummary.feed: rows must be 2-D records, not shape {rows.shape}")
        if len(rows) == 0:
            return
        self._cycles += len(rows)
        self._flags |= int(np.bitwise_or.reduce(rows[:, self._c_flags].astype(np.int64)))
        mode = rows[:, self._c_mode]
        run = rows[:, self._c_kv] > 0
        t = rows[:, self._c_t]
        change = np.flatnonzero((run[1:] != run[:-1]) | (run[1:] & (mode[1:] != mode[:-1]))) + 1
        bounds = np.concatenate(([0], change, [len(rows)]))
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            if not run[a]:
                self._close()
                continue
            if self._seg is None or self._seg.mode != mode[a]:
                self._close()
                self._seg = _Segment(
                    mode=int(mode[a]),
                    t0=float(t[a]),
                    n_refs=len(self._refs),
                    n_est=len(self.estimators),
                    n_lags=2 * self.max_lag + 1,
                )
            keep = t[a:b] >= self._seg.t0 + self.drop_s  # as summary.mode_segments
            self._stage_rows(rows[a:b][keep][:, self._cols])

    def result(self) -> SummaryFigures:
        """The figures; closes the open segment (the session ended). Later calls return the same."""
        if self._result is None:
            self._close()
            self._result = SummaryFigures(
                self._cycles, self._flags, dict(self._tracking), list(self._rows), self.drop_s
            )
        return self._result

    def _stage_rows(self, x: np.ndarray) -> None:
        while len(x):
            n = min(len(x), self.chunk - self._n_stage)
            self._stage[self._n_stage : self._n_stage + n] = x[:n]
            self._n_stage += n
            x = x[n:]
            if self._n_stage == self.chunk:
                self._flush()

    def _flush(self) -> None:
        if self._n_stage:
            self._process(self._stage[: self._n_stage])
            self._n_stage = 0

    # ---- per chunk -----------------------------------------------------------------------------
    def _process(self, x: np.ndarray) -> None:
        seg = self._seg
        assert seg is not None
        self._track(seg, x)
        if seg.offset is None:
            fin = np.isfinite(x)
            cnt = fin.sum(axis=0)
            seg.offset = np.where(cnt > 0, np.where(fin, x, 0.0).sum(axis=0) / np.maximum(cnt, 1), 0.0)
        refs = x[:, self._r0 : self._e0]
        seg.ref_alive &= np.isfinite(refs).all(axis=0)  # a reference with a non-finite sample: skipped
        seg.n_ref_finite += np.isfinite(refs).sum(axis=0)
        est = x[:, self._e0 :]
        y = refs[:, self._est_ref]
        ok = np.isfinite(est) & np.isfinite(y)
        d = np.where(ok, y - est, 0.0)
        seg.n_ok += ok.sum(axis=0)
        seg.sse += (d * d).sum(axis=0)
        seg.ymin = np.minimum(seg.ymin, np.where(ok, y, np.inf).min(axis=0))
        seg.ymax = np.maximum(seg.ymax, np.where(ok, y, -np.inf).max(axis=0))
        n_tail = self._n_tail
        window = np.concatenate((self._tail[:n_tail], x)) if n_tail else x
        for r in np.flatnonzero(seg.ref_alive):
            self._lag_sums(seg, window, n_tail, int(r))
        seg.n += len(x)
        keep = min(self.max_lag, len(window))
        self._tail[:keep] = window[len(window) - keep :]
        self._n_tail = keep

    def _track(self, seg: _Segment, x: np.ndarray) -> None:
        xy = x[:, :2]
        nb = len(xy)
        mb = xy.mean(axis=0)
        dv = xy - mb
        n = seg.n + nb
        delta = mb - seg.mean
        seg.m2 = seg.m2 + (dv * dv).sum(axis=0) + delta * delta * seg.n * nb / n
        seg.cxy += float(dv[:, 0] @ dv[:, 1]) + float(delta[0] * delta[1]) * seg.n * nb / n
        seg.mean = seg.mean + delta * nb / n
        err = xy[:, 0] - xy[:, 1]
        seg.sse_track += float(err @ err)
        seg.ss_ref += float(xy[:, 0] @ xy[:, 0])
        seg.lo = np.minimum(seg.lo, xy.min(axis=0))
        seg.hi = np.maximum(seg.hi, xy.max(axis=0))

    def _lag_sums(self, seg: _Segment, window: np.ndarray, n_tail: int, r: int) -> None:
        """Add the pairs (est[i], ref[j]), |i - j| <= L, with i or j in the new part of ``window``."""
        assert seg.offset is not None
        es = np.flatnonzero(self._est_ref == r)
        cols = np.concatenate(([self._r0 + r], self._e0 + es))
        z = window[:, cols] - seg.offset[cols]
        w = np.isfinite(z)
        z = np.where(w, z, 0.0)
        sig = np.stack((w.astype(float), z, z * z))  # (3, W, 1 + n_es): weight, value, value^2
        n_w, big_l = len(window), self.max_lag
        size = scipy.fft.next_fast_len(n_w + big_l, real=True)  # no circular wrap for |lag| <= L
        parts = np.zeros((2, 3, 1 + len(es), size))  # [tail, new]
        parts[0, :, :, :n_tail] = sig[:, :n_tail].transpose(0, 2, 1)
        parts[1, :, :, n_tail:n_w] = sig[:, n_tail:].transpose(0, 2, 1)
        spec = scipy.fft.rfft(parts, axis=-1)
        b_new = np.conj(spec[1, :, 0])  # reference side (3, F)
        b_win = np.conj(spec[0, :, 0]) + b_new
        a_tail, a_new = spec[0, :, 1:], spec[1, :, 1:]  # estimate side (3, n_es, F)
        prod = np.stack([a_new[a] * b_win[b] + a_tail[a] * b_new[b] for a, b in _PAIRS])
        corr = scipy.fft.irfft(prod, n=size, axis=-1)  # corr[..., l mod F] = sum_j est[j + l] ref[j]
        lags = np.arange(-big_l, big_l + 1) % size
        new = corr[:, :, lags]
        new[_M] = np.rint(new[_M])  # pair counts are integers (as xcorr_lag's np.rint)
        seg.lag_sums[:, es] += new

    # ---- segment end ---------------------------------------------------------------------------
    def _close(self) -> None:
        seg = self._seg
        if seg is None:
            return
        self._flush()
        self._seg = None
        self._n_tail = 0
        if seg.n > 0:
            self._tracking[Mode(seg.mode).name.lower()] = _tracking_figures(seg)
        if seg.n < 10:
            return
        for e, (alg, model, ref_col) in enumerate(self.estimators.values()):
            r = int(self._est_ref[e])
            if not seg.ref_alive[r]:
                continue
            self._rows.append(
                {
                    "mode": Mode(seg.mode).name.lower(),
                    "estimator": alg,
                    "model": model,
                    "reference": "load cell" if ref_col == "tau_lc_nm" else "true active torque",
                    "nrmse": _nrmse(seg, e),
                    "lag_s": self._lag(seg, e, r),
                }
            )

    def _lag(self, seg: _Segment, e: int, r: int) -> float:
        """:func:`~anklebot_hil.evaluation.metrics.xcorr_lag`'s formula on the accumulated sums."""
        n_est_finite = int(round(seg.lag_sums[_M, e, self.max_lag]))  # lag 0: finite est (ref all finite)
        if seg.n_ref_finite[r] < 2 or n_est_finite < 2:
            return float("nan")
        max_lag = min(self.max_lag, seg.n // 2)
        s = seg.lag_sums[:, e, self.max_lag - max_lag : self.max_lag + max_lag + 1]
        m, sxy, se, see, sy, syy = s
        with np.errstate(invalid="ignore", divide="ignore"):
            var = np.maximum(see - se * se / m, 0.0) * np.maximum(syy - sy * sy / m, 0.0)
            c = np.where((m >= 2) & (var > 0.0), (sxy - se * sy / m) / np.sqrt(var), -np.inf)
        if not np.isfinite(c).any():
            return float("nan")
        return float((int(np.argmax(c)) - max_lag) * self.ts)


def _nrmse(seg: _Segment, e: int) -> float:
    """Eq. 16 over the finite pairs, as :func:`~anklebot_hil.evaluation.metrics.nrmse`."""
    if seg.n_ok[e] == 0:
        return float("nan")
    rng = float(seg.ymax[e] - seg.ymin[e])
    if rng <= 0.0:
        return float("nan")
    return float(np.sqrt(seg.sse[e] / seg.n_ok[e]) / rng)


def _tracking_figures(seg: _Segment) -> dict[str, float]:
    """As :func:`~anklebot_hil.evaluation.summary.tracking_by_mode` (population std, ddof 0)."""
    n = seg.n
    flat = seg.hi <= seg.lo  # a constant signal has std exactly 0
    std = np.where(flat, 0.0, np.sqrt(np.maximum(seg.m2, 0.0) / n))
    std_ref, std_th = float(std[0]), float(std[1])
    ref_rms = float(np.sqrt(seg.ss_ref / n))
    rms = float(np.sqrt(seg.sse_track / n))
    if std_th > 0 and std_ref > 0:
        corr = float(np.clip(seg.cxy / np.sqrt(seg.m2[0] * seg.m2[1]), -1.0, 1.0))
    else:
        corr = float("nan")
    return {
        "rms_error_rad": rms,
        "ref_rms_rad": ref_rms,
        "relative_error": rms / ref_rms if ref_rms > 0 else float("nan"),
        "correlation": corr,
        "amplitude_ratio": std_th / std_ref if std_ref > 0 else float("nan"),
    }
