"""Kalman filter on the generalized momentum, KF-M (Section 2.4.3, Eqs. 13-15).

State ``x = [p, d]`` with ``p = I dtheta``; input ``u = tau_bar`` (:meth:`NominalModel.known_torque`);
measurement ``p = I dtheta``::

    p' = u + d,   d' = A_d d + w_d,   y = [1 0] x + v

Discretised as the paper does: ``F = I + A_c ts = [[1, ts], [0, 1 + A_d ts]]``, ``B_k = [ts, 0]'``;
``Q = kfm_q I_2`` (1e-4), ``R = kfm_r`` (1e-5, scalar), ``A_d = kfm_a_d`` (0: random walk).

Departures from the printed paper (design notes):

* Sign: Eq. 14 prints ``A_c = [[0, -1], [0, A_d]]``, i.e. ``p' = tau_bar - tau_d``, which contradicts
  Eq. 7 (``p' = tau_bar + tau_h``). Here the state is ``+d`` ("positive = torque on the robot in
  +theta"), so ``A_c[0, 1] = +1`` and the estimate needs no sign flip.
* ``R``: ``p`` is scalar, so ``R`` is 1 x 1 (the paper's ``1e-5 I_2`` is a typo).

With the default Q and R the steady-state filter has a time constant of about 1 s, the lag the
paper reports for KF-M. The gain does not depend on the model (only ``u`` and ``p`` do).
Fast path: the steady-state gain in unrolled float arithmetic (no numpy); full path: filterpy.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from anklebot_hil.core.model import NominalModel
from anklebot_hil.observers.base import (
    KnownTorqueObserver,
    LazyFilterpy,
    ModelConsts,
    ObserverParams,
    share_matrices,
    steady_state_gain,
)


def kf_momentum_matrices(
    ts: float, q: float, r: float, a_d: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Discrete ``(F, B_k, H, Q, R)`` of Eqs. 14-15 (with the sign in the module docstring)."""
    ac = np.array([[0.0, 1.0], [0.0, a_d]])  # +1: the state carries +d (paper prints -1)
    F = np.eye(2) + ac * ts
    B = np.array([[ts], [0.0]])
    H = np.array([[1.0, 0.0]])
    return F, B, H, q * np.eye(2), np.array([[r]])


@dataclass(frozen=True, slots=True)
class KFMomentumPlan:
    consts: ModelConsts
    F: np.ndarray
    B: np.ndarray
    H: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray  # steady-state prior covariance
    K: np.ndarray  # (2, 1) steady-state gain


class KFMomentum(LazyFilterpy, KnownTorqueObserver):
    """KF-M (Eqs. 13-15)."""

    name = "kfm"

    def __init__(
        self,
        model: NominalModel,
        params: ObserverParams | None,
        ts: float,
        models: Iterable[NominalModel] | Mapping[Any, NominalModel] = (),
    ) -> None:
        self._kf_dims = (2, 1)
        self._z = np.zeros((1, 1))
        super().__init__(model, params, ts, models)

    def _build(self, model: NominalModel, params: ObserverParams) -> KFMomentumPlan:
        F, B, H, Q, R = kf_momentum_matrices(self.ts, params.kfm_q, params.kfm_r, params.kfm_a_d)
        P, K = steady_state_gain(F, H, Q, R)
        for a in (F, B, H, Q, R, P, K):
            a.setflags(write=False)
        return KFMomentumPlan(ModelConsts.of(model), F, B, H, Q, R, P, K)

    def _on_model(self, old: KFMomentumPlan | None, new: KFMomentumPlan) -> None:
        self.consts = new.consts
        self._k0 = float(new.K[0, 0])
        self._k1 = float(new.K[1, 0])
        self._f11 = float(new.F[1, 1])
        kf = self._kf_built
        if kf is not None:
            share_matrices(kf, new)
        if old is not None and old.consts.inertia != new.consts.inertia:
            ratio = new.consts.inertia / old.consts.inertia  # p is in momentum units of the model
            self._p *= ratio
            if kf is not None:
                kf.x[0, 0] *= ratio
                kf.P[0, :] *= ratio
                kf.P[:, 0] *= ratio

    def _on_params(self) -> None:
        fast = self.params.fast_path
        if fast == self._fast_state:
            return
        if fast:
            self._p: float = float(self._kf.x[0, 0])
            self._d = float(self._kf.x[1, 0])
        else:
            self._kf.x = np.array([[self._p], [self._d]])
            self._kf.P = self._plan.P.copy()
        self._fast_state: bool = fast

    def reset(self) -> None:
        self._p = 0.0  # prior p for this cycle
        self._d = 0.0  # prior d for this cycle
        if self._kf_built is not None:
            self._reset_kf(self._kf_built)
        self._fresh = True
        self._fast_state = self.params.fast_path
        self.d_hat = 0.0

    def _reset_kf(self, kf: Any) -> None:
        kf.x = np.zeros((2, 1))
        kf.P = self._plan.P.copy() if self.p0 is None else np.eye(2) * self.p0

    @property
    def state(self) -> np.ndarray:
        """Copy of the prior state ``[p, d]`` for the next cycle."""
        if self._fast_state:
            return np.array([self._p, self._d])
        return self._kf.x[:, 0].copy()

    def update_known(self, theta: float, dtheta: float, tau_r: float, g: float, f: float) -> float:
        c = self.consts
        p_meas = c.inertia * dtheta
        # u = tau_bar, as NominalModel.known_torque (same operation order, bit-identical)
        u = tau_r - c.damping * dtheta - c.stiffness * theta - g - f
        ts = self.ts
        if self._fast_state:
            if self._fresh:
                self._p = p_meas
                self._d = 0.0
                self._fresh = False
            innov = p_meas - self._p
            p = self._p + self._k0 * innov
            d = self._d + self._k1 * innov
            self._p = p + ts * d + ts * u
            self._d = self._f11 * d
        else:
            kf = self._kf
            if self._fresh:
                kf.x[0, 0] = p_meas
                kf.x[1, 0] = 0.0
                self._fresh = False
            z = self._z
            z[0, 0] = p_meas
            kf.update(z)
            d = float(kf.x[1, 0])
            kf.predict(u=u)
        self.d_hat = d
        return d
