"""Command sources for the daemon's identification hook (:class:`~anklebot_hil.loop.ports.CommandSource`).

Hot-loop code: floats only, arrays preallocated at construction, no I/O. Both sources' requests pass the
shutdown ramp and the safety supervisor like the controller's.

* :class:`TorqueRamps` - open-loop torque mode (no impedance control), paper Eq. 5: ``tau_r = h t`` until
  the angle reaches ``theta_max`` in the ramp's direction, then zero for ``hold_s``; the next ramp of the
  schedule starts from where the joint stopped. Optional gravity feed-forward.
* :class:`RandomTorque` - additive random torque perturbation on top of the impedance controller
  (paper Section 2.3.1) plus friction compensation with the given (identified) Coulomb torque.
"""

from __future__ import annotations

import math

import numpy as np


class TorqueRamps:
    """Eq. 5 ramps ``[(slope h N m/s, direction +-1), ...]``; ``events`` lists (t0, t1, h, dir) per ramp."""

    def __init__(
        self,
        schedule: list[tuple[float, int]],
        theta_max: float,
        torque_limit: float,
        hold_s: float = 0.5,
        gravity_mgx: float = 0.0,
    ) -> None:
        self.schedule = list(schedule)
        self.theta_max = theta_max
        self.limit = torque_limit
        self.hold_s = hold_s
        self.mgx = gravity_mgx
        self.events: list[tuple[float, float, float, int]] = []
        self.timeouts = 0
        self._i = 0
        self._ramping = False
        self._t0 = 0.0
        self._hold_until = hold_s  # settle first
        self.done = not self.schedule

    def command(
        self, te: float, theta: float, dtheta: float, tau_req: float, tau_ff: float
    ) -> tuple[float, float]:
        ff = self.mgx * math.cos(theta) if self.mgx else 0.0
        if self.done:
            return ff, ff
        if not self._ramping:
            if te < self._hold_until:
                return ff, ff
            self._ramping = True
            self._t0 = te
        h, d = self.schedule[self._i]
        tau = d * h * (te - self._t0)
        if d * theta >= self.theta_max or abs(tau) >= self.limit:
            if abs(tau) >= self.limit:
                self.timeouts += 1
            self.events.append((self._t0, te, h, d))
            self._ramping = False
            self._hold_until = te + self.hold_s
            self._i += 1
            self.done = self._i >= len(self.schedule)
            return ff, ff
        return tau + ff, ff

    @staticmethod
    def duration_bound(schedule: list[tuple[float, int]], torque_limit: float, hold_s: float) -> float:
        """Upper bound of the run time (every ramp timing out at the torque limit)."""
        return hold_s + sum(torque_limit / h + hold_s for h, _ in schedule)


class RandomTorque:
    """``tau_req + u[k] + tau_c,hat * c(theta', u)`` with ``u`` a precomputed perturbation at the loop rate.

    Friction compensation ``c``: the sign of the latest encoder step (one period old; the low-passed
    velocity lags ~5 ms, and a Coulomb compensation pushing the old way after each reversal of a 100 Hz
    perturbation is a large non-linearity); when the encoder has not moved for ``still_periods``, the
    sign of the torque being commanded, so a stuck joint breaks away at ~``tau_s - tau_c`` instead of
    ``tau_s`` (the daemon cannot see the foot's spring torque; the command is its best guess).
    Viscous friction is left uncompensated (it lumps with the damping; the identification subtracts it).
    """

    def __init__(self, u: np.ndarray, rate_hz: float, coulomb_nm: float, still_periods: int = 10) -> None:
        self.u = np.ascontiguousarray(u, dtype=float)
        self._ul = self.u.tolist()  # plain floats for the hot loop
        self.n = len(self._ul)
        self.fs = rate_hz
        self.fc = coulomb_nm
        self.still_periods = still_periods
        self._prev = 0.0
        self._sign = 0.0
        self._still = still_periods
        self.done = False

    def command(
        self, te: float, theta: float, dtheta: float, tau_req: float, tau_ff: float
    ) -> tuple[float, float]:
        k = int(te * self.fs + 0.5)
        if k >= self.n:
            self.done = True
            return tau_req, tau_ff
        u = self._ul[k]
        tau = tau_req + u
        step = theta - self._prev
        self._prev = theta
        if step != 0.0:
            self._sign = 1.0 if step > 0.0 else -1.0
            self._still = 0
        elif self._still < self.still_periods:
            self._still += 1
        if self.fc:
            if self._still >= self.still_periods:
                cmd = tau - tau_ff
                sgn = 1.0 if cmd > 0.0 else (-1.0 if cmd < 0.0 else 0.0)
            else:
                sgn = self._sign
            comp = self.fc * sgn
            tau += comp
            tau_ff += comp
        return tau, tau_ff
