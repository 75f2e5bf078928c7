"""The observer bank: the one place that knows which disturbance observers run (paper Sec. 2.4).

An *algorithm* (GMO, KF, KF-M, ...) runs on one or both nominal models (interaction, active; design
notes "Observers"); each (algorithm, model) pair is an *instance* with a name (``gmo_int``), a record
column (``est_gmo_int_nm``) and a reference column for its NRMSE (load cell for the interaction
model, the emulator's true active torque for the active one). Everything else reads the bank: record
columns, MCAP / Zenoh schemas, the summary, stats and figures, replay, commands and the daemon.

Built in: GMO, KF, KF-M (the paper's) and the stick-aware KF (SAKF, issue #14). Adding an observer
is one call (another real one, or a test's trivial one)::

    from anklebot_hil.observers.bank import register

    register(MyObserver, display="My-O", params={"gain": "gain"}, params_model=MyParams)

``MyObserver`` subclasses :class:`~anklebot_hil.observers.base.Observer` (``name = "myo"`` gives
the columns ``est_myo_int_nm`` and ``est_myo_act_nm``, appended at the end of the record). ``params``
maps the operator's parameter name (``set_observer_param myo_act gain 0.5``) to a field of
``params_model``; the field's pydantic bounds are the only bounds (commands, replay ``--set`` and
the daemon all read them from here). Register before building rings, loggers or the daemon.

Pure code: no CAN, Zenoh, files or logging.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from math import isfinite
from types import MethodType
from typing import Any

from pydantic import BaseModel, Field, create_model

from anklebot_hil.core import record
from anklebot_hil.core.model import NominalModel, active_model, interaction_model
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.profile import Profile
from anklebot_hil.observers.base import Observer, ObserverParams, gravity_friction
from anklebot_hil.observers.gmo import GMO
from anklebot_hil.observers.kf_momentum import KFMomentum
from anklebot_hil.observers.kf_sine import KFSine
from anklebot_hil.observers.stick_aware import StickAwareKF

#: model kind -> (instance suffix, reference column for the estimator's NRMSE, reference label)
KINDS: dict[str, tuple[str, str, str]] = {
    "interaction": ("int", "tau_lc_nm", "load cell"),
    "active": ("act", "true_tau_a_nm", "true active torque"),
}

#: every user's active model, keyed ``(user id, mode)`` (what the active instances precompute)
UserModels = Mapping[tuple[str, Mode], NominalModel]
#: ``factory(model, params, ts, omegas, models) -> Observer``; ``models`` is :data:`UserModels` for the
#: active instances (and for interaction instances of ``user_models`` algorithms), else empty
Factory = Callable[[NominalModel, Any, float, Sequence[float], UserModels], Observer]


@dataclass(frozen=True)
class Algorithm:
    """One observer algorithm as the bank knows it."""

    name: str  # short name, the middle of the record column est_<name>_<int|act>_nm
    display: str  # label in tables and figures ("KF-M")
    factory: Factory
    params: Mapping[str, str]  # operator parameter name -> field of params_model
    params_model: type[BaseModel] = ObserverParams
    kinds: tuple[str, ...] = ("interaction", "active")
    rank: int = 100  # position in report tables (paper order: KF, GMO, KF-M)
    user_models: bool = False  # its interaction instance also needs every user's active model

    def bounds(self) -> dict[str, tuple[float, float]]:
        """Inclusive bounds per operator parameter, from ``params_model``'s field constraints."""
        return {p: field_bounds(self.params_model, f) for p, f in self.params.items()}


@dataclass(frozen=True)
class Instance:
    """One (algorithm, nominal model) pair: one estimate per cycle, one record column."""

    algorithm: Algorithm
    kind: str  # "interaction" | "active"
    name: str = field(init=False)
    column: str = field(init=False)
    reference: str = field(init=False)
    reference_label: str = field(init=False)

    def __post_init__(self) -> None:
        suffix, ref, label = KINDS[self.kind]
        object.__setattr__(self, "name", f"{self.algorithm.name}_{suffix}")
        object.__setattr__(self, "column", f"est_{self.algorithm.name}_{suffix}_nm")
        object.__setattr__(self, "reference", ref)
        object.__setattr__(self, "reference_label", label)


_algorithms: dict[str, Algorithm] = {}
_instances: list[Instance] = []


