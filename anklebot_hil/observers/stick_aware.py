"""Stick-aware Kalman filter, SAKF: a fourth observer that sees through stiction (not in the paper).

Why: Eq. 4 says that while the robot sticks (``|dtheta| <= delta`` and the applied torque below
``tau_s``) friction balances whatever acts on it, so the momentum carries *no information* about the
disturbance. The paper's three observers still update on it: GMO and KF-M see ``p`` constant and
collapse towards ``d = 0``, the KF's velocity innovation is zero. On the emulator the robot sticks
for roughly a third of every passive cycle, which is where most of their error comes from.

What it does (one algorithm for both nominal models):

* **Lumped model, always.** The filter runs on the lumped Eq. 3 of the current user and mode (the
  *active* model: ``I_hr, B_hr, K_hr, G``, friction), whose disturbance is the active torque
  ``tau_a``. State ``x = [p, x_d]`` with the momentum ``p = I_hr dtheta`` (measured) and the
  companion-form state ``x_d`` of a disturbance with the trajectory's frequencies (Eqs. 18-20, as
  the KF) times one extra ``s`` (a bias), so ``tau_a = c x_d`` follows the slow offset and the
  sinusoids without lag at the trajectory's frequencies.
* **No update while stuck.** When Eq. 4 says "stuck" (``|dtheta| <= delta`` and
  ``|tau_bar_nf + d_hat| < tau_s``, where ``tau_bar_nf`` is the known torque without friction),
  the disturbance states are held (no information; predicting them with the disturbance model
  measured far worse: its derivative states carry the sliding filter's noise, cooperative NRMSE
  0.55 instead of 0.12) and ``p`` is reset to its measurement. Both gains are precomputed: two
  fixed-gain maps, chosen per cycle.
* **Set-membership clamp while stuck.** Quasi-statically, a stuck joint bounds the disturbance:
  ``|tau_bar_nf + d| <= tau_s``. The published estimate is clamped into that interval.
* **Following the reference while stuck (cooperative models only).** A patient asked to follow the
  screen moves the ankle's torque with the reference, also while the joint is stuck, where the joint
  tells nothing. While sliding, exponentially weighted moments (memory ``sakf_follow_s``) fit
  ``tau_a ~ a + g theta_ref`` (the daemon's own reference, :meth:`reference`); through a stick phase
  the held value moves by ``g (theta_ref - theta_ref at stick entry)``, then the clamp above. Measured
  (issue #14, study seed 0, Exp 1 cooperative, six users, before the Coulomb fit below): NRMSE
  0.118 -> 0.083, median lag 98 -> 9 ms; a fixed ``g = K_h`` (the equilibrium-point view) gave the
  same 0.084, the fitted ``g`` needs no assumption about the patient. Not under the passive or
  resistive models: there the patient is not asked to track, and the regression would read the
  tracking controller's correlation as intent.
* **Coulomb level learnt online (passive models only).**
  :class:`~anklebot_hil.observers.coulomb_fit.CoulombFit`: an instrumental-variable fit of the
  passive lumped model, instrumented by the reference, memory ``sakf_friction_s``; the level is used
  under every model (friction belongs to the robot). Measured (study seed 7, Exp 1, six users,
  interaction model): NRMSE passive 0.062 -> 0.044, cooperative 0.142 -> 0.101 against the
  innovation LMS used before (the emulator's true level would give 0.035 and 0.088); the passive
  median lag 74 -> 5 ms.
* **Interaction output.** On the interaction model the same filter runs on the user's lumped model
  and publishes ``tau_int = tau_a - (B_h dtheta + K_h theta + G(theta))`` (the foot side of the
  design notes' coupled system; ``I_h theta''`` is left out: it amplifies noise and is < 1 % here).
  Its reference is the load cell, like the other interaction observers; the foot's nominal impedance
  comes from the same profile entries as the active model's.

Fast path as the KF (:mod:`anklebot_hil.observers.kf_sine`): with ``v = [x_prior; u; p_meas]`` one
preallocated matrix-vector product per cycle gives the next prior and ``tau_a`` (two maps: sliding
and stuck). Steady-state gain from the DARE of the sliding model. Parameters ``sakf_q`` (process
noise of the disturbance states) and ``sakf_r`` (momentum measurement noise).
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
    INPUT_FIELDS,
    TRAJECTORY_FIELDS,
    ModelConsts,
    Observer,
    ObserverParams,
    steady_state_gain,
)
from anklebot_hil.observers.coulomb_fit import CoulombFit
from anklebot_hil.observers.kf_sine import disturbance_companion

#: ``anklebot-hil study --seed`` values the SAKF was developed and tuned on (the study report states
#: them; other seeds are an evaluation)
TUNED_ON_STUDY_SEEDS: tuple[int, ...] = (0, 7)
#: reference variance (rad^2) below which the reference has not moved enough to fit a slope on
_MIN_REF_VAR = 1e-8
#: ``v[n:n + 2] = (u, p)`` of the fast path in one C call (as the KF's); native float64 as the array
_STORE_INPUTS = struct.Struct("=2d").pack_into


@dataclass(frozen=True, slots=True)
class SAKFPlan:
    """Everything precomputed for one lumped (active) model."""

    consts: ModelConsts
    foot_damping: float  # B_h = B_hr - B_r
    G_slide: np.ndarray  # (n + 1, n + 2): [x_prior_next; tau_a] from [x_prior; u; p]
    G_stick: np.ndarray
    learn_friction: bool  # adapt the Coulomb level under this model (the passive ones: tau_a ~ 0)
    follow_reference: bool  # carry the torque-vs-reference fit through stick (the cooperative ones)


def sakf_matrices(
    model: NominalModel, omegas: Sequence[float], ts: float, q: float, r: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Discrete ``(F, B_k, H, Q, R)``: ``p' = u + tau_a``, ``x_d' = A_d x_d`` (bias + sinusoids)."""
    ad = disturbance_companion((0.0, *omegas))[1:, 1:]  # prod(s^2 + w^2) * s: drop one s of s^2
    m = ad.shape[0]
    n = 1 + m
    ac = np.zeros((n, n))
    ac[0, n - 1] = 1.0
    ac[1:, 1:] = ad
    F = np.eye(n) + ac * ts
    B = np.zeros((n, 1))
    B[0, 0] = ts
    H = np.zeros((1, n))
    H[0, 0] = 1.0
    Q = np.zeros((n, n))
    Q[1:, 1:] = q * np.eye(m)
    Q[0, 0] = q * 1e-6
    return F, B, H, Q, r * np.eye(1)


