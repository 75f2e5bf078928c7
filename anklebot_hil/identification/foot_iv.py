"""Foot impedance from the AFO load cell by filtered instrumental variables (Section 2.3.1). Pure numpy/scipy.

The foot side of the design notes' plant (Eq. 3 split at the load cell), sampled once per period T:

``-tau_lc[k] = I_h a[k] + B_h v[k] + K_h th[k] + c + gamma s[k] + e[k]``

- ``a[k] = (th[k+1] - th[k] - th[k-1] + th[k-2]) / (2 T^2)``: the acceleration of the period that ends
  at t_k. The load cell is sampled at the end of a period while that period's command still acts (the
  next command starts at t_k), so its inertial part belongs to that period. A central second difference
  takes in half of the next period's command and reads, in the frequency domain, as extra damping
  ``I w^2 T / 2`` (+5 % on B_h at 1-30 Hz, measured on the emulator's plant without friction).
- ``v[k] = (th[k+1] - th[k-1]) / (2 T)``; ``c``: gravity at the mean angle and the load cell's tare.
- Held-command correction: a difference of angles measures the *mean* acceleration over a period, while
  the load cell sees its end value. Inside one period the command is constant and the joint's own
  dynamics move the acceleration by ``a' = -(B_tot a + K_h v) / I_tot`` (``B_tot = B_h + c_v``, the
  robot's viscous total; ``I_tot = I_h + I_r``), so the fit returns ``I_h (1 - T B_tot / (2 I_tot))`` and
  ``B_h - I_h K_h T / (2 I_tot)``. Given the robot side's ``(I_r, c_v)`` (``robot=``) both are undone
  (fixed point): -2.5 % -> +0.2 % on I_h for a stiff, damped (resistive-like) foot, in the linear test.
- ``s[k]``: one impulse ``-sgn(motion before) / T`` at each stick capture, a sample where the encoder
  count stops changing for ``min_still`` periods after motion. With Eq. 4 (Karnopp) stiction the joint
  goes from sliding at ``|v| <= delta`` to rest within one period: the encoder sees the stop, the
  once-per-period load cell never samples the force that stopped it. On the emulator this happens ~45
  times a second in a passive run and, left out, biases the foot fit (I_h -9 %, B_h +14 %, K_h -5 %:
  the missing impulses oppose the motion, like damping). ``gamma`` comes out ~ I_h x the mean speed at
  capture; on a joint that decelerates smoothly it is ~0 and the term changes nothing.
- ``e``: the patient's effort torque and the sensor noise: correlated with the motion, not with the
  perturbation. Hence instruments (2SLS): the filtered perturbation at several lags, the constant and
  the impulse train; ordinary least squares would pull K_h by the effort torque.

Every signal goes through one zero-phase low-pass ``L`` (Butterworth, ``cutoff_hz``). ``L`` is linear and
time-invariant, so the model holds for the filtered signals, and it removes the encoder quantisation
noise the second difference amplifies. 95 % CIs from ``n_split`` independent segments (Student t).
Departure from the paper, which fits Eq. 6 to theta/tau_rand (see ``identify_impedance``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.signal import butter, sosfiltfilt

from anklebot_hil.identification.frf import FitFailed, check_physical, segment_ci

#: a relaxed patient leaves at most this share of the foot torque's variance unexplained (emulator:
#: 0.1 relaxed, 1.1 with the default tremor, 5.4 spastic; docs/identification.md)
RELAXED_RESIDUAL_MAX = 0.3
TREMOR_BAND_HZ = (3.5, 8.5)
LAGS = tuple(range(0, 129, 8))  # instrument lags, periods (0-64 ms: the foot's response time scale)


@dataclass(frozen=True)
class FootFit:
    """``I_h s^2 + B_h s + K_h`` of the foot side with 95 % CI half-widths; ``gamma``: impulse weight."""

    inertia: float
    damping: float
    stiffness: float
    gamma: float
    captures: int
    n_samples: int
    cutoff_hz: float
    ci95: dict[str, float] = field(default_factory=dict)
    #: var(residual) / var(filtered foot torque) of the whole-record fit: what the linear foot leaves
    #: unexplained (a relaxed patient's effort noise: ~0.1 on the emulator)
    residual_share: float = float("nan")
    #: share of the residual's 0.5-20 Hz power within :data:`TREMOR_BAND_HZ`
    tremor_band_share: float = float("nan")


def derivatives(theta: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """(left-hand acceleration, central velocity) of a sampled angle; the end samples are 0."""
    th = np.asarray(theta, float)
    t = 1.0 / fs
    a = np.zeros_like(th)
    v = np.zeros_like(th)
    a[2:-1] = (th[3:] - th[2:-1] - th[1:-2] + th[:-3]) / (2.0 * t * t)
    v[1:-1] = (th[2:] - th[:-2]) / (2.0 * t)
    return a, v


def capture_impulses(theta: np.ndarray, fs: float, min_still: int = 6, look_back: int = 8) -> np.ndarray:
    """Impulse train ``-sgn(motion before) / T`` at the first sample of each run of ``min_still`` equal
    encoder readings (a quantised angle repeats exactly while the joint sticks)."""
    th = np.asarray(theta, float)
    same = np.r_[False, np.diff(th) == 0.0].astype(np.int64)
    run = np.convolve(same, np.ones(min_still, np.int64), "full")[min_still - 1 :] >= min_still
    onset = np.flatnonzero(run[1:] & ~run[:-1]) + 1
    direction = np.sign(th[onset] - th[np.maximum(onset - look_back, 0)])
    s = np.zeros_like(th)
    s[onset] = -direction * fs
    return s


def _solve(
    x: np.ndarray, theta: np.ndarray, y: np.ndarray, fs: float, cutoff_hz: float, impulses: bool
) -> np.ndarray:
    """2SLS of ``L(y)`` on ``L([a, v, th, 1, s])`` with instruments ``L([x lagged..., 1, s])``."""
    return _solve_residual(x, theta, y, fs, cutoff_hz, impulses)[0]


def _solve_residual(
    x: np.ndarray, theta: np.ndarray, y: np.ndarray, fs: float, cutoff_hz: float, impulses: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_solve`'s solution, its residual ``L(y) - L(reg) sol`` and ``L(y)`` (filter edges cut)."""
    sos = butter(2, cutoff_hz, fs=fs, output="sos")
    a, v = derivatives(theta, fs)
    one = np.ones_like(theta)
    extra = [capture_impulses(theta, fs)] if impulses else []
    reg = sosfiltfilt(sos, np.vstack([a, v, theta, one, *extra]), axis=1).T
    inst = sosfiltfilt(sos, np.vstack([np.roll(x, lag) for lag in LAGS] + [one, *extra]), axis=1).T
    yl = sosfiltfilt(sos, y)
    edge = max(LAGS) + int(4 * fs / cutoff_hz)  # filter transients and rolled-in samples
    sl = slice(edge, len(y) - edge)
    reg, inst, yl = reg[sl], inst[sl], yl[sl]
    proj, *_ = np.linalg.lstsq(inst, reg, rcond=None)
    sol, *_ = np.linalg.lstsq(inst @ proj, yl, rcond=None)
    return sol, yl - reg @ sol, yl