def field_bounds(model: type[BaseModel], name: str) -> tuple[float, float]:
    """``(low, high)`` of a pydantic float field from its ``ge``/``gt``/``le``/``lt`` metadata."""
    lo, hi = -math.inf, math.inf
    for m in model.model_fields[name].metadata:
        for attr in ("ge", "gt"):
            if getattr(m, attr, None) is not None:
                lo = float(getattr(m, attr))
        for attr in ("le", "lt"):
            if getattr(m, attr, None) is not None:
                hi = float(getattr(m, attr))
    return lo, hi


def _class_factory(cls: type[Observer]) -> Factory:
    def make(model: NominalModel, params: Any, ts: float, omegas: Sequence[float], models: UserModels):  # noqa: ANN202
        return cls(model, params, ts, models=models)

    return make


def register(
    cls: type[Observer],
    display: str,
    *,
    params: Mapping[str, str] | None = None,
    params_model: type[BaseModel] = ObserverParams,
    kinds: tuple[str, ...] = ("interaction", "active"),
    factory: Factory | None = None,
    rank: int = 100,
    user_models: bool = False,
) -> Algorithm:
    """Add an observer algorithm; its instances' columns are appended to the record.

    ``factory`` builds one instance (default: ``cls(model, params, ts, models=models)``; pass one
    when the constructor needs the trajectory's ``omegas``, as the KF does).
    """
    name = cls.name
    if not name or not name.isidentifier() or name in _algorithms:
        raise ValueError(f"observer name {name!r} is empty, not an identifier or registered already")
    for kind in kinds:
        if kind not in KINDS:
            raise ValueError(f"{name}: unknown model kind {kind!r} (one of {', '.join(KINDS)})")
    params = dict(params or {})
    for p, f in params.items():
        if f not in params_model.model_fields:
            raise ValueError(f"{name}: parameter {p!r} maps to {f!r}, not a field of {params_model.__name__}")
    alg = Algorithm(
        name, display, factory or _class_factory(cls), params, params_model, kinds, rank, user_models
    )
    new = [Instance(alg, k) for k in kinds]
    record.append_fields([i.column for i in new])
    _algorithms[name] = alg
    _instances.extend(new)
    return alg


def unregister(name: str) -> None:
    """Remove the last registered algorithm ``name`` (tests that register one temporarily)."""
    cols = [i.column for i in _instances if i.algorithm.name == name]
    record.remove_fields(cols)
    _instances[:] = [i for i in _instances if i.algorithm.name != name]
    del _algorithms[name]


def export() -> list[dict[str, Any]]:
    """The registered (non built-in) algorithms as plain data, for :func:`adopt` in another process."""
    return [
        {
            "name": a.name,
            "display": a.display,
            "kinds": list(a.kinds),
            "rank": a.rank,
            "params": dict(a.params),
            "bounds": {p: list(b) for p, b in a.bounds().items()},
        }
        for a in _algorithms.values()
        if a.name not in _BUILTIN
    ]


def adopt(exported: list[dict[str, Any]]) -> None:
    """Know the algorithms of :func:`export` (the I/O process: columns, names and bounds for
    validation); they cannot be built here (their classes may live in the parent's ``__main__``)."""
    for d in exported:
        if d["name"] in _algorithms:
            continue

        def unbuildable(*_: Any, _n: str = d["name"]) -> Observer:
            raise RuntimeError(f"observer {_n!r} was adopted from another process and cannot be built here")

        fields: dict[str, Any] = {
            d["params"][p]: (float, Field(default=lo, ge=lo, le=hi)) for p, (lo, hi) in d["bounds"].items()
        }
        model = create_model(f"{d['name']}_params", **fields)
        alg = Algorithm(
            d["name"], d["display"], unbuildable, d["params"], model, tuple(d["kinds"]), d["rank"]
        )
        new = [Instance(alg, k) for k in alg.kinds]
        record.append_fields([i.column for i in new])
        _algorithms[alg.name] = alg
        _instances.extend(new)


# ------------------------------------------------------------------------------------------- queries
def instances() -> tuple[Instance, ...]:
    """Every instance in estimate order (= the order of the record's ``est_*`` columns)."""
    return tuple(_instances)


def names() -> tuple[str, ...]:
    """Instance names (``gmo_int``, ...), the ``observer`` of ``set_observer_param``."""
    return tuple(i.name for i in _instances)


def columns() -> tuple[str, ...]:
    return tuple(i.column for i in _instances)


def algorithms() -> tuple[Algorithm, ...]:
    """Algorithms in report order (rank, then registration)."""
    return tuple(sorted(_algorithms.values(), key=lambda a: a.rank))


