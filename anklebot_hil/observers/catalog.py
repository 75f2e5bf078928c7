"""The observer catalog: one declaration per disturbance observer (paper Sec. 2.4), and what follows.

An :class:`ObserverSpec` says everything the project needs to know about an observer: its name
(the middle of the record column ``est_<name>_<int|act>_nm``), display name, the nominal models it
runs on, its parameter model with bounds (the pydantic field constraints are the only bounds),
whether it reads the reference, its colour and whether it is one of the paper's. A
:class:`Catalog` is an immutable, ordered set of specs; from it come the record columns
(:meth:`Catalog.record_fields`), hence the MCAP / Zenoh schemas, the observer names and bounds of
``set_observer_param`` and ``replay --set``, the study's groups (paper or not) and statistics, the
figures' colours and the dashboard's and monitor's labels.

The catalog is a value passed to what runs observers (``Daemon(catalog=...)``,
``Outputs(catalog=...)`` for the I/O process, ``replay_file(..., catalog=...)``, ``run_emulated``):
each puts it in force for its process with :func:`use` (the record layout of the process's rings,
loggers and parsers); nothing is registered at import, and :data:`DEFAULT` is in force until then.

Adding an observer is one module (its :class:`~anklebot_hil.observers.base.Observer` subclass and
its spec) plus one catalog entry (``DEFAULT.with_observers(MY_SPEC)``, or a line in
:data:`DEFAULT`): see docs/observers.md.

Pure code: no CAN, Zenoh, files or logging.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel, Field, create_model

from anklebot_hil.core import record
from anklebot_hil.core.model import NominalModel
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.observers.base import Observer, ObserverParams
from anklebot_hil.observers.gmo import GMO
from anklebot_hil.observers.kf_momentum import KFMomentum
from anklebot_hil.observers.kf_sine import KFSine
from anklebot_hil.observers.stick_aware import TUNED_ON_STUDY_SEEDS, StickAwareKF


@dataclass(frozen=True)
class ModelKind:
    """A nominal model an observer can run on (design notes "Observers") and its NRMSE reference."""

    name: str  # "interaction" | "active"
    suffix: str  # instance / column suffix: gmo_int, est_gmo_int_nm
    reference: str  # the record column the estimate is compared with (Eq. 16)
    reference_label: str


#: model kind -> its declaration (the one place that maps int/act to their references)
KINDS: dict[str, ModelKind] = {
    "interaction": ModelKind("interaction", "int", "tau_lc_nm", "load cell"),
    "active": ModelKind("active", "act", "true_tau_a_nm", "true active torque"),
}
#: column suffix -> reference column (``int`` -> ``tau_lc_nm``), for readers that see only columns
SUFFIX_REFERENCE: dict[str, str] = {k.suffix: k.reference for k in KINDS.values()}

#: every user's active model, keyed ``(user id, mode)`` (what the active instances precompute)
UserModels = Mapping[tuple[str, Mode], NominalModel]
#: ``factory(model, params, ts, omegas, models) -> Observer``; ``models`` is :data:`UserModels` for the
#: active instances (and for interaction instances of ``user_models`` observers), else empty
Factory = Callable[[NominalModel, Any, float, Sequence[float], UserModels], Observer]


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


def class_factory(cls: type[Observer]) -> Factory:
    """The default factory: ``cls(model, params, ts, models=models)``."""

    def make(model: NominalModel, params: Any, ts: float, omegas: Sequence[float], models: UserModels):  # noqa: ANN202
        return cls(model, params, ts, models=models)

    return make


@dataclass(frozen=True)
class ObserverSpec:
    """One observer's declaration (see the module docstring)."""

    name: str  # identifier, the middle of est_<name>_<int|act>_nm
    display: str  # label in tables, figures, dashboard and monitor ("KF-M")
    factory: Factory
    params: Mapping[str, str] = field(default_factory=dict)  # operator parameter -> params_model field
    params_model: type[BaseModel] = ObserverParams
    kinds: tuple[str, ...] = ("interaction", "active")  # nominal models it runs on
    paper: bool = False  # one of the paper's (its claims and tests are among these)
    reads_reference: bool = False  # gets the cycle's reference (Eq. 2) before each update
    colour: str = "tab:gray"  # matplotlib colour in figures
    rank: int = 100  # position in report tables (paper order: KF, GMO, KF-M)
    user_models: bool = False  # its interaction instance also needs every user's active model
    tuned_on_seeds: tuple[int, ...] = ()  # study seeds it was developed and tuned on (the report says so)

    def __post_init__(self) -> None:
        if not self.name or not self.name.isidentifier():
            raise ValueError(f"observer name {self.name!r} is empty or not an identifier")
        for kind in self.kinds:
            if kind not in KINDS:
                raise ValueError(f"{self.name}: unknown model kind {kind!r} (one of {', '.join(KINDS)})")
        for p, f in self.params.items():
            if f not in self.params_model.model_fields:
                raise ValueError(
                    f"{self.name}: parameter {p!r} maps to {f!r}, not a field of {self.params_model.__name__}"
                )

    def bounds(self) -> dict[str, tuple[float, float]]:
        """Inclusive bounds per operator parameter, from ``params_model``'s field constraints."""
        return {p: field_bounds(self.params_model, f) for p, f in self.params.items()}


