"""``anklebot-hil tune``: a patient's observer parameters from their own recorded sessions (Optuna).

Objective of one observer instance (``kf_int``, ...): replay (:func:`~anklebot_hil.evaluation.replay.
replay_records`, the observers only on the logged inputs, bit for bit the daemon's estimates) of
every tuning session with candidate parameters; NRMSE (Eq. 16) against the load cell per mode
segment (the report's segments, the first ``drop_s`` dropped); the median over sessions per
condition (experiment x mode); the mean of those medians. Only interaction-model instances are
tuned: their reference is the load cell, which a lab has; the active ones' is the emulator's truth.

One Optuna study per instance (TPE, seeded; trials run in order, so the same seed gives the same
trials wherever the replays ran), stored in SQLite in the output directory (resumable) or at
``--storage``. Trial 0 is the logged parameters. Each trial's replays are tasks of the
:class:`~anklebot_hil.app.engine.Engine`, one per session, every instance in one pass. Sessions are
split into a tuning and an evaluation set by session; the best parameters of an instance are written
only if they also lower the evaluation set's objective, else reported as overfitted.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from anklebot_hil.app.engine import Engine, TaskFailure
from anklebot_hil.evaluation.summary import DEFAULT_DROP_S

#: a parameter is searched on a log scale when its bounds are positive and span this ratio or more
LOG_SPAN = 100.0
#: the share of sessions held out for evaluation when no evaluation sessions are given
EVAL_SHARE = 1 / 3


class TuneError(ValueError):
    """Bad input to ``tune`` (one line)."""


@dataclass(frozen=True)
class Param:
    """One tuned parameter: ``instance.param`` -> params-model ``field`` within ``[low, high]``."""

    instance: str
    param: str
    field: str
    low: float
    high: float

    @property
    def log(self) -> bool:
        return self.low > 0 and self.high / self.low >= LOG_SPAN


def tunable() -> dict[str, dict[str, str]]:
    """Instance -> operator parameter -> field, for the instances scored against the load cell."""
    from anklebot_hil.observers import bank

    return {i.name: dict(i.spec.params) for i in bank.instances() if i.reference == "tau_lc_nm"}


def parse_params(names: Sequence[str]) -> list[Param]:
    """``["kf_int.q", ...]`` (default: every tunable one) -> :class:`Param` with the bank's bounds."""
    from anklebot_hil.observers import bank

    table = tunable()
    names = list(names) or [f"{i}.{p}" for i, ps in table.items() for p in ps]
    out = []
    for name in names:
        inst, _, param = name.partition(".")
        if inst not in table or param not in table[inst]:
            known = ", ".join(f"{i}.{p}" for i, ps in table.items() for p in ps)
            raise TuneError(f"--param {name!r}: not a tunable parameter (tunable: {known})")
        fld = table[inst][param]
        lo, hi = bank.field_bounds(bank.instance(inst).spec.params_model, fld)
        out.append(Param(inst, param, fld, lo, hi))
    return out


def find_sessions(paths: Sequence[Path]) -> list[Path]:
    """MCAP files named, or in the folders named (a study's output: its ``logs/``), sorted."""
    out: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(p.glob("*.mcap")) or sorted((p / "logs").glob("*.mcap"))
            if not found:
                raise TuneError(f"{p}: no sessions found (no *.mcap in it or in its logs/)")
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise TuneError(f"{p}: no such file or folder")
    if not out:
        raise TuneError("no sessions found")
    return list(dict.fromkeys(out))


def check_session(path: Path) -> int:
    """The session's user, after checking it replays and has a load cell (:class:`TuneError` if not)."""
    from anklebot_hil.core.record import COL
    from anklebot_hil.evaluation.replay import ReplayError

    try:
        records, _ = _session(*_key(path))
    except ReplayError as exc:
        raise TuneError(str(exc)) from None
    if not np.isfinite(records[:, COL["tau_lc_nm"]]).any():
        raise TuneError(f"{path}: no load-cell torque (tau_lc_nm) recorded: nothing to tune against")
    return int(records[0, COL["user"]])