def display_names() -> tuple[str, ...]:
    """Display names in report order (``("KF", "GMO", "KF-M", ...)``)."""
    return tuple(a.display for a in algorithms())


def instance(name: str) -> Instance:
    """The instance called ``name``; KeyError names the known ones."""
    for i in _instances:
        if i.name == name:
            return i
    raise KeyError(f"unknown observer {name!r} (one of {', '.join(names())})")


def param_bounds() -> dict[str, dict[str, tuple[float, float]]]:
    """algorithm -> operator parameter -> inclusive (low, high): the one set of bounds."""
    return {a.name: a.bounds() for a in _algorithms.values()}


def param_field(observer: str, param: str) -> str:
    """The params-model field behind ``observer.param`` (KeyError if there is none)."""
    alg = instance(observer).algorithm
    if param not in alg.params:
        raise KeyError(f"{observer} has no parameter {param!r} (has: {', '.join(alg.params) or 'none'})")
    return alg.params[param]


# ------------------------------------------------------------------------------------------ building
def all_active_models(profile: Profile) -> dict[tuple[str, Mode], NominalModel]:
    """The active model of every user and mode of ``profile`` (to precompute for cheap switching)."""
    return {(uid, mode): active_model(profile, uid, mode) for uid in profile.users for mode in Mode}


def default_params(params: ObserverParams | None = None) -> list[BaseModel]:
    """Per-instance parameters: ``params`` for the ObserverParams-based ones, defaults for the others."""
    common = params if params is not None else ObserverParams()
    return [
        common if i.algorithm.params_model is ObserverParams else i.algorithm.params_model()
        for i in _instances
    ]


def coerce_params(per_instance: Sequence[Mapping[str, Any] | BaseModel]) -> list[BaseModel]:
    """Validate one parameter dict per instance against its algorithm's model."""
    out: list[BaseModel] = []
    for inst, p in zip(_instances, per_instance, strict=True):
        model = inst.algorithm.params_model
        out.append(
            p
            if isinstance(p, model)
            else model.model_validate(dict(p) if isinstance(p, Mapping) else p.model_dump())
        )
    return out


class ObserverSet(list[Observer]):
    """The running instances (a list in estimate order) and how they switch models.

    :meth:`set_mode` is the model switch on a mode change (the active-model instances get the
    user's model for the new mode); the interaction-model instances never switch. The members are
    fixed at construction (what each one needs per cycle is looked up once, here).
    """

    def __init__(self, observers: Iterable[Observer], active: Mapping[Mode, NominalModel]) -> None:
        super().__init__(observers)
        self.active = dict(active)
        self.switching: list[Observer] = [o for o in self if o.kind == "active" or o.follows_user_model]
        self.referenced: list[Observer] = [o for o in self if o.reads_reference]
        # per member: for those whose class has shares_known_torque (looked up once instead of every
        # cycle), its class's update() bound to it, to tell a replaced update() per cycle; else None
        self._members: list[tuple[Observer, MethodType | None]] = [
            (o, MethodType(type(o).update, o) if o.shares_known_torque else None) for o in self
        ]

    def set_mode(self, mode: Mode) -> None:
        """Switch the active-model observers to ``mode`` (call before the cycle's :meth:`step`)."""
        act = self.active[mode]
        for obs in self.switching:
            obs.set_model(act)

    def step(
        self, theta: float, dtheta: float, tau_r: float, theta_ref: float = 0.0, dtheta_ref: float = 0.0
    ) -> list[float]:
        """One cycle of every observer (Fig. 2 "observers"): the estimates in column order.

        The cycle's reference (Eq. 2) goes first to the observers that read it (the SAKF). Observers
        with ``shares_known_torque`` get G(theta) and tau_f (Eq. 4) computed once per run of
        observers on one nominal model (the bank's order groups them), not once each: the same
        floats, as each would compute them itself."""
        for obs in self.referenced:
            obs.reference(theta_ref, dtheta_ref)
        if not (isfinite(theta) and isfinite(dtheta) and isfinite(tau_r)):
            return [obs.update(theta, dtheta, tau_r) for obs in self]  # each holds its last estimate
        out: list[float] = []
        model: NominalModel | None = None
        g = f = 0.0
        for obs, own_update in self._members:
            # an instance whose update() was replaced (a wrapper, a fault injection) gets update().
            # Not tested with `obs.__dict__`: reading it makes CPython 3.11 move the instance's
            # attributes from its inline values into a dict for good, and every attribute access in
            # the observers' updates slower (22k of 98k instructions per step of the default set)
            if own_update is not None and obs.update == own_update:
                m = obs._model
                if m is not model:
                    model = m
                    g, f = gravity_friction(obs._c, theta, dtheta, tau_r)
                out.append(obs.update_known(theta, dtheta, tau_r, g, f))
            else:
                out.append(obs.update(theta, dtheta, tau_r))
        return out

    def describe(self) -> list[dict[str, Any]]:
        return [o.describe() for o in self]


