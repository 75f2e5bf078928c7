"""Kalman filter augmented with a sinusoidal disturbance model, KF (Section 2.4.2, Eqs. 11-12, 18-20).

State ``x = [dtheta, theta, x_d]`` of size ``2 + 2 n_d``; ``x_d = [d^(2n_d-1), ..., d', d]`` is the
companion-form state of the disturbance, whose characteristic polynomial is
``prod_n (s^2 + omega_n^2)`` (Eq. 18 for n_d = 1; Eqs. 19-20 for n_d = 3, where the first row is
``[0, -D1, 0, -D2, 0, -D3]``). The disturbance estimate is the last state, ``d = x_d[-1]``.

Continuous model (Eq. 11, with B and K in ``A_c``; gravity and friction in the input, as the paper
says)::

    dtheta' = (-B dtheta - K theta + u + d) / I,   u = tau_r - G(theta) - tau_f(dtheta)
    theta'  = dtheta
    x_d'    = A_d x_d

Measurement (Eq. 12): ``y = [dtheta, theta] = H x``, ``H = [I_2 0]``. Discretised as the paper does,
``F = I + A_c ts``, ``B_k = ts B_c``; ``Q = kf_q I_(2+2n_d)``, ``R = kf_r I_2`` (defaults 0.1, 0.001).

Departures from the printed paper (design notes):

* Sign: Eq. 11 prints ``-1/I_hr`` for the disturbance column of the first row, which contradicts
  Eq. 3 (``tau_h`` enters with ``+``). Here the disturbance state is ``+d`` with ``d`` "positive =
  torque on the robot in +theta", so the column is ``+1/I``; the estimate needs no sign flip.
* Sizes: the paper's ``Q = 0.1 I_4 / I_10`` and ``R = 0.001 I_4 / I_10`` do not match its own
  matrices; the state has ``2 + 2 n_d`` entries (4 or 8) and two quantities are measured, so
  ``R`` is 2 x 2.
* ``B_c`` (garbled in print) is the column ``[1/I, 0, ..., 0]'`` acting on the scalar input ``u``.

Numerics of the companion form: the polynomial is built by exact convolution of the factors
``s^2 + omega_n^2`` (D1..D3 of Eq. 20 for n_d = 3). Table 1's gait component with
f = 0.000027 Hz (omega ~ 1.7e-4 rad/s, D3 ~ 7e-7) is kept as data: it makes the model contain a
near-double-integrator (an offset and a slow ramp), which stays observable through ``dtheta``; the
steady-state gain is taken from the DARE with a residual check and an iterated-Riccati fallback
(:func:`~anklebot_hil.observers.base.steady_state_gain`), and the tests check the fast path
against the full filterpy recursion for the gait frequencies.

Fast path: the steady-state gain ``K`` makes the filter an LTI map; with ``v = [x_prior; u; y]``
one preallocated matrix-vector product gives both the next prior and the corrected estimate::

    [x_prior_next; d_hat] = [[F (I - K H), B_k, F K], [c (I - K H), 0, c K]] v

(``c`` selects ``d``), which is exactly filterpy's ``update(y)`` then ``predict(u)`` with ``K``
fixed. The full covariance recursion (``fast_path = False``) runs filterpy's ``KalmanFilter``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping, Sequence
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

#: ``v[n:n + 3] = (u, dtheta, theta)`` of the fast path in one C call (three numpy item stores cost
#: about 1.6x as many instructions); the same doubles, native float64 as the array
_STORE_INPUTS = struct.Struct("=3d").pack_into


def disturbance_companion(omegas: Sequence[float]) -> np.ndarray:
    """``A_d`` (2 n_d x 2 n_d) in companion form for the angular frequencies ``omegas`` (Eqs. 18-20)."""
    om = [float(w) for w in omegas]
    if not om:
        raise ValueError("need at least one disturbance frequency (n_d >= 1)")
    for w in om:
        if not (math.isfinite(w) and w >= 0.0):
            raise ValueError(f"disturbance frequencies must be finite and >= 0 rad/s, got {w!r}")
    poly = np.array([1.0])
    for w in om:
        poly = np.convolve(poly, np.array([1.0, 0.0, w * w]))
    m = 2 * len(om)
    a = np.zeros((m, m))
    a[0, :] = -poly[1:]
    a[1:, :-1] = np.eye(m - 1)
    return a


@dataclass(frozen=True, slots=True)
class KFSinePlan:
    """Everything precomputed for one nominal model."""

    consts: ModelConsts
    F: np.ndarray  # (n, n) A_k = I + A_c ts
    B: np.ndarray  # (n, 1) B_k = ts B_c
    H: np.ndarray  # (2, n)
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray  # steady-state prior covariance (DARE)
    K: np.ndarray  # (n, 2) steady-state gain
    G: np.ndarray  # (n + 1, n + 3) fast-path map, see module docstring


def kf_sine_matrices(
    model: NominalModel, omegas: Sequence[float], ts: float, q: float, r: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Discrete ``(F, B_k, H, Q, R)`` of Eqs. 11-12 (with the departures in the module docstring)."""
    ad = disturbance_companion(omegas)
    m = ad.shape[0]
    n = 2 + m
    inv_i = 1.0 / model.inertia
    ac = np.zeros((n, n))
    ac[0, 0] = -model.damping * inv_i
    ac[0, 1] = -model.stiffness * inv_i
    ac[0, n - 1] = inv_i  # +1/I: the disturbance state carries +d (paper prints -1/I)
    ac[1, 0] = 1.0
    ac[2:, 2:] = ad
    bc = np.zeros((n, 1))
    bc[0, 0] = inv_i
    F = np.eye(n) + ac * ts
    B = bc * ts
    H = np.zeros((2, n))
    H[0, 0] = 1.0
    H[1, 1] = 1.0
    return F, B, H, q * np.eye(n), r * np.eye(2)


