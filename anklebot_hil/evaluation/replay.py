"""``anklebot-hil replay``: re-run the observers on a recorded session through the daemon's code.

The observers consume exactly ``theta_rad``, ``dtheta_rad_s``, ``tau_r_nm`` per cycle plus the model
in force (record columns ``user`` and ``mode`` + the profile), see
:data:`anklebot_hil.observers.INPUT_FIELDS`. Replay builds the same set the daemon builds
(:func:`anklebot_hil.observers.bank.build` with the trajectory's frequencies, the period and the
parameters from the log's metadata) and per cycle does what :meth:`Daemon.cycle` does: on a change
of ``mode`` the set's ``set_mode`` (the active-model observers switch), then ``step`` (every
observer of the bank). A change of ``user`` or ``experiment`` rebuilds the set (as
``start_experiment`` does). With unchanged parameters the estimates equal the recorded ones exactly.

Parameters: the observers' ``describe()`` in the metadata (the logger writes the first
``observers_in_force`` as an ``observers`` metadata record), else the configuration's
``observer_params``/``observers``; a ``set_observer_param`` change logged on ``/operator``
(``observer_param_applied``, loop/param_log.py) is applied at the cycle it took effect in the daemon.
Limit: a restart of the same experiment for the same user is not replayed (no rebuild of the set).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from pydantic import BaseModel, ValidationError

from anklebot_hil.commands.parsing import SetObserverParam
from anklebot_hil.core.experiments import EXPERIMENTS
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.record import COL
from anklebot_hil.device.profile import Profile, load_profile
from anklebot_hil.io.mcap_damage import LogError
from anklebot_hil.io.mcap_recover import load_records, read_session_info, usable_note
from anklebot_hil.loop import param_log
from anklebot_hil.observers import (
    INPUT_FIELDS,
    TRAJECTORY_FIELDS,
    Observer,
    ObserverParams,
    ObserverSet,
    bank,
)
from anklebot_hil.observers.base import RETIRED_PARAMS
from anklebot_hil.observers.catalog import Catalog, use


class ReplayError(ValueError):
    """A log that cannot be replayed, or a bad ``--set``."""


@dataclass
class ReplaySetup:
    """Everything besides the per-cycle inputs that fixes the observers' output."""

    profile: Profile
    ts: float
    params: list[BaseModel]  # per observer, in bank.columns() order
    omegas: dict[int, tuple[float, ...]] = field(default_factory=dict)  # experiment -> KF omegas
    source: str = ""
    # logged set_observer_param changes (loop/param_log.py): (cycle in effect, observer index, field, value)
    changes: list[tuple[int, int, str, float]] = field(default_factory=list)


# --------------------------------------------------------------------------------------------- --set
def parse_set(spec: str) -> tuple[str, str, float]:
    """``"kf_int.q=0.5"`` -> ``("kf_int", "q", 0.5)``, validated against the bank's bounds."""
    name, sep, value = spec.partition("=")
    observer, dot, param = name.strip().partition(".")
    if not sep or not dot:
        raise ReplayError(f"--set {spec!r}: expected observer.param=value, e.g. kf_int.q=0.5")
    try:
        v = float(value)
    except ValueError:
        raise ReplayError(f"--set {spec!r}: value {value.strip()!r} is not a number") from None
    try:
        SetObserverParam(observer=observer, param=param.strip(), value=v)  # type: ignore[arg-type]  # validated
    except ValidationError as exc:
        reasons = "; ".join(e["msg"].removeprefix("Value error, ") for e in exc.errors())
        raise ReplayError(f"--set {spec!r}: {reasons} (observers: {', '.join(bank.names())})") from None
    return observer, param.strip(), v


def apply_sets(params: Sequence[BaseModel], sets: Iterable[str]) -> list[BaseModel]:
    """Per-observer parameters with the ``--set`` overrides applied (fields from the bank)."""
    out = list(params)
    for spec in sets:
        observer, param, value = parse_set(spec)
        i = bank.names().index(observer)
        fld = bank.param_field(observer, param)
        try:
            out[i] = type(out[i]).model_validate({**out[i].model_dump(), fld: value})
        except ValidationError as exc:
            raise ReplayError(f"--set {spec!r}: {exc.errors()[0]['msg']}") from None
    return out


