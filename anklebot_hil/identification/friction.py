"""Friction identification from open-loop torque ramps (paper Section 2.3, Eq. 5, Fig. 3). Pure numpy/scipy.

Eq. 5: ``tau_r = h t``. On the unloaded robot, once sliding, ``I th'' + c_v th' + tau_c sgn(th') = tau_r``
with ``c_v`` all velocity-proportional torque (viscous friction tau_v plus the robot's own damping B_r;
the two cannot be told apart from a ramp). Two estimators on the same data:

* **paper** (:func:`paper_estimate`): tau_s = the torque at breakaway (first sustained motion); a
  regression line over the sliding velocity ``th' = a t - b`` gives ``tau_v = h / a`` and
  ``tau_c = (b / a) h``. Departure: the line is obtained by fitting a parabola to the *angle* (its
  derivative is the line) instead of regressing the differentiated, low-passed velocity, which would
  carry the filter's delay; and the inertial lag ``I/c_v`` of the velocity behind the torque is removed
  from ``b/a`` with the profile's nominal robot inertia (``tau_c = (b/a) h - I a``), < 1 % here.
* **direct** (:func:`direct_estimate`): least squares of ``tau_r - I th''`` against Eq. 4's sliding
  branch ``tau_c sgn(th') + c_v th'`` over all sliding samples of all ramps (Savitzky-Golay derivatives).

delta (Eq. 4's boundary-lubrication velocity) is not resolvable from the encoder: one count per control
period is 0.19 rad/s >> 0.05 rad/s, and the plant stops within a fraction of a period once inside the band.
The caller takes delta from the input profile (said so in the report and the provenance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ
from anklebot_hil.identification.frf import FitFailed


@dataclass(frozen=True)
class Ramp:
    """One ramp of Eq. 5 as the daemon saw it: time from ramp start (s), encoder angle (rad),
    measured motor torque (N m, from the current), slope ``h`` (N m/s, > 0) and direction (+1/-1)."""

    t: np.ndarray
    theta: np.ndarray
    tau: np.ndarray
    slope: float
    direction: int


@dataclass(frozen=True)
class RampResult:
    breakaway_t: float
    static: float  # tau_s, N m (magnitude)
    slope_a: float  # a, rad/s^2
    intercept_t: float  # b/a, s
    coulomb: float  # tau_c
    viscous_total: float  # c_v = h / a
    n_sliding: int


@dataclass(frozen=True)
class FrictionEstimate:
    static_nm: float
    coulomb_nm: float
    viscous_total_nms: float  # tau_v + B_r
    per_ramp: tuple[RampResult, ...] = ()
    n_samples: int = 0


MOVE_COUNTS = 4  # sustained motion: angle beyond this many encoder counts from rest ...
SUSTAIN_S = 0.05  # ... and still moving away SUSTAIN_S later


def breakaway_index(ramp: Ramp, counts_per_rev: int) -> int:
    """First sample of sustained motion in the ramp's direction (the end of sticking)."""
    step = 2.0 * np.pi / counts_per_rev
    d = ramp.direction * (ramp.theta - ramp.theta[0])
    moved = np.flatnonzero(d > MOVE_COUNTS * step)
    if len(moved) == 0:
        raise FitFailed("no breakaway: the ramp never moved the joint")
    dt = float(np.median(np.diff(ramp.t)))
    k = int(moved[0])
    # back to the last sample still at rest (within one count): that is where sticking ended
    rest = np.flatnonzero(d[:k] <= step)
    k0 = int(rest[-1]) if len(rest) else k
    ks = min(len(d) - 1, k + int(SUSTAIN_S / dt))
    if d[ks] <= d[k]:
        raise FitFailed("no sustained motion after breakaway")
    return k0


def _ramp_torque_line(ramp: Ramp, end: int) -> np.ndarray:
    """Measured torque smoothed by a straight line over the ramp (current noise ~0.03 N m)."""
    p = np.polyfit(ramp.t[:end], ramp.tau[:end], 1)
    return np.polyval(p, ramp.t)


def paper_ramp(ramp: Ramp, counts_per_rev: int, robot_inertia: float, min_sliding: int = 200) -> RampResult:
    """Paper method on one ramp (see module docstring)."""
    kb = breakaway_index(ramp, counts_per_rev)
    tau_line = _ramp_torque_line(ramp, len(ramp.t))
    static = abs(float(tau_line[kb]))
    dt = float(np.median(np.diff(ramp.t)))
    k1 = kb + int(0.1 / dt)  # let the breakaway transient (I / c_v ~ 15 ms) die out
    sl = slice(k1, len(ramp.t))
    n = len(ramp.t) - k1
    if n < min_sliding:
        raise FitFailed(f"too few sliding samples ({max(n, 0)} < {min_sliding}) for the friction regression")
    t = ramp.t[sl]
    th = ramp.direction * ramp.theta[sl]
    p2, p1, _ = np.polyfit(t, th, 2)
    a = 2.0 * p2
    if a <= 0:
        raise FitFailed(f"non-physical friction regression: velocity slope {a:.3g} <= 0")
    t0 = -p1 / a  # b/a: where the velocity line crosses the time axis
    h = ramp.slope
    coulomb = h * t0 - robot_inertia * a
    return RampResult(float(ramp.t[kb]), static, float(a), float(t0), float(coulomb), float(h / a), n)