def _key(path: str | Path) -> tuple[str, int]:
    """A session file and its modification time (a worker's cache never serves a changed file)."""
    return str(path), Path(path).stat().st_mtime_ns


@functools.lru_cache(maxsize=32)
def _session(path: str, mtime_ns: int) -> tuple[np.ndarray, Any]:
    """A session's records and replay setup, loaded once per worker process."""
    from anklebot_hil.evaluation.replay import load_replay

    records, setup, _, _ = load_replay(path)
    return records, setup


def evaluate_session(
    path: str, params: Mapping[str, Mapping[str, float]], drop_s: float = DEFAULT_DROP_S
) -> list[tuple[str, int, str, float]]:
    """Replay ``path`` with ``params`` (instance -> field -> value over the logged ones) for those
    instances only: ``(instance, experiment, mode, NRMSE)`` per mode segment (a task)."""
    from anklebot_hil.core.record import COL
    from anklebot_hil.evaluation.metrics import nrmse
    from anklebot_hil.evaluation.replay import replay_records
    from anklebot_hil.evaluation.summary import mode_segments
    from anklebot_hil.observers import bank

    records, setup = _session(*_key(path))
    names = bank.names()
    per = list(setup.params)
    only = [names.index(i) for i in params]
    for i, values in zip(only, params.values(), strict=True):
        per[i] = type(per[i]).model_validate({**per[i].model_dump(), **values})
    est = replay_records(records, dataclasses.replace(setup, params=per), only=only)
    exp = int(records[0, COL["experiment"]])
    ref = records[:, COL["tau_lc_nm"]]
    out = []
    for mode, mask in mode_segments(records, drop_s):
        if mask.sum() < 10:
            continue
        for j, inst in enumerate(params):
            out.append((inst, exp, mode.name.lower(), float(nrmse(ref[mask], est[mask, j]))))
    return out


def objective(rows: Sequence[tuple[str, int, str, float]], instance: str) -> float:
    """The mean over conditions (experiment x mode) of the median NRMSE over sessions."""
    return float(np.mean(list(condition_medians(rows, instance).values())))


def condition_medians(
    rows: Sequence[tuple[str, int, str, float]], instance: str
) -> dict[tuple[int, str], float]:
    by: dict[tuple[int, str], list[float]] = {}
    for inst, exp, mode, v in rows:
        if inst == instance and math.isfinite(v):
            by.setdefault((exp, mode), []).append(v)
    return {k: float(np.median(v)) for k, v in sorted(by.items())}


@dataclass
class InstanceResult:
    instance: str
    before: dict[str, float]  # field -> value (logged)
    after: dict[str, float]  # field -> value (best trial)
    tune_before: dict[tuple[int, str], float] = field(default_factory=dict)
    tune_after: dict[tuple[int, str], float] = field(default_factory=dict)
    eval_before: dict[tuple[int, str], float] = field(default_factory=dict)
    eval_after: dict[tuple[int, str], float] = field(default_factory=dict)

    @property
    def verdict(self) -> str:
        """``tuned`` (written), ``overfitted`` (better on tuning, not on evaluation) or ``unchanged``."""
        tb, ta = _mean(self.tune_before), _mean(self.tune_after)
        eb, ea = _mean(self.eval_before), _mean(self.eval_after)
        if not ta < tb:
            return "unchanged"
        return "tuned" if ea < eb else "overfitted"


def _mean(d: Mapping[Any, float]) -> float:
    return float(np.mean(list(d.values()))) if d else math.nan


@dataclass
class TuneResult:
    out_dir: Path
    results: list[InstanceResult]
    trials: int
    wall_s: float
    fragment: Path | None
    report: Path
    failures: list[TaskFailure]
    tuning: list[Path]
    evaluation: list[Path]

    @property
    def trials_per_min(self) -> float:
        return 60.0 * self.trials / self.wall_s if self.wall_s > 0 else math.nan

    def best_params(self) -> dict[str, dict[str, float]]:
        return {r.instance: r.after for r in self.results}


