"""Impedance controller (paper Eq. 1) with optional friction/gravity feed-forward, and the
daemon-side velocity filter. Pure, float-only."""

from __future__ import annotations

import math

import numpy as np

from anklebot_hil.core.model_params import PlantParams


class ImpedanceController:
    """tau_r = K_v (theta_ref - theta) - B_v theta' + tau_ff, saturated to the actuator limit.

    Departure from the paper: Eq. 1 prints ``+ B_v theta'``; Eq. 6 (``B_hr + B_v``) needs damping,
    so the sign is negative (design notes). The feed-forward (design notes, on by default in the demo
    profiles) adds the nominal gravity torque G(theta) = m g x_cm cos(theta) and a fraction of the
    nominal Coulomb + viscous friction (Eq. 4) evaluated on the *reference* velocity, with a smooth
    sign so it cannot chatter at velocity reversals.
    """

    def __init__(self, profile: PlantParams, sign_velocity_rad_s: float = 0.02) -> None:
        c = profile.controller
        f = profile.friction
        g = profile.gravity
        self.gravity_on = c.gravity_feedforward
        self.friction_on = c.friction_feedforward
        self._mgx = g.mass_kg * g.g_m_s2 * g.com_m
        self._fc = c.friction_feedforward_fraction * f.coulomb_nm
        self._fv = c.friction_feedforward_fraction * f.viscous_nms_per_rad
        self._vs = sign_velocity_rad_s
        self.limit = profile.actuator.torque_limit_nm

    def feedforward(self, theta: float, dtheta_ref: float) -> float:
        ff = 0.0
        if self.gravity_on:
            ff += self._mgx * math.cos(theta)
        if self.friction_on:
            ff += self._fc * math.tanh(dtheta_ref / self._vs) + self._fv * dtheta_ref
        return ff

    def torque(
        self, theta_ref: float, dtheta_ref: float, theta: float, dtheta: float, kv: float, bv: float
    ) -> tuple[float, float]:
        """(saturated command, feed-forward part) in N m."""
        ff = self.feedforward(theta, dtheta_ref)
        tau = kv * (theta_ref - theta) - bv * dtheta + ff
        lim = self.limit
        return (lim if tau > lim else (-lim if tau < -lim else tau)), ff


def butter2_lowpass(wn: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """``(b, a)`` of the 2nd-order digital Butterworth low-pass at ``wn`` (fraction of Nyquist).

    scipy's own steps for ``scipy.signal.butter(2, wn)`` (prototype poles, pre-warped ``lp2lp``,
    bilinear transform, ``poly``) in the same operation order, so the coefficients are bit-identical
    to it (``tests/core/test_velocity_periods.py`` compares 2 000 cut-offs). Written out because importing
    ``scipy.signal`` (it pulls in ``scipy.stats``) costs ~1.5 s of CPU at every daemon start.
    """
    if not 0.0 < wn < 1.0:
        raise ValueError(f"wn must be in (0, 1), got {wn}")
    fs2 = 4.0  # 2 fs with scipy's normalised fs = 2
    warped = fs2 * np.tan(np.pi * wn / 2.0)
    p = -np.exp(1j * np.pi * np.arange(-1.0, 2.0, 2.0) / 4) * warped  # buttap(2) poles, lp2lp
    k = 1.0 * warped**2
    p_z = (fs2 + p) / (fs2 - p)
    k_z = k * np.real(1.0 / np.prod(fs2 - p))
    b = k_z * np.poly(-np.ones(2))
    a = np.real(np.poly(p_z))
    return (float(b[0]), float(b[1]), float(b[2])), (float(a[0]), float(a[1]), float(a[2]))


class VelocityFilter:
    """theta' by backward difference followed by a 2nd-order Butterworth low-pass (default 50 Hz).

    Coefficients are designed once (:func:`butter2_lowpass`, equal to ``scipy.signal.butter(2, wn)``,
    checked in the tests); the per-sample update is a plain-float biquad.
    """

    def __init__(self, ts: float, cutoff_hz: float = 50.0) -> None:
        nyq = 0.5 / ts
        wn = min(cutoff_hz / nyq, 0.99)
        (self._b0, self._b1, self._b2), (_, self._a1, self._a2) = butter2_lowpass(wn)
        self.ts = ts
        self.reset(0.0)

    def reset(self, theta: float) -> None:
        self._prev = theta
        self._x1 = self._x2 = self._y1 = self._y2 = 0.0
        self._primed = False
        self.value = 0.0

    def update(self, theta: float, periods: int = 1) -> float:
        """New encoder sample ``periods`` loop periods after the previous one (1 when none was missed).

        Call it only when a new sample arrived: a missed sample is bridged by the difference over the
        real elapsed time instead of a zero followed by a spike. ``periods < 1`` (no elapsed time) is a
        repeat of the previous sample: the filter holds its output instead of dividing by zero.
        """
        if periods < 1:
            return self.value
        if not self._primed:
            self._prev = theta
            self._primed = True
        x = (theta - self._prev) / (self.ts * periods)
        self._prev = theta
        y = (
            self._b0 * x
            + self._b1 * self._x1
            + self._b2 * self._x2
            - self._a1 * self._y1
            - self._a2 * self._y2
        )
        self._x2, self._x1 = self._x1, x
        self._y2, self._y1 = self._y1, y
        self.value = y  # held while no new sample arrives (daemon: encoder not fresh)
        return y