def _fast_map(F: np.ndarray, B: np.ndarray, K: np.ndarray, H: np.ndarray) -> np.ndarray:
    n = F.shape[0]
    ikh = np.eye(n) - K @ H
    g = np.zeros((n + 1, n + 2))
    g[:n, :n] = F @ ikh
    g[:n, n] = B[:, 0]
    g[:n, n + 1] = (F @ K)[:, 0]
    g[n, :n] = ikh[n - 1, :]
    g[n, n + 1] = K[n - 1, 0]
    g.setflags(write=False)
    return g


class StickAwareKF(Observer):
    """Stick-aware KF (module docstring). ``lumped`` is the active model in force for the user/mode.

    For the active kind ``model`` *is* the lumped model. For the interaction kind ``model`` is the
    robot-only model (it names the column and the friction) and :meth:`set_model` takes the lumped
    model of the current user and mode, as the active observers' :meth:`set_model` does.
    """

    name = "sakf"
    follows_user_model = True
    inputs_used = (*INPUT_FIELDS, *TRAJECTORY_FIELDS)

    def __init__(
        self,
        model: NominalModel,
        params: ObserverParams | None,
        ts: float,
        omegas: Sequence[float] = (2.0 * math.pi * 0.25,),
        models: Iterable[NominalModel] | Mapping[Any, NominalModel] = (),
        lumped: NominalModel | None = None,
        learn_friction_in: Iterable[NominalModel] = (),
        follow_in: Iterable[NominalModel] = (),
    ) -> None:
        self._learn_in = frozenset(learn_friction_in)
        self._follow_in = frozenset(follow_in)
        self._follow = False
        self._ref = 0.0
        self._dref = 0.0
        self._coulomb: CoulombFit | None = None
        self.omegas = tuple(float(w) for w in omegas)
        self.n = 2 + 2 * len(self.omegas)
        self._output_kind = model.kind
        self._robot: NominalModel | None
        if model.kind == "interaction":
            if lumped is None:
                raise ValueError("the interaction SAKF needs the user's lumped (active) model")
            self._robot = model
            start = lumped
        else:
            self._robot = None
            start = model
        self._foot_w = 0.0 if self._robot is None else 1.0
        n = self.n
        self._v = np.zeros(n + 2)
        self._w = np.zeros(n + 2)
        self._w_head = self._w[: n + 1]
        self._v_head = self._v[: n + 1]
        self._inputs_at = 8 * n  # byte offset of u in v (float64)
        super().__init__(start, params, ts, models)

    @property
    def kind(self) -> str:
        return self._output_kind

    @property
    def column(self) -> str:
        return f"est_{self.name}_{'int' if self._output_kind == 'interaction' else 'act'}_nm"

    def describe(self) -> dict[str, Any]:
        d = super().describe()
        d["model"]["kind"] = self._output_kind
        d["lumped_model"] = {
            "inertia": self.model.inertia,
            "damping": self.model.damping,
            "stiffness": self.model.stiffness,
            "gravity_mgx": self.model.gravity_mgx,
        }
        d["omegas_rad_s"] = list(self.omegas)
        return d

    def _build(self, model: NominalModel, params: ObserverParams) -> SAKFPlan:
        F, B, H, Q, R = sakf_matrices(model, self.omegas, self.ts, params.sakf_q, params.sakf_r)
        _, K = steady_state_gain(F, H, Q, R)
        k_stick = np.zeros_like(K)
        k_stick[0, 0] = 1.0  # p from its measurement, nothing learnt about the disturbance
        robot = self._robot
        b_h = model.damping - robot.damping if robot is not None else 0.0
        f_stick = np.eye(F.shape[0])  # stuck: hold the disturbance states (no information, no drift)
        f_stick[0, :] = F[0, :]
        return SAKFPlan(
            ModelConsts.of(model),
            b_h,
            _fast_map(F, B, K, H),
            _fast_map(f_stick, B, k_stick, H),
            model in self._learn_in,
            model in self._follow_in,
        )

    def _on_model(self, old: SAKFPlan | None, new: SAKFPlan) -> None:
        c = new.consts
        self.consts = c
        self._plan_g = (new.G_slide, new.G_stick)
        self._b_h = new.foot_damping
        self._hold_alpha = self.ts / (self.params.sakf_hold_s + self.ts)
        self._dc_max = 0.5 * c.coulomb_nm
        self._learn = new.learn_friction and self.params.sakf_friction_s > 0.0
        key = (c.inertia, c.gravity_mgx, self.params.sakf_friction_s)
        if self._learn and (self._coulomb is None or self._coulomb.key != key):
            # another user's passive model, or a new memory: the fit starts from its own data
            self._coulomb = CoulombFit(self.ts, self.params.sakf_friction_s, c.inertia, c.gravity_mgx)
        follow_s = self.params.sakf_follow_s
        follow = new.follow_reference and follow_s > 0.0
        if follow and not self._follow:
            self._forget_follow()  # a new cooperative segment: the fit starts from its own data
        self._follow = follow
        self._follow_a = self.ts / follow_s if follow else 0.0
        if old is not None and old.consts.inertia != c.inertia and not self._fresh:
            self._v[0] *= c.inertia / old.consts.inertia  # momentum in the new inertia (bumpless)

    def reset(self) -> None:
        self._v[:] = 0.0
        self._w[:] = 0.0
        self._fresh = True
        self.d_hat = 0.0
        self._tau_a = 0.0
        self._held = 0.0
        self._dc = 0.0
        self._was_stuck = False
        self._ref0 = 0.0
        self._g = 0.0
        self._forget_follow()
        if self._coulomb is not None:
            self._coulomb.reset()

    def _forget_follow(self) -> None:
        # exponentially weighted moments of (theta_ref, tau_a) and their total weight
        self._mw = self._mr = self._mt = self._mrr = self._mrt = 0.0

    def reference(self, theta_ref: float, dtheta_ref: float) -> None:
        if math.isfinite(theta_ref) and math.isfinite(dtheta_ref):
            self._ref = theta_ref
            self._dref = dtheta_ref

    @property
    def follow_gain_nm_per_rad(self) -> float:
        """The fitted ``g`` of ``tau_a ~ a + g theta_ref`` used in the current or last stick phase."""
        return self._g

    @property
    def coulomb_correction_nm(self) -> float:
        """The learnt Coulomb level minus the profile's (N m)."""
        return self._dc

    def _follow_gain(self) -> float:
        """Weighted least-squares slope of tau_a on theta_ref (0 until the reference has moved)."""
        w = self._mw
        if w <= 0.0:
            return 0.0
        mr, mt = self._mr / w, self._mt / w
        var = self._mrr / w - mr * mr
        return (self._mrt / w - mr * mt) / var if var > _MIN_REF_VAR else 0.0

    def update(self, theta: float, dtheta: float, tau_r: float) -> float:
        if not (math.isfinite(theta) and math.isfinite(dtheta) and math.isfinite(tau_r)):
            return self.d_hat
        c = self.consts
        n = self.n
        v = self._v
        p = c.inertia * dtheta
        if self._fresh:
            v[0] = p
            self._fresh = False
        g = c.gravity_mgx * math.cos(theta) if c.gravity_mgx else 0.0
        nf = tau_r - c.damping * dtheta - c.stiffness * theta - g  # known torque without friction
        # Eq. 4's stick band: friction is anything in [-tau_s, tau_s] there (stuck, or breaking away
        # with an unknown margin), so the band carries no information about the disturbance. The
        # test uses the velocity only: testing the torque would feed the estimate back into it.
        stuck = abs(dtheta) <= c.delta
        if stuck:
            # friction balances the rest: no momentum innovation. Measured (issue #14, study seed 0):
            # the balance nf + tau_a (p' = 0 exactly) gives a worse momentum prior at breakaway than
            # this sign (passive NRMSE 0.079 vs 0.059, lag -0.117 vs -0.061 s), so it stays
            f = -(nf + self._tau_a)
        else:
            s = 1.0 if dtheta > 0.0 else -1.0
            f = (c.coulomb_nm + self._dc) * s + c.viscous * dtheta
        coulomb = self._coulomb if self._learn else None
        if coulomb is not None:  # the Coulomb level, fitted under the passive models (coulomb_fit)
            coulomb.step(theta, dtheta, tau_r, self._ref, self._dref, stuck)
            tc = coulomb.tau_c
            if tc is not None:
                dc = tc - c.coulomb_nm
                self._dc = self._dc_max if dc > self._dc_max else -self._dc_max if dc < -self._dc_max else dc
        u = nf - f
        _STORE_INPUTS(v, self._inputs_at, u, p)  # type: ignore[arg-type]  # an ndarray is a buffer
        w_head = self._w_head
        (self._plan_g[1] if stuck else self._plan_g[0]).dot(v, out=w_head)  # the method, as the KF
        tau_a = w_head.item(n)
        self._v, self._w = self._w, v
        self._v_head, self._w_head = w_head, self._v_head
        self._tau_a = tau_a
        if stuck:
            # publish the smoothed value from before the stick phase, held (moved with the reference
            # under a cooperative model), clamped to the set that a stuck joint allows:
            # |nf + tau_a| <= tau_s
            lo, hi = -c.static_nm - nf, c.static_nm - nf
            h = self._held
            if self._follow:
                if not self._was_stuck:  # stick entry: the fit so far, and where the reference was
                    self._ref0 = self._ref
                    self._g = self._follow_gain()
                h += self._g * (self._ref - self._ref0)
            tau_a = lo if h < lo else hi if h > hi else h
        else:
            self._held += self._hold_alpha * (tau_a - self._held)
            if self._follow:
                a = self._follow_a
                r = self._ref
                self._mw += a * (1.0 - self._mw)
                self._mr += a * (r - self._mr)
                self._mt += a * (tau_a - self._mt)
                self._mrr += a * (r * r - self._mrr)
                self._mrt += a * (r * tau_a - self._mrt)
        self._was_stuck = stuck
        # interaction output: minus the foot side; I_h theta'' is left out (module docstring)
        d = tau_a - self._foot_w * (self._b_h * dtheta + c.stiffness * theta + g)
        self.d_hat = d
        return d