# --------------------------------------------------------------------------------------------- setup
def _json(md: Mapping[str, str], key: str) -> Any:
    raw = md.get(key, "")
    if not raw:
        return None
    try:
        return orjson.loads(raw)
    except orjson.JSONDecodeError:
        return None


def session_period(md: Mapping[str, str], records: np.ndarray, describe: list | None = None) -> float:
    """The loop period: observers' ``ts_s``, metadata ``ts_s``/rate, else ``1 / round(rate)`` from ``t_s``."""
    if describe and describe[0].get("ts_s"):
        return float(describe[0]["ts_s"])
    for key in ("ts_s",):
        if md.get(key):
            return float(md[key])
    for src in (_json(md, "configuration"), _json(md, "summary")):
        if isinstance(src, dict):
            for key in ("rate_hz", "rate"):
                if src.get(key):
                    return 1.0 / float(src[key])
            if src.get("period_s"):
                return float(src["period_s"])
    t = records[:, COL["t_s"]]
    dt = np.diff(t[np.isfinite(t)])
    if not len(dt):
        raise ReplayError("cannot tell the loop period (no metadata, fewer than two cycles)")
    return 1.0 / round(1.0 / float(np.median(dt)))  # as the daemon: ts = 1 / rate_hz


def _current(params: Any) -> Any:
    """A log's parameter dict without the parameters retired since (:data:`RETIRED_PARAMS`)."""
    if isinstance(params, Mapping):
        return {k: v for k, v in params.items() if k not in RETIRED_PARAMS}
    return params


def setup_from_log(md: Mapping[str, str], records: np.ndarray, profile: Profile | None = None) -> ReplaySetup:
    """Profile, period, parameters and KF frequencies from a session's ``session`` metadata."""
    if profile is None:
        prof = _json(md, "profile")
        if isinstance(prof, dict):
            try:
                profile = Profile.model_validate(prof)
            except ValidationError as exc:
                raise ReplayError(f"the log's embedded profile does not validate: {exc}") from None
        elif md.get("profile_path") and Path(md["profile_path"]).exists():
            profile = load_profile(md["profile_path"])
        else:
            raise ReplayError("the log has no embedded profile: pass --profile")
    describe = _json(md, "observers")
    names = bank.names()
    describe = describe if isinstance(describe, list) and len(describe) == len(names) else None
    per_obs = _json(md, "observer_params")
    try:
        if describe:
            params = bank.coerce_params([_current(d["params"]) for d in describe])
        elif isinstance(per_obs, dict) and all(k in per_obs for k in names):
            params = bank.coerce_params([_current(per_obs[k]) for k in names])
        else:
            cfg = _json(md, "configuration")
            # the service writes DaemonConfig.observers; older demo/session configs observer_params
            common = (cfg.get("observer_params") or cfg.get("observers")) if isinstance(cfg, dict) else None
            params = bank.default_params(ObserverParams.model_validate(_current(common or {})))
    except ValidationError as exc:
        raise ReplayError(f"the log's observer parameters do not validate: {exc}") from None
    omegas: dict[int, tuple[float, ...]] = {}
    with_omegas = [d for d in describe or () if "omegas_rad_s" in d]
    if with_omegas:
        exp = _json(md, "experiment")
        if isinstance(exp, int):
            omegas[exp] = tuple(float(w) for w in with_omegas[0]["omegas_rad_s"])
    return ReplaySetup(profile, session_period(md, records, describe), params, omegas)


def _omegas(setup: ReplaySetup, experiment: int) -> tuple[float, ...]:
    if experiment in setup.omegas:
        return setup.omegas[experiment]
    from anklebot_hil.core.experiments import get_experiment

    return get_experiment(experiment).make_trajectory().omegas