def split_sessions(sessions: Sequence[Path], seed: int) -> tuple[list[Path], list[Path]]:
    """Tuning and evaluation sets, by session: a seeded draw of :data:`EVAL_SHARE` held out."""
    if len(sessions) < 2:
        raise TuneError(f"{len(sessions)} session: need at least 2 to hold one out (or pass --eval)")
    order = np.random.default_rng(seed).permutation(len(sessions))
    n_eval = max(1, round(len(sessions) * EVAL_SHARE))
    held = {int(i) for i in order[:n_eval]}
    return (
        [s for i, s in enumerate(sessions) if i not in held],
        [s for i, s in enumerate(sessions) if i in held],
    )


def run_tune(
    sessions: Sequence[Path],
    out_dir: Path,
    *,
    eval_sessions: Sequence[Path] = (),
    params: Sequence[str] = (),
    n_trials: int = 100,
    seed: int = 0,
    storage: str | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    drop_s: float = DEFAULT_DROP_S,
    progress: Callable[[int, int, float], None] | None = None,
) -> TuneResult:
    """Tune, evaluate, write ``tune-report.md`` and the ``[observers]`` fragment into ``out_dir``.

    Every input is checked before anything is written (:class:`TuneError`, or
    :class:`~anklebot_hil.app.engine.EngineError` for a cluster that cannot be reached)."""
    import optuna

    chosen = parse_params(params)
    found = find_sessions(sessions)
    if eval_sessions:
        tuning, evaluation = found, find_sessions(eval_sessions)
    else:
        tuning, evaluation = split_sessions(found, seed)
    users = {check_session(p) for p in (*tuning, *evaluation)}
    _session.cache_clear()
    by_inst: dict[str, list[Param]] = {}
    for p in chosen:
        by_inst.setdefault(p.instance, []).append(p)
    logged = _logged_params(tuning[0], by_inst)
    failures: list[TaskFailure] = []
    t0 = time.perf_counter()
    with Engine(scheduler, workers) as engine:
        out_dir.mkdir(parents=True, exist_ok=True)
        url = storage or f"sqlite:///{(out_dir / 'optuna.db').resolve()}"
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        studies = {
            inst: optuna.create_study(
                study_name=f"tune-{inst}",
                storage=url,
                sampler=optuna.samplers.TPESampler(seed=seed),
                direction="minimize",
                load_if_exists=True,
            )
            for inst in by_inst
        }
        for inst, st in studies.items():
            if not st.trials:
                st.enqueue_trial(logged[inst])
        done = min(len(st.trials) for st in studies.values())
        if progress is not None:
            progress(done, n_trials, float(np.mean([_best(st) for st in studies.values()])))

        def rows_for(paths: Sequence[Path], values: Mapping[str, Mapping[str, float]]) -> list:
            keys = [p.stem for p in paths]
            got = engine.run(evaluate_session, [(str(p), dict(values), drop_s) for p in paths], keys)
            bad = [g for g in got if isinstance(g, TaskFailure)]
            failures.extend(bad)
            return [] if bad else [r for g in got for r in g]

        for k in range(done, n_trials):
            trials = {inst: st.ask() for inst, st in studies.items()}
            values = {
                inst: {
                    p.field: trials[inst].suggest_float(p.field, p.low, p.high, log=p.log)
                    for p in by_inst[inst]
                }
                for inst in studies
            }
            rows = rows_for(tuning, values)
            for inst, st in studies.items():
                if rows:
                    st.tell(trials[inst], objective(rows, inst))
                else:
                    st.tell(trials[inst], state=optuna.trial.TrialState.FAIL)
            if progress is not None:
                progress(k + 1, n_trials, float(np.mean([_best(st) for st in studies.values()])))
        best = {
            inst: {p.field: st.best_params[p.field] for p in by_inst[inst]} for inst, st in studies.items()
        }
        results = [InstanceResult(inst, logged[inst], best[inst]) for inst in studies]
        for paths, name in ((tuning, "tune"), (evaluation, "eval")):
            before, after = rows_for(paths, logged), rows_for(paths, best)
            for r in results:
                setattr(r, f"{name}_before", condition_medians(before, r.instance))
                setattr(r, f"{name}_after", condition_medians(after, r.instance))
    wall = time.perf_counter() - t0
    fragment = _write_fragment(out_dir, results, users)
    result = TuneResult(
        out_dir, results, n_trials, wall, fragment, out_dir / "tune-report.md", failures, tuning, evaluation
    )
    result.report.write_text(report_text(result, seed, url))
    return result