def residual_diagnostics(resid: np.ndarray, yl: np.ndarray, fs: float) -> tuple[float, float]:
    """(``residual_share``, ``tremor_band_share``) of :class:`FootFit`."""
    share = float(np.var(resid) / np.var(yl)) if np.var(yl) > 0 else float("nan")
    f = np.fft.rfftfreq(len(resid), 1.0 / fs)
    p = np.abs(np.fft.rfft((resid - resid.mean()) * np.hanning(len(resid)))) ** 2
    total = p[(f >= 0.5) & (f <= 20.0)].sum()
    band = p[(f >= TREMOR_BAND_HZ[0]) & (f <= TREMOR_BAND_HZ[1])].sum()
    return share, float(band / total) if total > 0 else float("nan")


def _held_command(
    sol: np.ndarray, fs: float, robot: tuple[float, float] | None
) -> tuple[float, float, float]:
    """Undo the mean-vs-end-of-period acceleration bias (module docstring); identity without ``robot``."""
    i_fit, b_fit, k = (float(z) for z in sol[:3])
    if robot is None:
        return i_fit, b_fit, k
    i_r, c_v = robot
    t = 1.0 / fs
    i, b = i_fit, b_fit
    for _ in range(4):  # converges in 2-3 steps (the corrections are a few %)
        i_tot = i + i_r
        i = i_fit / (1.0 - t * (b + c_v) / (2.0 * i_tot))
        b = b_fit + i * k * t / (2.0 * i_tot)
    return i, b, k


def fit_foot(
    x: np.ndarray,
    theta: np.ndarray,
    tau_foot: np.ndarray,
    fs: float,
    *,
    cutoff_hz: float = 40.0,
    n_split: int = 4,
    min_seconds: float = 4.0,
    impulses: bool = True,
    robot: tuple[float, float] | None = None,
) -> FootFit:
    """Foot ``(I_h, B_h, K_h)`` from the perturbation ``x`` (instrument), the encoder angle and the torque
    the foot receives (``-tau_lc``). Raises :class:`FitFailed` on a short record or a non-physical fit.
    ``impulses=False`` leaves the stick-capture term out (``gamma`` = 0; for comparison); ``robot``: the
    robot side's ``(I_r, c_v)`` for the held-command correction (none without it)."""
    x, theta, y = (np.asarray(z, float) for z in (x, theta, tau_foot))
    n = len(y)
    if n < min_seconds * fs:
        raise FitFailed(f"record too short for the foot fit ({n / fs:.1f} s < {min_seconds:g} s)")
    if not np.any(np.diff(theta)):
        raise FitFailed("the joint did not move (encoder constant)")
    sol, resid, yl = _solve_residual(x, theta, y, fs, cutoff_hz, impulses)
    i, b, k = _held_command(sol, fs, robot)
    check_physical(i, b, k)
    parts = []
    seg = n // max(n_split, 1)
    if n_split >= 2 and seg >= min_seconds * fs:
        for j in range(n_split):
            sl = slice(j * seg, (j + 1) * seg)
            parts.append(_held_command(_solve(x[sl], theta[sl], y[sl], fs, cutoff_hz, impulses), fs, robot))
    captures = int(np.count_nonzero(capture_impulses(theta, fs)))
    gamma = float(sol[4]) if impulses else 0.0
    share, tremor = residual_diagnostics(resid, yl, fs)
    return FootFit(i, b, k, gamma, captures, n, cutoff_hz, segment_ci(parts), share, tremor)