def paper_estimate(ramps: list[Ramp], counts_per_rev: int, robot_inertia: float) -> FrictionEstimate:
    """Mean over ramps (both directions, all slopes) of the per-ramp paper estimates."""
    res = [paper_ramp(r, counts_per_rev, robot_inertia) for r in ramps]
    if not res:
        raise FitFailed("no ramps")
    est = FrictionEstimate(
        float(np.mean([r.static for r in res])),
        float(np.mean([r.coulomb for r in res])),
        float(np.mean([r.viscous_total for r in res])),
        tuple(res),
        sum(r.n_sliding for r in res),
    )
    _check(est)
    return est


def _check(est: FrictionEstimate) -> None:
    if est.coulomb_nm <= 0 or est.viscous_total_nms <= 0:
        raise FitFailed(f"non-physical friction: tau_c {est.coulomb_nm:.3g}, c_v {est.viscous_total_nms:.3g}")
    if est.static_nm < est.coulomb_nm:
        raise FitFailed(f"non-physical friction: tau_s {est.static_nm:.3g} < tau_c {est.coulomb_nm:.3g}")


def direct_estimate(
    ramps: list[Ramp], counts_per_rev: int, robot_inertia: float, min_sliding: int = 500
) -> FrictionEstimate:
    """LS of ``tau_r - I th''`` on ``[sgn(th'), th']`` over sliding samples (Eq. 4 sliding branch).

    tau_s is the breakaway torque as in the paper (the sliding branch does not contain it).
    """
    rows, rhs, statics = [], [], []
    for r in ramps:
        kb = breakaway_index(r, counts_per_rev)
        tau_line = _ramp_torque_line(r, len(r.t))
        statics.append(abs(float(tau_line[kb])))
        dt = float(np.median(np.diff(r.t)))
        win = max(5, int(0.025 / dt) | 1)
        if len(r.t) - kb < win + 10:
            continue
        v = savgol_filter(r.theta, win, 2, deriv=1, delta=dt)
        acc = savgol_filter(r.theta, win, 2, deriv=2, delta=dt)
        tau_s = savgol_filter(r.tau, win, 2)
        sel = np.zeros(len(r.t), bool)
        sel[kb + int(0.02 / dt) : len(r.t) - win] = True
        sel &= np.abs(v) > 0.2
        rows.append(np.column_stack([np.sign(v[sel]), v[sel]]))
        rhs.append(tau_s[sel] - robot_inertia * acc[sel])
    n = sum(len(x) for x in rhs)
    if n < min_sliding:
        raise FitFailed(f"too few sliding samples ({n} < {min_sliding}) for the direct friction fit")
    a = np.concatenate(rows)
    b = np.concatenate(rhs)
    (coulomb, viscous), *_ = np.linalg.lstsq(a, b, rcond=None)
    est = FrictionEstimate(float(np.mean(statics)), float(coulomb), float(viscous), (), n)
    _check(est)
    return est


def synthetic_ramp(
    slope: float,
    direction: int,
    *,
    static: float,
    coulomb: float,
    viscous: float,
    inertia: float,
    theta_max: float,
    fs: float = DEFAULT_RATE_HZ,
    counts_per_rev: int = 1 << 16,
    theta0: float = 0.0,
    substeps: int = 8,
) -> Ramp:
    """Eq. 5 ramp on an Eq. 4 joint (Karnopp stick-slip), quantised encoder (tests without the emulator)."""
    h = 1.0 / fs / substeps
    q = 2.0 * np.pi / counts_per_rev
    th, v, t = theta0, 0.0, 0.0
    ts, ths, taus = [], [], []
    stuck = True
    while direction * (th - theta0) < theta_max and t < 120.0:
        tau = direction * slope * t
        for _ in range(substeps):
            if stuck:
                if abs(tau) <= static:
                    continue
                stuck = False
                f = coulomb * np.sign(tau)
            else:
                f = coulomb * np.sign(v) + viscous * v
            v += (tau - f) / inertia * h
            th += v * h
        t += 1.0 / fs
        ts.append(t)
        ths.append(np.round(th / q) * q)
        taus.append(tau)
    return Ramp(np.array(ts), np.array(ths), np.array(taus), slope, direction)