@dataclass(frozen=True)
class Instance:
    """One (observer, nominal model) pair: one estimate per cycle, one record column."""

    spec: ObserverSpec
    kind: str  # "interaction" | "active"
    name: str = field(init=False)
    column: str = field(init=False)
    reference: str = field(init=False)
    reference_label: str = field(init=False)
    label: str = field(init=False)  # "KF-M (int)", the dashboard's and monitor's

    def __post_init__(self) -> None:
        k = KINDS[self.kind]
        for attr, value in (
            ("name", f"{self.spec.name}_{k.suffix}"),
            ("column", f"est_{self.spec.name}_{k.suffix}_nm"),
            ("reference", k.reference),
            ("reference_label", k.reference_label),
            ("label", f"{self.spec.display} ({k.suffix})"),
        ):
            object.__setattr__(self, attr, value)


@dataclass(frozen=True)
class Catalog:
    """An ordered set of observer specs and every layout and name derived from it.

    Estimate order (= the record's ``est_*`` columns and the observer set's order): the paper's
    observers on the interaction model, then on the active one (the record's middle), then each
    other observer on its models (appended after ``compute_s``, so no paper column moves).
    """

    specs: tuple[ObserverSpec, ...]
    instances: tuple[Instance, ...] = field(init=False)

    def __post_init__(self) -> None:
        for attr in ("name", "display"):
            seen = [getattr(s, attr) for s in self.specs]
            dup = sorted({v for v in seen if seen.count(v) > 1})
            if dup:
                raise ValueError(f"observer {attr} {', '.join(dup)} declared twice in the catalog")
        paper = [s for s in self.specs if s.paper]
        inst = [Instance(s, k) for k in KINDS for s in paper if k in s.kinds]
        inst += [Instance(s, k) for s in self.specs if not s.paper for k in s.kinds]
        object.__setattr__(self, "instances", tuple(inst))

    def with_observers(self, *specs: ObserverSpec) -> Catalog:
        """This catalog plus ``specs`` (their columns after the existing ones)."""
        return Catalog((*self.specs, *specs))

    # ------------------------------------------------------------------------------ layout
    def record_fields(self) -> tuple[str, ...]:
        """The record's columns with this catalog's estimates (:func:`record.layout`)."""
        return record.layout(
            [i.column for i in self.instances if i.spec.paper],
            [i.column for i in self.instances if not i.spec.paper],
        )

    def names(self) -> tuple[str, ...]:
        """Instance names (``gmo_int``, ...), the ``observer`` of ``set_observer_param``."""
        return tuple(i.name for i in self.instances)

    def columns(self) -> tuple[str, ...]:
        return tuple(i.column for i in self.instances)

    def instance(self, name: str) -> Instance:
        """The instance called ``name``; KeyError names the known ones."""
        for i in self.instances:
            if i.name == name:
                return i
        raise KeyError(f"unknown observer {name!r} (one of {', '.join(self.names())})")

    def labels(self) -> dict[str, str]:
        """Record column -> display label (``est_kfm_int_nm`` -> ``"KF-M (int)"``)."""
        return {i.column: i.label for i in self.instances}

    # ------------------------------------------------------------------------------ reports
    def algorithms(self) -> tuple[ObserverSpec, ...]:
        """Specs in report order (rank, then catalog order)."""
        return tuple(sorted(self.specs, key=lambda s: s.rank))

    def display_names(self) -> tuple[str, ...]:
        """Display names in report order (``("KF", "GMO", "KF-M", "SAKF")``)."""
        return tuple(s.display for s in self.algorithms())

    def paper_displays(self) -> tuple[str, ...]:
        """The paper's observers' display names, in report order (the study's paper group)."""
        return tuple(s.display for s in self.algorithms() if s.paper)

    def colours(self) -> dict[str, str]:
        """Display name -> figure colour."""
        return {s.display: s.colour for s in self.specs}

    # ------------------------------------------------------------------------------ parameters
    def param_bounds(self) -> dict[str, dict[str, tuple[float, float]]]:
        """observer -> operator parameter -> inclusive (low, high): the one set of bounds."""
        return {s.name: s.bounds() for s in self.specs}

    def param_field(self, observer: str, param: str) -> str:
        """The params-model field behind ``observer.param`` (KeyError if there is none)."""
        spec = self.instance(observer).spec
        if param not in spec.params:
            raise KeyError(f"{observer} has no parameter {param!r} (has: {', '.join(spec.params) or 'none'})")
        return spec.params[param]

    # ------------------------------------------------------------------------------ other processes
    def export(self) -> list[dict[str, Any]]:
        """The catalog as plain data (:meth:`from_export` in the I/O process: layout, names, bounds)."""
        return [
            {
                "name": s.name,
                "display": s.display,
                "kinds": list(s.kinds),
                "paper": s.paper,
                "reads_reference": s.reads_reference,
                "colour": s.colour,
                "rank": s.rank,
                "tuned_on_seeds": list(s.tuned_on_seeds),
                "params": dict(s.params),
                "bounds": {p: list(b) for p, b in s.bounds().items()},
            }
            for s in self.specs
        ]

    @classmethod
    def from_export(cls, exported: list[dict[str, Any]]) -> Catalog:
        """The catalog of :meth:`export`, knowing names and bounds; its observers cannot be built
        here (their classes may live only in the exporting process)."""
        specs = []
        for d in exported:

            def unbuildable(*_: Any, _n: str = d["name"]) -> Observer:
                raise RuntimeError(f"observer {_n!r} came from another process and cannot be built here")

            fields: dict[str, Any] = {
                d["params"][p]: (float, Field(default=lo, ge=lo, le=hi))
                for p, (lo, hi) in d["bounds"].items()
            }
            specs.append(
                ObserverSpec(
                    name=d["name"],
                    display=d["display"],
                    factory=unbuildable,
                    params=d["params"],
                    params_model=create_model(f"{d['name']}_params", **fields),
                    kinds=tuple(d["kinds"]),
                    paper=d["paper"],
                    reads_reference=d["reads_reference"],
                    colour=d["colour"],
                    rank=d["rank"],
                    tuned_on_seeds=tuple(d["tuned_on_seeds"]),
                )
            )
        return cls(tuple(specs))