class KFSine(LazyFilterpy, KnownTorqueObserver):
    """KF with a sinusoidal disturbance model (Eqs. 11-12, 18-20); ``omegas`` in rad/s."""

    name = "kf"

    def __init__(
        self,
        model: NominalModel,
        params: ObserverParams | None,
        ts: float,
        omegas: Sequence[float] = (2.0 * math.pi * 0.25,),
        models: Iterable[NominalModel] | Mapping[Any, NominalModel] = (),
    ) -> None:
        self.omegas = tuple(float(w) for w in omegas)
        disturbance_companion(self.omegas)  # validate
        self.n = 2 + 2 * len(self.omegas)
        n = self.n
        self._v = np.zeros(n + 3)  # [x_prior; u; dtheta; theta]
        self._w = np.zeros(n + 3)
        self._v_head = self._v[: n + 1]
        self._w_head = self._w[: n + 1]
        self._inputs_at = 8 * n  # byte offset of u in v (float64)
        self._kf_dims = (n, 2)
        self._z = np.zeros((2, 1))
        super().__init__(model, params, ts, models)

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["omegas_rad_s"] = list(self.omegas)
        return d

    def _build(self, model: NominalModel, params: ObserverParams) -> KFSinePlan:
        F, B, H, Q, R = kf_sine_matrices(model, self.omegas, self.ts, params.kf_q, params.kf_r)
        P, K = steady_state_gain(F, H, Q, R)
        n = self.n
        ikh = np.eye(n) - K @ H
        G = np.zeros((n + 1, n + 3))
        G[:n, :n] = F @ ikh
        G[:n, n] = B[:, 0]
        G[:n, n + 1 :] = F @ K
        G[n, :n] = ikh[n - 1, :]
        G[n, n + 1 :] = K[n - 1, :]
        for a in (F, B, H, Q, R, P, K, G):
            a.setflags(write=False)
        return KFSinePlan(ModelConsts.of(model), F, B, H, Q, R, P, K, G)

    def _on_model(self, old: KFSinePlan | None, new: KFSinePlan) -> None:
        self.consts = new.consts
        self._G = new.G
        if self._kf_built is not None:
            share_matrices(self._kf_built, new)

    def _on_params(self) -> None:
        fast = self.params.fast_path
        if fast == self._fast_state:
            return
        n = self.n
        if fast:  # full -> fast: carry the prior over
            self._v[:n] = self._kf.x[:, 0]
        else:  # fast -> full: prior and the steady-state prior covariance
            self._kf.x = self._v[:n].reshape(n, 1).copy()
            self._kf.P = self._plan.P.copy()
        self._fast_state: bool = fast

    def reset(self) -> None:
        self._v[:] = 0.0
        self._w[:] = 0.0
        if self._kf_built is not None:
            self._reset_kf(self._kf_built)
        self._fresh = True
        self._fast_state = self.params.fast_path
        self.d_hat = 0.0

    def _reset_kf(self, kf: Any) -> None:
        kf.x = np.zeros((self.n, 1))
        kf.P = self._plan.P.copy() if self.p0 is None else np.eye(self.n) * self.p0

    @property
    def state(self) -> np.ndarray:
        """Copy of the prior state ``[dtheta, theta, x_d]`` for the next cycle."""
        return self._v[: self.n].copy() if self._fast_state else self._kf.x[:, 0].copy()

    def update_known(self, theta: float, dtheta: float, tau_r: float, g: float, f: float) -> float:
        u = tau_r - g - f
        n = self.n
        if self._fast_state:
            v = self._v
            if self._fresh:
                v[0] = dtheta
                v[1] = theta
                self._fresh = False
            _STORE_INPUTS(v, self._inputs_at, u, dtheta, theta)  # type: ignore[arg-type]  # an ndarray is a buffer
            w_head = self._w_head
            self._G.dot(v, out=w_head)  # the method: np.dot's dispatch costs more than the product
            d = w_head.item(n)
            # swap the ping-pong buffers: w holds the next prior
            self._v, self._w = self._w, v
            self._v_head, self._w_head = w_head, self._v_head
        else:
            kf = self._kf
            if self._fresh:
                kf.x[0, 0] = dtheta
                kf.x[1, 0] = theta
                self._fresh = False
            z = self._z
            z[0, 0] = dtheta
            z[1, 0] = theta
            kf.update(z)
            d = float(kf.x[n - 1, 0])
            kf.predict(u=u)
        self.d_hat = d
        return d
