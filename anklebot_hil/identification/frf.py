"""Frequency-response identification of Eq. 6 (paper Section 2.3.1, Fig. 4, Table 2). Pure numpy/scipy.

``Y(s) = theta(s) / tau_rand(s) = 1 / (I_hr s^2 + (B_hr + B_v) s + (K_hr + K_v))`` (Eq. 6).

The FRF is the H1 estimate MATLAB's ``tfestimate`` computes, ``H1 = P_xy / P_xx`` from Welch
cross/auto spectra (``scipy.signal.csd`` / ``welch``), with the magnitude-squared coherence. The paper
fits a second-order model "heuristically"; here it is a weighted complex least-squares fit of the inverse
FRF ``Y^-1(jw) = K - I w^2 + j B w`` (linear in I, B, K) over the band where the coherence is high.
Weights: ``gamma^2 / (1 - gamma^2)`` (inverse variance of the H1 estimate) times ``|Y|^2`` so that the
linear fit of ``Y^-1`` approximates a relative-error fit of ``Y``. Confidence intervals come from
segment splitting (the record is cut into ``n_split`` parts, each fitted on its own; 95 % CI of the mean
via Student t), which captures the noise and the non-linearity-induced scatter, not just the fit's
Jacobian.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import signal, stats


class FitFailed(ValueError):
    """A fit that cannot give a trustworthy (physical) value; the message says why."""


@dataclass(frozen=True)
class Frf:
    """H1 frequency response ``y/x`` and coherence at ``f`` (Hz)."""

    f: np.ndarray
    h: np.ndarray
    coherence: np.ndarray


@dataclass(frozen=True)
class SecondOrderFit:
    """Fitted ``I s^2 + B s + K`` (closed-loop totals of Eq. 6) with 95 % confidence half-widths."""

    inertia: float
    damping: float
    stiffness: float
    band_hz: tuple[float, float]
    n_bins: int
    ci95: dict[str, float] = field(default_factory=dict)

    def model(self, f: np.ndarray) -> np.ndarray:
        """Y(j 2 pi f) of the fitted model."""
        s = 2j * np.pi * np.asarray(f)
        return 1.0 / (self.inertia * s**2 + self.damping * s + self.stiffness)


def h1_estimate(x: np.ndarray, y: np.ndarray, fs: float, nperseg: int = 4096, delay_s: float = 0.0) -> Frf:
    """H1 = P_xy / P_xx and coherence (Hann window, 50 % overlap, as ``tfestimate``'s default).

    ``delay_s``: a known transport delay of the sampled loop removed from the estimate
    (``H e^{+j w delay}``); for a command held over one period (zero-order hold) and the angle sampled
    at the period's end this is half a period. Departure from the paper (which fits the raw
    ``tfestimate``): uncorrected, the half-period lag reads as a ``-I T w^3`` term that biases the
    fitted damping by ~10 % at 30 Hz.
    """
    x = np.asarray(x, float) - np.mean(x)
    y = np.asarray(y, float) - np.mean(y)
    nperseg = min(nperseg, len(x))
    f, pxy = signal.csd(x, y, fs=fs, nperseg=nperseg)
    _, pxx = signal.welch(x, fs=fs, nperseg=nperseg)
    _, coh = signal.coherence(x, y, fs=fs, nperseg=nperseg)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = pxy / pxx
    if delay_s:
        h = h * np.exp(2j * np.pi * f * delay_s)
    return Frf(f, h, coh)


def _solve(frf: Frf, sel: np.ndarray) -> np.ndarray:
    w = 2.0 * np.pi * frf.f[sel]
    yinv = 1.0 / frf.h[sel]
    g = np.clip(frf.coherence[sel], 0.0, 0.999)
    wt = np.sqrt(g / (1.0 - g)) * np.abs(frf.h[sel])
    # Y^-1 = K*1 + B*(j w) + I*(-w^2): real rows (K, I), imaginary rows (B)
    a = np.zeros((2 * len(w), 3))
    a[: len(w), 0] = -(w**2)
    a[: len(w), 2] = 1.0
    a[len(w) :, 1] = w
    b = np.concatenate([yinv.real, yinv.imag])
    ww = np.concatenate([wt, wt])
    sol, *_ = np.linalg.lstsq(a * ww[:, None], b * ww, rcond=None)
    return sol


def band_selection(frf: Frf, band_hz: tuple[float, float], min_coherence: float) -> np.ndarray:
    return (frf.f >= band_hz[0]) & (frf.f <= band_hz[1]) & (frf.coherence >= min_coherence)


def fit_second_order(
    frf: Frf, band_hz: tuple[float, float] = (1.0, 30.0), min_coherence: float = 0.8, min_bins: int = 8
) -> SecondOrderFit:
    """Weighted complex LS fit of Eq. 6's denominator over the high-coherence part of ``band_hz``.

    Raises :class:`FitFailed` when too few bins are coherent or a parameter comes out non-physical.
    """
    sel = band_selection(frf, band_hz, min_coherence)
    n = int(sel.sum())
    if n < min_bins:
        raise FitFailed(
            f"coherence too low: {n} bins >= {min_coherence} in {band_hz[0]}-{band_hz[1]} Hz "
            f"(need {min_bins})"
        )
    i, b, k = _solve(frf, sel)
    check_physical(i, b, k)
    used = frf.f[sel]
    return SecondOrderFit(float(i), float(b), float(k), (float(used[0]), float(used[-1])), n)


def check_physical(i: float, b: float, k: float) -> None:
    """Raise :class:`FitFailed` unless inertia and stiffness are > 0 and damping >= 0 (all finite)."""
    if not (np.isfinite(i) and np.isfinite(b) and np.isfinite(k)):
        raise FitFailed("non-finite fit")
    if i <= 0:
        raise FitFailed(f"non-physical fit: inertia {i:.4g} <= 0")
    if b < 0:
        raise FitFailed(f"non-physical fit: damping {b:.4g} < 0")
    if k <= 0:
        raise FitFailed(f"non-physical fit: stiffness {k:.4g} <= 0")


def identify_eq6(
    x: np.ndarray,
    y: np.ndarray,
    fs: float,
    *,
    nperseg: int = 8192,
    band_hz: tuple[float, float] = (1.0, 30.0),
    min_coherence: float = 0.8,
    n_split: int = 4,
    delay_s: float = 0.0,
) -> tuple[Frf, SecondOrderFit]:
    """H1 of the whole record + its fit, with 95 % CIs from ``n_split`` independent segments."""
    return _fit_with_cis(
        lambda sl, nps: h1_estimate(x[sl], y[sl], fs, nps, delay_s),
        len(x),
        nperseg,
        band_hz,
        min_coherence,
        n_split,
    )


def random_perturbation(
    duration_s: float,
    fs: float,
    amplitude_nm: float,
    bandwidth_hz: float,
    seed: int,
    rate_limit_nm_per_s: float | None = None,
) -> np.ndarray:
    """Seeded band-limited random torque (paper: +-7.7 N m, 100 Hz): white noise, 4th-order Butterworth
    low-pass (zero phase), scaled so that its peak is ``amplitude_nm``; optionally slew-limited so the
    supervisor's rate limit never has to clip it (the FRF input is then exactly what was commanded)."""
    n = int(round(duration_s * fs))
    rng = np.random.default_rng(seed)
    sos = signal.butter(4, bandwidth_hz, fs=fs, output="sos")
    u = signal.sosfiltfilt(sos, rng.standard_normal(n + 2000))[1000 : 1000 + n]
    u *= amplitude_nm / np.max(np.abs(u))
    # fade in/out over 0.25 s so the torque starts and ends at zero
    m = min(n // 4, int(0.25 * fs))
    if m > 0:
        w = 0.5 - 0.5 * np.cos(np.linspace(0.0, np.pi, m))
        u[:m] *= w
        u[-m:] *= w[::-1]
    if rate_limit_nm_per_s is not None:
        step = rate_limit_nm_per_s / fs
        out = np.empty_like(u)
        prev = 0.0
        for i, v in enumerate(u):
            prev = prev + min(max(v - prev, -step), step)
            out[i] = prev
        u = out
    return u


def instrumented_ratio(x: np.ndarray, y: np.ndarray, z: np.ndarray, fs: float, nperseg: int = 8192) -> Frf:
    """``y/z`` through the instrument ``x`` (closed-loop identification): ``(P_xy/P_xx) / (P_xz/P_xx)``.

    Unbiased when the noise on ``y`` and ``z`` is uncorrelated with ``x`` even though ``z`` depends on
    ``y`` through feedback. Coherence: the smaller of ``x->y`` and ``x->z``.
    """
    hy = h1_estimate(x, y, fs, nperseg)
    hz = h1_estimate(x, z, fs, nperseg)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = hy.h / hz.h
    return Frf(hy.f, h, np.minimum(hy.coherence, hz.coherence))


def _fit_with_cis(
    estimate: Callable[[slice, int], Frf],
    n: int,
    nperseg: int,
    band_hz: tuple[float, float],
    min_coherence: float,
    n_split: int,
) -> tuple[Frf, SecondOrderFit]:
    """``estimate(samples, nperseg)`` on the whole record + its fit; 95 % CIs from the fits of
    ``n_split`` independent segments (those whose fit fails are left out)."""
    frf = estimate(slice(None), nperseg)
    fit = fit_second_order(frf, band_hz, min_coherence)
    parts = []
    seg_len = n // max(n_split, 1)
    if n_split >= 2 and seg_len >= nperseg // 2:
        for j in range(n_split):
            try:
                seg = estimate(slice(j * seg_len, (j + 1) * seg_len), min(nperseg, seg_len // 2))
                p = fit_second_order(seg, band_hz, min_coherence)
            except FitFailed:
                continue
            parts.append((p.inertia, p.damping, p.stiffness))
    return frf, SecondOrderFit(
        fit.inertia, fit.damping, fit.stiffness, fit.band_hz, fit.n_bins, segment_ci(parts)
    )


def segment_ci(parts: list[tuple[float, float, float]]) -> dict[str, float]:
    """95 % CI half-widths (Student t) of the mean of per-segment (I, B, K) fits; {} for < 2 segments."""
    if len(parts) < 2:
        return {}
    arr = np.array(parts)
    tq = float(stats.t.ppf(0.975, len(parts) - 1))
    half = tq * arr.std(axis=0, ddof=1) / np.sqrt(len(parts))
    return {"inertia": float(half[0]), "damping": float(half[1]), "stiffness": float(half[2])}