def _first_mode(experiment: int, fallback: int) -> Mode:
    """The mode the daemon builds the set with: the experiment's first segment."""
    from anklebot_hil.core.experiments import get_experiment

    try:
        return get_experiment(experiment).segments[0].mode
    except ValueError:
        return Mode(fallback)


def build_set(setup: ReplaySetup, user: int, experiment: int, mode0: Mode) -> ObserverSet:
    """The bank's observers as the daemon builds them, each with its own parameters."""
    try:
        return bank.build(setup.profile, user, mode0, _omegas(setup, experiment), setup.ts, setup.params)
    except ValueError as exc:
        raise ReplayError(f"observer parameters rejected: {exc}") from None


# --------------------------------------------------------------------------------------------- run
#: cycles between two calls of ``replay_records``' progress
PROGRESS_CYCLES = 20_000


def replay_records(
    records: np.ndarray,
    setup: ReplaySetup,
    only: Sequence[int] | None = None,
    progress: Callable[[float], None] | None = None,
) -> np.ndarray:
    """Recomputed estimates, ``(n, n_observers)`` in ``bank.columns()`` order, cycle by cycle as the
    daemon does; ``only``: just these observers (bank indices), ``(n, len(only))`` in that order, the
    same numbers as their columns of the whole bank's replay (each observer reads only its inputs);
    ``progress(fraction done)`` every :data:`PROGRESS_CYCLES` cycles and at the end."""
    n = len(records)
    out = np.empty((n, len(bank.columns()) if only is None else len(only)))
    if n == 0:
        return out
    th_c, dth_c, tau_c = (COL[f] for f in INPUT_FIELDS)
    ref_c, dref_c = (COL[f] for f in TRAJECTORY_FIELDS)
    users = records[:, COL["user"]]
    exps = records[:, COL["experiment"]]
    modes = records[:, COL["mode"]]
    key: tuple[float, float] | None = None
    observers = full = ObserverSet([], {})
    mode = Mode.PASSIVE
    changes = sorted(setup.changes)
    nxt = 0  # next change to apply
    cycles = records[:, COL["cycle"]]
    for k in range(n):
        row = records[k]
        u, e = users[k], exps[k]
        if (u, e) != key:  # start_experiment: a new set, built for the experiment's first mode
            key = (u, e)
            uid, exp = int(u), int(e)
            mode = _first_mode(exp, int(modes[k]))
            full = build_set(setup, uid, exp, mode)
            observers = full if only is None else ObserverSet([full[i] for i in only], full.active)
        while nxt < len(changes) and changes[nxt][0] <= cycles[k]:  # as Daemon._apply_staged: before update
            _apply_change(full, changes[nxt])
            nxt += 1
        m = modes[k]
        if m != mode:
            mode = Mode(int(m))
            observers.set_mode(mode)
        out[k] = observers.step(
            float(row[th_c]), float(row[dth_c]), float(row[tau_c]), float(row[ref_c]), float(row[dref_c])
        )
        if progress is not None and k % PROGRESS_CYCLES == 0:
            progress(k / n)
    if progress is not None:
        progress(1.0)
    return out


def _apply_change(observers: Sequence[Observer], change: tuple[int, int, str, float]) -> None:
    """One logged ``set_observer_param``, computed exactly as ``Daemon.set_observer_param`` does."""
    _, i, fld, value = change
    obs = observers[i]
    params = obs.params.model_copy(update={fld: value})
    params = type(obs.params).model_validate(params.model_dump())
    obs.apply_params(params, obs.prepare_params(params))


def changes_from_log(operator: Iterable[Mapping[str, Any]]) -> list[tuple[int, int, str, float]]:
    """The ``observer_param_applied`` entries of a session's ``/operator`` channel (loop/param_log.py);
    changes of a parameter retired since (:data:`RETIRED_PARAMS`) are left out, as in the metadata."""
    out = []
    for m in operator:
        a = m.get("args") or {}
        names = bank.names()
        retired = a.get("field") in RETIRED_PARAMS
        if m.get("verb") == param_log.APPLIED and a.get("observer") in names and not retired:
            out.append((int(a["cycle"]), names.index(a["observer"]), str(a["field"]), float(a["value"])))
    return out