def build(
    profile: Profile,
    user_id: int | str,
    mode: Mode,
    omegas: Sequence[float],
    ts: float,
    params: ObserverParams | Sequence[BaseModel] | None = None,
) -> ObserverSet:
    """Every instance, on the interaction model or the active model of ``user_id`` in ``mode``.

    ``params``: one ObserverParams for all (others get their defaults) or one per instance.
    ``omegas`` are the trajectory's angular frequencies (rad/s, Table 1) for the KF. The active
    instances precompute every user's and mode's model, so switching is cheap at run time.
    Construction costs a DARE per Kalman model (tens of ms in all): build before the loop starts.
    """
    per = default_params(params) if params is None or isinstance(params, ObserverParams) else list(params)
    if len(per) != len(_instances):
        raise ValueError(f"{len(per)} parameter sets for {len(_instances)} observers")
    m_int = interaction_model(profile)
    extra = all_active_models(profile)
    active = {m: active_model(profile, user_id, m) for m in Mode}
    m_act = active[Mode(mode)]
    obs = []
    for inst, p in zip(_instances, per, strict=True):
        if inst.kind == "interaction":
            obs.append(
                inst.algorithm.factory(m_int, p, ts, omegas, extra if inst.algorithm.user_models else {})
            )
        else:
            obs.append(inst.algorithm.factory(m_act, p, ts, omegas, extra))
    out = ObserverSet(obs, active)
    out.set_mode(Mode(mode))  # the user-following interaction instances take the user's model
    return out


# ------------------------------------------------------------------------------------------ built-ins
def _kf_factory(
    model: NominalModel, params: Any, ts: float, omegas: Sequence[float], models: UserModels
) -> Observer:
    return KFSine(model, params, ts, omegas, models=models)


def _sakf_factory(
    model: NominalModel, params: Any, ts: float, omegas: Sequence[float], models: UserModels
) -> Observer:
    """SAKF on either model; it learns the Coulomb level under every user's passive model and follows
    the reference through stick phases under every user's cooperative model."""
    passive = [m for (_, mode), m in models.items() if mode == Mode.PASSIVE]
    coop = [m for (_, mode), m in models.items() if mode == Mode.COOPERATIVE]
    lumped = None if model.kind == "active" else next(iter(models.values()))
    return StickAwareKF(
        model, params, ts, omegas, models=models, lumped=lumped, learn_friction_in=passive, follow_in=coop
    )


#: the stick-aware KF's operator parameters (``set_observer_param sakf_int q 1e-3``)
SAKF_PARAMS = {
    "q": "sakf_q",
    "r": "sakf_r",
    "hold_s": "sakf_hold_s",
    "friction_s": "sakf_friction_s",
    "follow_s": "sakf_follow_s",
}


def _register_builtins() -> None:
    gmo = Algorithm("gmo", "GMO", _class_factory(GMO), {"K_I": "gmo_k_i"}, rank=1)
    kf = Algorithm("kf", "KF", _kf_factory, {"q": "kf_q", "r": "kf_r"}, rank=0)
    kfm = Algorithm("kfm", "KF-M", _class_factory(KFMomentum), {"q": "kfm_q", "r": "kfm_r"}, rank=2)
    # the stick-aware KF (issue #14, not in the paper): built in, its columns after the paper's six
    sakf = Algorithm("sakf", "SAKF", _sakf_factory, SAKF_PARAMS, rank=3, user_models=True)
    for a in (gmo, kf, kfm, sakf):
        _algorithms[a.name] = a
    # the record's built-in order: the three algorithms on the interaction model, then on the active
    # one, then the SAKF on both (appended later, so no paper column moved)
    _instances.extend(Instance(a, k) for k in ("interaction", "active") for a in (gmo, kf, kfm))
    _instances.extend(Instance(sakf, k) for k in ("interaction", "active"))
    cols = [i.column for i in _instances]
    if tuple(cols) != tuple(f for f in record.BASE_FIELDS if f.startswith("est_")):
        raise RuntimeError("record.BASE_FIELDS est_* columns differ from the bank's built-in instances")


_register_builtins()
_BUILTIN = frozenset(_algorithms)
