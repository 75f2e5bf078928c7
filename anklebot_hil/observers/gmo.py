"""Generalized momentum observer, GMO (paper Section 2.4.1, Eqs. 7-10), discrete residual form.

With ``p = I dtheta`` and ``tau_bar`` the known torque (:meth:`NominalModel.known_torque`),
Eq. 7 reads ``p' = tau_bar + d``. The observer (Eq. 8) integrates ``p_hat' = tau_bar + r`` with the
residual ``r = K_I (p - p_hat)`` (Eq. 9), so ``r(s) = K_I / (s + K_I) d(s)`` (Eq. 10): a first-order
low-pass of the disturbance with cut-off K_I (default 4 rad/s).

Discrete form, per cycle k (forward Euler over ``ts``)::

    p_k       = I dtheta_k
    r_k       = K_I (p_k - p_hat_k)                 -> d_hat_k
    p_hat_k+1 = p_hat_k + ts (tau_bar_k + r_k)

with ``p_hat_0 = p_0`` (so ``r_0 = 0``). On an exact forward-Euler model a constant step ``d``
gives ``r_k = d (1 - (1 - K_I ts)^k)``, i.e. ``1 - exp(-K_I t)`` to O(K_I^2 ts t).

Sign: the paper's ``tau_h`` enters Eq. 7 with ``+``; so does our ``d`` ("positive = torque on the
robot in +theta"), hence ``r`` is published as is.
"""

from __future__ import annotations

from anklebot_hil.core.model import NominalModel
from anklebot_hil.observers.base import KnownTorqueObserver, ModelConsts, ObserverParams


class GMO(KnownTorqueObserver):
    """Generalized momentum observer (Eqs. 7-10). Plain floats only; no numpy on the hot path."""

    name = "gmo"

    def _check_params(self, params: ObserverParams) -> None:
        if params.gmo_k_i * self.ts >= 1.0:
            raise ValueError(
                f"gmo_k_i * ts = {params.gmo_k_i * self.ts:g} must be < 1 for a monotone residual"
            )

    def _build(self, model: NominalModel, params: ObserverParams) -> ModelConsts:
        return ModelConsts.of(model)

    def _on_model(self, old: ModelConsts | None, new: ModelConsts) -> None:
        c = new
        self._i = c.inertia
        self._b = c.damping
        self._k = c.stiffness
        self.consts = c
        self._k_i = self.params.gmo_k_i
        if old is not None and old.inertia != new.inertia and not self._fresh:
            # momentum units change with the inertia (user change): shift p_hat so that the
            # residual r = K_I (I dtheta - p_hat) is continuous at the last velocity (bumpless)
            self._p_hat += (new.inertia - old.inertia) * self._dtheta_last

    def reset(self) -> None:
        self._p_hat = 0.0
        self._dtheta_last = 0.0
        self._fresh = True
        self.d_hat = 0.0

    def update_known(self, theta: float, dtheta: float, tau_r: float, g: float, f: float) -> float:
        p = self._i * dtheta
        if self._fresh:
            self._p_hat = p
            self._fresh = False
        r = self._k_i * (p - self._p_hat)
        # tau_bar, as NominalModel.known_torque (same operation order, bit-identical)
        tau_bar = tau_r - self._b * dtheta - self._k * theta - g - f
        self._p_hat += self.ts * (tau_bar + r)
        self._dtheta_last = dtheta
        self.d_hat = r
        return r