@dataclass
class ReplayResult:
    records: np.ndarray  # the input records with the est_* columns recomputed
    recorded: np.ndarray  # the recorded estimates (n, n_observers)
    replayed: np.ndarray  # the recomputed estimates (n, n_observers)
    setup: ReplaySetup
    metadata: dict[str, str]
    sets: list[str]
    note: str | None = None  # what is damaged and how much is used (mcap_recover.usable_note)

    @property
    def identical(self) -> dict[str, bool]:
        """Per estimate column: recomputed == recorded, bit for bit (NaN == NaN)."""
        return {
            c: bool(np.array_equal(self.recorded[:, j], self.replayed[:, j], equal_nan=True))
            for j, c in enumerate(bank.columns())
        }

    def max_abs_diff(self) -> dict[str, float]:
        d = np.abs(self.recorded - self.replayed)
        return {c: float(np.nanmax(d[:, j])) if len(d) else 0.0 for j, c in enumerate(bank.columns())}


def repair_session_ids(records: np.ndarray) -> tuple[np.ndarray, int]:
    """Records whose ``user``/``experiment``/``mode`` is not a valid id (a damaged log: NaN, out of
    range, not an integer) take the nearest earlier valid record's (the first valid one's at the
    start): ``(records, number of rows repaired)``; ``records`` is copied only when one is.
    :class:`ReplayError` if a column has no valid value at all."""
    ok_values = {
        "user": lambda v: (v >= 1) & (v <= 1000),
        "experiment": lambda v: np.isin(v, list(EXPERIMENTS)),
        "mode": lambda v: np.isin(v, [int(m) for m in Mode]),
    }
    bad_rows = np.zeros(len(records), dtype=bool)
    out = records
    for name, ok in ok_values.items():
        v = records[:, COL[name]]
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(v) & (v == np.round(v)) & ok(v)
        if valid.all():
            continue
        if not valid.any():
            raise ReplayError(f"column {name} has no valid value")
        if out is records:
            out = records.copy()
        idx = np.where(valid, np.arange(len(v)), -1)
        idx = np.maximum.accumulate(idx)
        idx[idx < 0] = int(np.argmax(valid))
        out[:, COL[name]] = v[idx]
        bad_rows |= ~valid
    return out, int(bad_rows.sum())


def load_replay(
    path: str | Path,
    sets: Iterable[str] = (),
    profile: Profile | None = None,
    on_read: Callable[[int, int], None] | None = None,
    catalog: Catalog | None = None,
) -> tuple[np.ndarray, ReplaySetup, dict[str, str], str | None]:
    """A session's records (damaged ids repaired), its :class:`ReplaySetup` (``sets`` applied, the
    logged changes), metadata and damage note; :class:`ReplayError` naming ``path`` if unusable.
    ``catalog``: the observer catalog the session ran (default: the one in force), put in force."""
    if catalog is not None:
        use(catalog)
    path = Path(path)
    try:  # a damaged or foreign file: one line naming it and what is wrong (issue #16)
        info = read_session_info(path, topics={"/operator"})
        md = dict(info.metadata.get("session", {}))
        obs_md = info.metadata.get("observers", {})
        if not md.get("observers") and obs_md.get("observers"):  # written by the logger (loop/param_log.py)
            md["observers"] = obs_md["observers"]
        records = load_records(path, on_read)
        note = usable_note(path, len(records))
    except LogError as exc:
        raise ReplayError(str(exc)) from None
    for f in (*INPUT_FIELDS, *TRAJECTORY_FIELDS, "user", "mode", "experiment"):
        if not np.isfinite(records[:, COL[f]]).any():
            raise ReplayError(f"{path}: column {f} is missing")
    try:
        records, n_bad = repair_session_ids(records)
    except ReplayError as exc:
        raise ReplayError(f"{path}: {exc}") from None
    if n_bad:
        said = f"{n_bad} of {len(records)} records had a damaged user/experiment/mode (previous ids kept)"
        note = f"{note}; {said}" if note else said
    try:
        setup = setup_from_log(md, records, profile)
    except ReplayError as exc:
        raise ReplayError(f"{path}: {exc}") from None
    setup.params = apply_sets(setup.params, sets)
    setup.changes = changes_from_log(info.topics.get("/operator", []))
    setup.source = str(path)
    return records, setup, md, note