# -------------------------------------------------------------------------------------- built-ins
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


#: the paper's three (colours of its Fig. 5 caption: KF red, GMO green, KF-M purple)
GMO_SPEC = ObserverSpec(
    name="gmo",
    display="GMO",
    factory=class_factory(GMO),
    params={"K_I": "gmo_k_i"},
    paper=True,
    colour="tab:green",
    rank=1,
)
KF_SPEC = ObserverSpec(
    name="kf",
    display="KF",
    factory=_kf_factory,
    params={"q": "kf_q", "r": "kf_r"},
    paper=True,
    colour="tab:red",
    rank=0,
)
KFM_SPEC = ObserverSpec(
    name="kfm",
    display="KF-M",
    factory=class_factory(KFMomentum),
    params={"q": "kfm_q", "r": "kfm_r"},
    paper=True,
    colour="tab:purple",
    rank=2,
)
#: the stick-aware KF (issue #14, not in the paper; ``set_observer_param sakf_int q 1e-3``)
SAKF_SPEC = ObserverSpec(
    name="sakf",
    display="SAKF",
    factory=_sakf_factory,
    params={
        "q": "sakf_q",
        "r": "sakf_r",
        "hold_s": "sakf_hold_s",
        "friction_s": "sakf_friction_s",
        "follow_s": "sakf_follow_s",
    },
    reads_reference=True,
    colour="tab:blue",
    rank=3,
    user_models=True,
    tuned_on_seeds=TUNED_ON_STUDY_SEEDS,
)

#: The built-in catalog: the paper's GMO, KF, KF-M and the SAKF.
DEFAULT = Catalog((GMO_SPEC, KF_SPEC, KFM_SPEC, SAKF_SPEC))

_in_force: list[Catalog] = [DEFAULT]


def current() -> Catalog:
    """The catalog in force in this process (:data:`DEFAULT` until :func:`use`)."""
    return _in_force[0]


def use(catalog: Catalog) -> Catalog:
    """Put ``catalog`` in force in this process (its record layout, names and bounds); build rings,
    loggers and observer sets afterwards. Returns the catalog that was in force."""
    before = _in_force[0]
    if catalog is not before:
        record.adopt_fields(catalog.record_fields())
        _in_force[0] = catalog
    return before


@contextmanager
def in_force(catalog: Catalog) -> Iterator[Catalog]:
    """``with in_force(cat):`` :func:`use` it, and restore the previous catalog on exit."""
    before = use(catalog)
    try:
        yield catalog
    finally:
        use(before)