def _best(st: Any) -> float:
    try:
        return float(st.best_value)
    except ValueError:  # no complete trial yet
        return math.nan


def _logged_params(path: Path, by_inst: Mapping[str, Sequence[Param]]) -> dict[str, dict[str, float]]:
    """The parameters the first tuning session ran with (trial 0, the "before")."""
    from anklebot_hil.observers import bank

    _, setup = _session(*_key(path))
    names = bank.names()
    return {
        inst: {p.field: float(getattr(setup.params[names.index(inst)], p.field)) for p in ps}
        for inst, ps in by_inst.items()
    }


def _write_fragment(out_dir: Path, results: Sequence[InstanceResult], users: set[int]) -> Path | None:
    """The tuned (not overfitted) parameters as a daemon-config ``[observers]`` table."""
    import tomli_w

    tuned = {f: v for r in results if r.verdict == "tuned" for f, v in r.after.items()}
    if not tuned:
        return None
    name = f"observers-user{next(iter(users))}.toml" if len(users) == 1 else "observers.toml"
    path = out_dir / name
    head = (
        "# anklebot-hil tune: observer parameters tuned on this patient's sessions (tune-report.md).\n"
        "# Use as the daemon config's [observers] table (it is one, and a valid config by itself);\n"
        "# each field applies to the algorithm on both nominal models.\n"
    )
    path.write_text(head + tomli_w.dumps({"observers": tuned}))
    return path


def _pct(a: float, b: float) -> str:
    return f"{100 * (b - a) / a:+.1f} %" if a and math.isfinite(a) and math.isfinite(b) else "–"


def report_text(res: TuneResult, seed: int, storage: str) -> str:
    from anklebot_hil.evaluation.replay import fmt

    lines = [
        "# anklebot-hil tune",
        "",
        f"- trials: {res.trials} per observer (TPE, seed {seed}); storage `{storage}`",
        f"- wall: {res.wall_s:.1f} s ({res.trials_per_min:.2f} trials/min)",
        f"- tuning sessions ({len(res.tuning)}): {', '.join(p.name for p in res.tuning)}",
        f"- evaluation sessions ({len(res.evaluation)}): {', '.join(p.name for p in res.evaluation)}",
        "- objective: NRMSE (Eq. 16) against the load cell per mode segment; median over sessions per "
        "condition (experiment x mode); mean over conditions",
        f"- profile fragment: {res.fragment.name if res.fragment else 'none written (nothing tuned)'}",
        f"- failed tasks (after a retry): {', '.join(sorted({f.key for f in res.failures})) or 'none'}",
        "",
    ]
    for r in res.results:
        lines += [f"## {r.instance}: {r.verdict}", ""]
        lines += ["| parameter | before | after |", "|---|---|---|"]
        lines += [f"| {f} | {r.before[f]:.6g} | {r.after[f]:.6g} |" for f in r.before]
        lines += [
            "",
            "| set | experiment | mode | NRMSE before | NRMSE after | change |",
            "|---|---|---|---|---|---|",
        ]
        for name, b, a in (
            ("tuning", r.tune_before, r.tune_after),
            ("evaluation", r.eval_before, r.eval_after),
        ):
            for (exp, mode), v in b.items():
                w = a.get((exp, mode), math.nan)
                lines.append(f"| {name} | {exp} | {mode} | {fmt(v)} | {fmt(w)} | {_pct(v, w)} |")
            lines.append(
                f"| {name} | all | mean | {fmt(_mean(b))} | {fmt(_mean(a))} | {_pct(_mean(b), _mean(a))} |"
            )
        lines.append("")
    return "\n".join(lines)