def replay_file(
    path: str | Path,
    sets: Iterable[str] = (),
    profile: Profile | None = None,
    progress: Callable[[str, float], None] | None = None,
    catalog: Catalog | None = None,
) -> ReplayResult:
    """Load ``path``, re-run the observers (with ``sets`` overrides), return records before/after.
    ``progress(stage, fraction)``: stage ``read`` (bytes of the file) then ``replay`` (cycles);
    ``catalog`` as :func:`load_replay`."""
    sets = list(sets)
    on_read = None if progress is None else (lambda done, size: progress("read", done / max(size, 1)))
    records, setup, md, note = load_replay(path, sets, profile, on_read, catalog)
    cols = [COL[c] for c in bank.columns()]
    recorded = records[:, cols].copy()
    on_step = None if progress is None else (lambda f: progress("replay", f))
    replayed = replay_records(records, setup, progress=on_step)
    new = records.copy()
    new[:, cols] = replayed
    return ReplayResult(new, recorded, replayed, setup, dict(md), sets, note)


def describe_set(setup: ReplaySetup, records: np.ndarray) -> list[dict]:
    """``describe()`` of the replayed set at its first cycle (for the output log's metadata)."""
    u, e = int(records[0, COL["user"]]), int(records[0, COL["experiment"]])
    return [o.describe() for o in build_set(setup, u, e, _first_mode(e, int(records[0, COL["mode"]])))]


def write_replay(result: ReplayResult, out: str | Path) -> Path:
    """The replayed session as a new MCAP (same layout), metadata naming the source and the overrides."""
    from anklebot_hil.evaluation.summary import estimator_table
    from anklebot_hil.io.offline_log import write_records_mcap

    src = _json(result.metadata, "summary")
    summary: dict[str, Any] = dict(src) if isinstance(src, dict) else {}
    summary.update(
        {
            "rate_hz": 1.0 / result.setup.ts,
            "user": int(result.records[0, COL["user"]]),
            "experiment": int(result.records[0, COL["experiment"]]),
            "estimators": estimator_table(result.records, result.setup.ts),
            "replay_of": str(result.setup.source),
            "replay_sets": result.sets,
        }
    )
    ff = {k: result.metadata.get(f"{k}_feedforward") for k in ("friction", "gravity")}
    if all(v in ("true", "false") for v in ff.values()):
        summary["feedforward"] = {k: v == "true" for k, v in ff.items()}
    return write_records_mcap(
        out,
        result.records,
        result.setup.profile,
        summary,
        profile_path=result.metadata.get("profile_path") or None,
        observers_describe=describe_set(result.setup, result.records),
        device_id=result.metadata.get("device_id") or "replay",
        extra={"replay_of": str(result.setup.source), "replay_sets": result.sets},
    )


def comparison_rows(result: ReplayResult) -> list[dict]:
    """NRMSE (Eq. 16) per mode segment and estimator, recorded vs replayed."""
    from anklebot_hil.evaluation.summary import estimator_table

    before = result.records.copy()
    before[:, [COL[c] for c in bank.columns()]] = result.recorded
    b = estimator_table(before, result.setup.ts)
    a = estimator_table(result.records, result.setup.ts)
    rows = []
    for rb, ra in zip(b, a, strict=True):
        rows.append(
            {
                "mode": rb["mode"],
                "model": rb["model"],
                "estimator": rb["estimator"],
                "nrmse_before": rb["nrmse"],
                "nrmse_after": ra["nrmse"],
                "lag_before_s": rb["lag_s"],
                "lag_after_s": ra["lag_s"],
            }
        )
    return rows


def fmt(x: float) -> str:
    return "–" if not math.isfinite(x) else f"{x:.4f}"
