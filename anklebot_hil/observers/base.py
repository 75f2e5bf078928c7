"""Common observer interface, run-time parameters and the shared Kalman machinery.

An observer is an instance of (algorithm, :class:`~anklebot_hil.core.model.NominalModel`, parameters).
Pure code: no CAN, Zenoh, files or logging.

Hot path contract (called once per catalog instance per cycle at 2 kHz: 8 times for the default
catalog): :meth:`Observer.update` takes exactly
``(theta, dtheta, tau_r)`` as floats and returns the disturbance estimate ``d_hat`` in N m, signed
"positive = torque acting on the robot in +theta". It allocates nothing on the default (fast) path
and is deterministic: the same inputs, the same model in force at each cycle, the same parameters
and the same ``ts`` give bit-identical estimates (:func:`run_offline` re-runs a record).

Timing convention (forward Euler, as the paper's ``A_k = I + A_c T_s``, ``B_k = T_s B_c``): the
sample passed at cycle k is ``(theta_k, dtheta_k, tau_r_k)`` and ``tau_r_k`` is taken as acting
over ``[k, k+1)``. Each update first corrects with the measurement of cycle k, returns the
corrected estimate, then predicts to k+1 with the input of cycle k.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import scipy.linalg
from pydantic import BaseModel, ConfigDict, Field, model_validator

from anklebot_hil.core.model import NominalModel, eq4

#: The record columns an observer consumes, in the order of :meth:`Observer.update`'s arguments
#: (names as in :data:`anklebot_hil.core.record.RECORD_FIELDS`). Together with the model in force at each
#: cycle (record columns ``user`` and ``mode`` + the profile), the :meth:`Observer.describe` dict and
#: the reset cycles, they are everything needed to replay an observer bit for bit.
INPUT_FIELDS: tuple[str, str, str] = ("theta_rad", "dtheta_rad_s", "tau_r_nm")
#: The reference columns an observer may also read (:meth:`Observer.reference`, before each update): the
#: daemon's own reference trajectory (Eq. 2), known on the loop and recorded, so replay stays bit for bit
TRAJECTORY_FIELDS: tuple[str, str] = ("theta_ref_rad", "dtheta_ref_rad_s")

#: Parameters an earlier version had, with what replaced them. A configuration naming one is refused
#: with this reason; replay drops them from an old log's metadata (the algorithm they tuned is gone).
RETIRED_PARAMS: dict[str, str] = {
    "sakf_gamma": "the SAKF's innovation LMS of the Coulomb level was replaced by an instrumented fit "
    "(issue #14): set sakf_friction_s, its memory in seconds, instead",
}


class ObserverParams(BaseModel):
    """Run-time tunable observer parameters with declared bounds (design notes, Section 2.4).

    These field bounds are the only ones: the operator's ``set_observer_param`` and replay's ``--set``
    read them through :func:`anklebot_hil.observers.bank.param_bounds`; an algorithm may add a check
    that depends on ``ts`` (the GMO's ``K_I ts < 1``).

    One object for the whole set; each algorithm reads its own fields. Defaults are the paper's.
    Changing a Kalman Q/R or ``kfm_a_d`` recomputes the steady-state gains (a DARE per cached
    model, about a millisecond each): do it with :meth:`Observer.prepare_params` off the loop and
    swap with :meth:`Observer.apply_params`, or accept one slow cycle with :meth:`Observer.set_params`.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _refuse_retired(cls, data: Any) -> Any:
        if isinstance(data, Mapping):
            for name in data:
                if name in RETIRED_PARAMS:
                    raise ValueError(f"{name} is no longer a parameter: {RETIRED_PARAMS[name]}")
        return data

    gmo_k_i: float = Field(
        default=4.0, ge=0.1, le=100.0, description="GMO gain K_I (1/s), the residual's cut-off (Eq. 10)"
    )
    kf_q: float = Field(default=0.1, ge=1e-9, le=10.0, description="KF process noise, Q = kf_q * I")
    kf_r: float = Field(default=1e-3, ge=1e-9, le=10.0, description="KF measurement noise, R = kf_r * I_2")
    kfm_q: float = Field(default=1e-4, ge=1e-9, le=10.0, description="KF-M process noise, Q = kfm_q * I_2")
    kfm_r: float = Field(default=1e-5, ge=1e-9, le=10.0, description="KF-M measurement noise (scalar)")
    kfm_a_d: float = Field(
        default=0.0, ge=-100.0, le=0.0, description="KF-M disturbance dynamics A_d (1/s), 0 = random walk"
    )
    sakf_q: float = Field(default=1e-3, ge=1e-12, le=1e6, description="SAKF disturbance process noise")
    sakf_r: float = Field(default=3e-6, ge=1e-15, le=1e3, description="SAKF momentum measurement noise")
    sakf_hold_s: float = Field(
        default=0.03, ge=0.0, le=1.0, description="SAKF smoothing (s) of the value held while stuck"
    )
    sakf_friction_s: float = Field(
        default=30.0,
        ge=0.0,
        le=3600.0,
        description="SAKF memory (s) of the online Coulomb fit under passive models (0 = the Eq. 4 level)",
    )
    sakf_follow_s: float = Field(
        default=2.0,
        ge=0.0,
        le=60.0,
        description="SAKF memory (s) of the cooperative torque-vs-reference fit used while stuck (0 = hold)",
    )
    fast_path: bool = Field(default=True, description="steady-state fixed-gain Kalman update (validated)")


@dataclass(frozen=True, slots=True)
class ModelConsts:
    """A nominal model flattened to floats for the hot path."""

    inertia: float
    damping: float
    stiffness: float
    gravity_mgx: float
    static_nm: float
    coulomb_nm: float
    viscous: float
    delta: float

    @classmethod
    def of(cls, m: NominalModel) -> ModelConsts:
        f = m.friction
        return cls(
            inertia=m.inertia,
            damping=m.damping,
            stiffness=m.stiffness,
            gravity_mgx=m.gravity_mgx,
            static_nm=f.static_nm,
            coulomb_nm=f.coulomb_nm,
            viscous=f.viscous_nms_per_rad,
            delta=f.stiction_velocity_rad_s,
        )


def filterpy_kf(dim_x: int, dim_z: int) -> Any:
    """A filterpy ``KalmanFilter`` for the full recursion, imported only when one is built.

    ``filterpy.kalman`` imports ``scipy.stats`` (about 1.3 s of every process start on this
    project's 2-core CI host, ~40 s in the SocketCAN VM); the default fast path never needs it, so
    the Kalman observers build theirs on first use (:class:`LazyFilterpy`).
    """
    from filterpy.kalman import KalmanFilter

    return KalmanFilter(dim_x=dim_x, dim_z=dim_z, dim_u=1)


class LazyFilterpy:
    """Mixin: ``self._kf`` is a filterpy ``KalmanFilter`` built on first access, with the current
    plan's matrices and a reset state (:meth:`_reset_kf`). Until then ``self._kf_built`` is None and
    the hooks skip it: the fast path never reads it, and a switch to the full path overwrites its
    state (``_on_params``), so building it late changes no estimate."""

    #: initial covariance of the full recursion after a reset: ``p0 * I`` (filterpy's default,
    #: ``p0 = 1``), or the steady-state prior covariance (the DARE solution) when None
    p0: float | None = 1.0
    _kf_dims: tuple[int, int]
    _kf_built: Any = None
    _plan: Any

    @property
    def _kf(self) -> Any:
        kf = self._kf_built
        if kf is None:
            kf = filterpy_kf(*self._kf_dims)
            share_matrices(kf, self._plan)
            self._reset_kf(kf)
            self._kf_built = kf
        return kf

    def _reset_kf(self, kf: Any) -> None:
        """Reset ``kf`` as after :meth:`Observer.reset`."""
        raise NotImplementedError


def share_matrices(kf: Any, plan: Any) -> None:
    """Point a filterpy KalmanFilter at a plan's F, B, H, Q, R (filterpy only reads them, never in
    place, so the read-only arrays are shared instead of copied)."""
    kf.F, kf.B, kf.H, kf.Q, kf.R = plan.F, plan.B, plan.H, plan.Q, plan.R


def gravity_friction(c: ModelConsts, theta: float, dtheta: float, tau_r: float) -> tuple[float, float]:
    """``(G(theta), tau_f(dtheta))`` exactly as :meth:`NominalModel.known_torque` computes them (Eq. 4)."""
    g = c.gravity_mgx * math.cos(theta) if c.gravity_mgx else 0.0
    return g, eq4(dtheta, tau_r, c.static_nm, c.coulomb_nm, c.viscous, c.delta)


class Observer(ABC):
    """Base class: (algorithm, nominal model, parameters) with a model cache for cheap switching.

    ``models`` are extra nominal models to precompute at construction (e.g. the active model of
    every user and mode), so that :meth:`set_model` at run time is a dict lookup plus a few float
    assignments. A model not precomputed is built on first use (a DARE: slow, avoid in the loop).
    """

    #: short algorithm name, also the middle part of the record column ``est_<name>_<int|act>_nm``
    name: ClassVar[str] = ""
    #: the record columns consumed per cycle (see :data:`INPUT_FIELDS`)
    inputs_used: ClassVar[tuple[str, ...]] = INPUT_FIELDS
    #: True if :meth:`set_model` takes the user's active model on a mode/user change even when the
    #: instance runs on the interaction model (the bank's :class:`~anklebot_hil.observers.bank.ObserverSet`)
    follows_user_model: ClassVar[bool] = False
    #: True for a :class:`KnownTorqueObserver`: the bank
    #: (:meth:`~anklebot_hil.observers.bank.ObserverSet.step`) computes G and tau_f once per nominal
    #: model and cycle for all such observers on it and calls their :meth:`update_known`
    shares_known_torque: ClassVar[bool] = False
    #: the nominal model in force: read-only outside the class (switch it with :meth:`set_model`); a
    #: plain attribute, not a property, because the bank reads it every cycle
    model: NominalModel
    #: the model in force flattened to floats (set by every algorithm when its model is bound; read
    #: per cycle by the bank, read-only outside the class)
    consts: ModelConsts

    def __init__(
        self,
        model: NominalModel,
        params: ObserverParams | None,
        ts: float,
        models: Iterable[NominalModel] | Mapping[Any, NominalModel] = (),
    ) -> None:
        if not (ts > 0.0 and math.isfinite(ts)):
            raise ValueError(f"ts must be a positive finite period, got {ts!r}")
        self.ts = float(ts)
        self.params = params if params is not None else ObserverParams()
        self._check_params(self.params)
        extra = models.values() if isinstance(models, Mapping) else models
        self._cache: dict[NominalModel, Any] = {}
        for m in (model, *extra):
            self.prepare(m)
        self.model = model
        self._plan = self._cache[model]
        self.d_hat = 0.0
        self._on_model(None, self._plan)
        self.reset()

    # ----------------------------------------------------------------------- public API
    @property
    def kind(self) -> str:
        """``"interaction"`` or ``"active"`` (the model's kind)."""
        return self.model.kind

    @property
    def column(self) -> str:
        """The record column this observer fills, e.g. ``est_kf_act_nm``."""
        return f"est_{self.name}_{'int' if self.model.kind == 'interaction' else 'act'}_nm"

    def prepare(self, model: NominalModel) -> None:
        """Precompute everything for ``model`` (idempotent; heavy: call off the hot path)."""
        if model not in self._cache:
            self._cache[model] = self._build(model, self.params)

    def set_model(self, model: NominalModel) -> None:
        """Switch the nominal model (user or mode change). Cheap when ``model`` was prepared.

        The estimator state carries over (bumpless); states in momentum units are rescaled by the
        inertia ratio. Call it before :meth:`update` of the first cycle the new model is in force.
        """
        if model is self.model:
            return
        plan = self._cache.get(model)
        if plan is None:
            self.prepare(model)
            plan = self._cache[model]
        self.model = model
        if plan is self._plan:  # an equal model: nothing to rebind
            return
        old = self._plan
        self._plan = plan
        self._on_model(old, plan)

    def check_params(self, params: ObserverParams) -> None:
        """Raise ``ValueError`` for parameters unusable at this ``ts`` (beyond the pydantic bounds)."""
        self._check_params(params)

    def prepare_params(self, params: ObserverParams) -> dict[NominalModel, Any]:
        """Build the caches for ``params`` for every known model (pure; may run off the loop thread)."""
        self._check_params(params)
        return {m: self._build(m, params) for m in self._cache}

    def apply_params(self, params: ObserverParams, plans: dict[NominalModel, Any]) -> None:
        """Swap in caches from :meth:`prepare_params` (cheap). The estimator state carries over."""
        old = self._plan
        self.params = params
        self._cache = dict(plans)
        self._plan = self._cache[self.model]
        self._on_model(old, self._plan)
        self._on_params()

    def set_params(self, params: ObserverParams) -> None:
        """:meth:`prepare_params` + :meth:`apply_params` in one (slow for the Kalman filters)."""
        self.apply_params(params, self.prepare_params(params))

    def describe(self) -> dict[str, Any]:
        """Everything besides the per-cycle inputs that fixes the output (for log metadata)."""
        m = self.model
        return {
            "algorithm": self.name,
            "column": self.column,
            "ts_s": self.ts,
            "params": self.params.model_dump(),
            "model": {
                "kind": m.kind,
                "inertia": m.inertia,
                "damping": m.damping,
                "stiffness": m.stiffness,
                "gravity_mgx": m.gravity_mgx,
                "friction": m.friction.model_dump(),
            },
            "inputs_used": list(self.inputs_used),
        }

    @abstractmethod
    def update(self, theta: float, dtheta: float, tau_r: float) -> float:
        """One cycle: return ``d_hat`` (N m). Non-finite inputs are ignored (last estimate held)."""

    def update_known(self, theta: float, dtheta: float, tau_r: float, g: float, f: float) -> float:
        """:meth:`update` for finite inputs, given ``(g, f)`` = :func:`gravity_friction` of the model in
        force (observers with :attr:`shares_known_torque`)."""
        raise NotImplementedError(f"{type(self).__name__} does not take a shared known torque")

    def reference(self, theta_ref: float, dtheta_ref: float) -> None:  # noqa: B027 - optional hook
        """The daemon's reference of this cycle (rad, rad/s), given before :meth:`update` to an observer
        whose :attr:`inputs_used` include :data:`TRAJECTORY_FIELDS` (the others never get it)."""

    @property
    def reads_reference(self) -> bool:
        """Whether :meth:`reference` is called: :attr:`inputs_used` include :data:`TRAJECTORY_FIELDS`."""
        return TRAJECTORY_FIELDS[0] in self.inputs_used

    @abstractmethod
    def reset(self) -> None:
        """Forget the estimator state; the next update re-initialises from its inputs (``d_hat = 0``)."""

    # ----------------------------------------------------------------------- hooks
    def _check_params(self, params: ObserverParams) -> None:  # noqa: B027 - optional hook
        """Reject parameters unusable at this ``ts`` (beyond the pydantic bounds)."""

    @abstractmethod
    def _build(self, model: NominalModel, params: ObserverParams) -> Any:
        """The precomputed plan for one model."""

    @abstractmethod
    def _on_model(self, old: Any, new: Any) -> None:
        """Bind the plan ``new`` to the hot-path attributes (``old`` is None at construction)."""

    def _on_params(self) -> None:  # noqa: B027 - optional hook
        """Parameters changed (after the plan was bound)."""


class KnownTorqueObserver(Observer):
    """An observer driven by the known torque of Eq. 3 (GMO, KF, KF-M): :meth:`update` is the
    finiteness test, then G(theta) and tau_f (Eq. 4) of the model in force, then
    :meth:`update_known`, which the bank calls itself with G and tau_f computed once per model."""

    shares_known_torque = True

    def update(self, theta: float, dtheta: float, tau_r: float) -> float:
        if not (math.isfinite(theta) and math.isfinite(dtheta) and math.isfinite(tau_r)):
            return self.d_hat
        g, f = gravity_friction(self.consts, theta, dtheta, tau_r)
        return self.update_known(theta, dtheta, tau_r, g, f)

    @abstractmethod
    def update_known(self, theta: float, dtheta: float, tau_r: float, g: float, f: float) -> float:
        """One cycle for finite inputs, ``(g, f)`` = :func:`gravity_friction` of the model in force."""


# --------------------------------------------------------------------------- Kalman machinery
def steady_state_gain(
    F: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state prior covariance ``P`` and gain ``K = P H' (H P H' + R)^-1`` of the filter.

    ``P`` solves the filtering DARE ``P = F P F' - F P H' (H P H' + R)^-1 H P F' + Q`` (the fixed
    point of filterpy's predict/update recursion). Solved with :func:`scipy.linalg.solve_discrete_are`
    on the dual system; the residual is checked, and if the solver is inaccurate (e.g. near-repeated
    unit-circle modes) the Riccati recursion is iterated to convergence instead.
    """
    P = None
    try:
        P = scipy.linalg.solve_discrete_are(F.T, H.T, Q, R)
        P = 0.5 * (P + P.T)
        if _dare_residual(P, F, H, Q, R) > 1e-9 * max(1.0, float(np.abs(P).max())):
            P = None
    except (np.linalg.LinAlgError, ValueError):
        P = None
    if P is None:
        P = _iterate_riccati(F, H, Q, R)
    S = H @ P @ H.T + R
    K = np.linalg.solve(S.T, (P @ H.T).T).T
    return P, K


def _dare_residual(P: np.ndarray, F: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray) -> float:
    S = H @ P @ H.T + R
    PHt = P @ H.T
    nxt = F @ (P - PHt @ np.linalg.solve(S, PHt.T)) @ F.T + Q
    return float(np.abs(nxt - P).max())


def _iterate_riccati(
    F: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray, tol: float = 1e-14
) -> np.ndarray:
    """Filtering DARE by the structured doubling algorithm (quadratic convergence; fallback only)."""
    n = F.shape[0]
    a = F.T.copy()  # the dual (control) problem: A = F', B = H'
    g = H.T @ np.linalg.solve(R, H)
    h = Q.copy()
    eye = np.eye(n)
    for _ in range(200):
        w = eye + g @ h
        wa = np.linalg.solve(w, a)
        wg = np.linalg.solve(w, g)
        h_next = h + a.T @ h @ wa
        g = g + a @ wg @ a.T
        a = a @ wa
        h_next = 0.5 * (h_next + h_next.T)
        if float(np.abs(h_next - h).max()) <= tol * max(1.0, float(np.abs(h_next).max())):
            return h_next
        h = h_next
    raise RuntimeError("doubling algorithm for the DARE did not converge")


def run_offline(
    observer: Observer,
    theta: Sequence[float] | np.ndarray,
    dtheta: Sequence[float] | np.ndarray,
    tau_r: Sequence[float] | np.ndarray,
    models: Sequence[NominalModel] | None = None,
    reset: bool = True,
    theta_ref: Sequence[float] | np.ndarray | None = None,
    dtheta_ref: Sequence[float] | np.ndarray | None = None,
) -> np.ndarray:
    """Re-run ``observer`` over recorded inputs; bit-identical to the loop given the same models.

    ``models[k]`` is the model in force at cycle k (None: keep the current one). The observer is
    reset first unless ``reset`` is False. ``theta_ref``, ``dtheta_ref`` (the record's reference) are
    given to an observer that reads them (:data:`TRAJECTORY_FIELDS` in its ``inputs_used``), before
    each update.
    """
    if reset:
        observer.reset()
    n = len(theta)
    out = np.empty(n)
    upd = observer.update
    reads = theta_ref is not None and dtheta_ref is not None and observer.reads_reference
    ref = observer.reference if reads else None
    for k in range(n):
        if models is not None:
            observer.set_model(models[k])
        if ref is not None:
            ref(float(theta_ref[k]), float(dtheta_ref[k]))  # type: ignore[index]
        out[k] = upd(float(theta[k]), float(dtheta[k]), float(tau_r[k]))
    return out
