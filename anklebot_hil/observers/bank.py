"""The observer bank: builds and runs the observers of a catalog (paper Sec. 2.4).

Which observers exist is the observer catalog's (:mod:`anklebot_hil.observers.catalog`: one
declaration per observer, the record columns, names and bounds derived from it). The bank builds
one observer per catalog instance (:func:`build`) and steps them per cycle (:class:`ObserverSet`);
its queries (:func:`names`, :func:`columns`, ...) answer for the catalog in force in this process.

Pure code: no CAN, Zenoh, files or logging.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from math import isfinite
from types import MethodType
from typing import Any

from pydantic import BaseModel

from anklebot_hil.core.model import NominalModel, active_model, interaction_model
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.profile import Profile
from anklebot_hil.observers.base import Observer, ObserverParams, gravity_friction
from anklebot_hil.observers.catalog import Catalog, Instance, ObserverSpec, current, field_bounds

__all__ = ["Catalog", "Instance", "ObserverSet", "ObserverSpec", "build", "field_bounds"]


# ------------------------------------------------------------------------------------------- queries
def instances() -> tuple[Instance, ...]:
    """Every instance in estimate order (= the order of the record's ``est_*`` columns)."""
    return current().instances


def names() -> tuple[str, ...]:
    """Instance names (``gmo_int``, ...), the ``observer`` of ``set_observer_param``."""
    return current().names()


def columns() -> tuple[str, ...]:
    return current().columns()


def algorithms() -> tuple[ObserverSpec, ...]:
    """Specs in report order (rank, then catalog order)."""
    return current().algorithms()


def display_names() -> tuple[str, ...]:
    """Display names in report order (``("KF", "GMO", "KF-M", ...)``)."""
    return current().display_names()


def instance(name: str) -> Instance:
    """The instance called ``name``; KeyError names the known ones."""
    return current().instance(name)


def param_bounds() -> dict[str, dict[str, tuple[float, float]]]:
    """observer -> operator parameter -> inclusive (low, high): the one set of bounds."""
    return current().param_bounds()


def param_field(observer: str, param: str) -> str:
    """The params-model field behind ``observer.param`` (KeyError if there is none)."""
    return current().param_field(observer, param)


# ------------------------------------------------------------------------------------------ building
def all_active_models(profile: Profile) -> dict[tuple[str, Mode], NominalModel]:
    """The active model of every user and mode of ``profile`` (to precompute for cheap switching)."""
    return {(uid, mode): active_model(profile, uid, mode) for uid in profile.users for mode in Mode}


def default_params(params: ObserverParams | None = None, catalog: Catalog | None = None) -> list[BaseModel]:
    """Per-instance parameters: ``params`` for the ObserverParams-based ones, defaults for the others."""
    common = params if params is not None else ObserverParams()
    return [
        common if i.spec.params_model is ObserverParams else i.spec.params_model()
        for i in (catalog or current()).instances
    ]


def coerce_params(
    per_instance: Sequence[Mapping[str, Any] | BaseModel], catalog: Catalog | None = None
) -> list[BaseModel]:
    """Validate one parameter dict per instance against its observer's parameter model."""
    out: list[BaseModel] = []
    for inst, p in zip((catalog or current()).instances, per_instance, strict=True):
        model = inst.spec.params_model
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
                m = obs.model
                if m is not model:
                    model = m
                    g, f = gravity_friction(obs.consts, theta, dtheta, tau_r)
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
    catalog: Catalog | None = None,
) -> ObserverSet:
    """Every instance of ``catalog`` (default: the one in force), on the interaction model or the
    active model of ``user_id`` in ``mode``.

    ``params``: one ObserverParams for all (others get their defaults) or one per instance.
    ``omegas`` are the trajectory's angular frequencies (rad/s, Table 1) for the KF. The active
    instances precompute every user's and mode's model, so switching is cheap at run time.
    Construction costs a DARE per Kalman model (tens of ms in all): build before the loop starts.
    """
    cat = catalog or current()
    insts = cat.instances
    per = (
        default_params(params, cat) if params is None or isinstance(params, ObserverParams) else list(params)
    )
    if len(per) != len(insts):
        raise ValueError(f"{len(per)} parameter sets for {len(insts)} observers")
    m_int = interaction_model(profile)
    extra = all_active_models(profile)
    active = {m: active_model(profile, user_id, m) for m in Mode}
    m_act = active[Mode(mode)]
    obs = []
    for inst, p in zip(insts, per, strict=True):
        spec = inst.spec
        if inst.kind == "interaction":
            o = spec.factory(m_int, p, ts, omegas, extra if spec.user_models else {})
        else:
            o = spec.factory(m_act, p, ts, omegas, extra)
        if o.reads_reference != spec.reads_reference:
            raise ValueError(
                f"{inst.name}: reads_reference is {o.reads_reference}, its catalog entry says "
                f"{spec.reads_reference}"
            )
        obs.append(o)
    out = ObserverSet(obs, active)
    out.set_mode(Mode(mode))  # the user-following interaction instances take the user's model
    return out
