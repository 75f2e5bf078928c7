"""``anklebot-hil study``: the paper's protocol (six users x Experiments 1-3) on the emulator.

Sessions run in lockstep as tasks of a Dask cluster (:mod:`anklebot_hil.app.engine`); each returns
its NRMSE/lag observations (per estimator and mode segment) and a decimated time series for the
figures. The report (:mod:`anklebot_hil.evaluation.report`)
computes the statistics of Section 3.3 and sets them next to the paper's.
"""

from __future__ import annotations

import importlib
import os
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from anklebot_hil.app.engine import Engine, TaskFailure
from anklebot_hil.core.experiments import get_experiment
from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ, LoopRate
from anklebot_hil.core.record import COL
from anklebot_hil.device.profile import Profile, load_profile, with_patient_form
from anklebot_hil.evaluation.observations import TRAJECTORY, figure_frame, observations_from_records
from anklebot_hil.evaluation.summary import DEFAULT_DROP_S
from anklebot_hil.safety import FLAGS, Severity

#: a session whose motor was stopped by the supervisor scores a robot that did not move: say so
STOP_NAMES = frozenset(f.name for f in FLAGS if f.severity == Severity.STOP)


@dataclass(frozen=True)
class SessionSpec:
    user: int
    experiment: int
    seed: int
    duration_s: float | None = None
    #: the emulated patient's form (``--patient-forms``); ``None``: the emulator profile's own
    patient_form: str | None = None

    @property
    def key(self) -> str:
        tail = f"_{self.patient_form}" if self.patient_form is not None else ""
        return f"user{self.user}_exp{self.experiment}{tail}"


def diagnostics_from_records(
    records: np.ndarray, profile: Profile, user: int, experiment: int, drop_s: float = DEFAULT_DROP_S
) -> list[dict]:
    """Stick-band diagnostics per segment and estimator (:func:`new_observers.stick_diagnostics`)."""
    from anklebot_hil.core.model import interaction_model
    from anklebot_hil.evaluation.new_observers import stick_diagnostics
    from anklebot_hil.evaluation.summary import estimators, mode_segments

    delta = interaction_model(profile).friction.stiction_velocity_rad_s
    rows = stick_diagnostics(records, COL, estimators(), mode_segments(records, drop_s), delta)
    return [{"user": user, "experiment": experiment, "trajectory": TRAJECTORY[experiment], **r} for r in rows]


def run_session(
    profile_path: str,
    spec: SessionSpec,
    rate_hz: float,
    drop_s: float,
    log_dir: str | None,
    emulator_profile_path: str | None = None,
    plant_seed: int | None = None,
) -> dict:
    """One study session (in a worker process)."""
    from anklebot_hil.app.session import run_emulated

    profile = load_profile(profile_path)
    emulator_profile = load_profile(emulator_profile_path) if emulator_profile_path else profile
    res = run_emulated(
        profile,
        emulator_profile=with_patient_form(emulator_profile, spec.patient_form),
        experiment=spec.experiment,
        user=spec.user,
        duration_s=spec.duration_s,
        rate_hz=rate_hz,
        seed=spec.seed,
        plant_seed=plant_seed,
    )
    ts = LoopRate(rate_hz).period_s
    figures = res.extras["figures"]  # computed from the records: its estimator table is the report's
    table = figures.estimators if figures.drop_s == drop_s else None
    observations = observations_from_records(res.records, ts, spec.user, spec.experiment, drop_s, table)
    if spec.patient_form is not None:  # the column only when forms were asked for: old readers unchanged
        observations = [{**o, "patient_form": spec.patient_form} for o in observations]
    out = {
        "key": spec.key,
        "observations": observations,
        "diagnostics": diagnostics_from_records(res.records, profile, spec.user, spec.experiment, drop_s),
        "figure": figure_frame(res.records),
        "tracking": res.summary["tracking_rms_rad"],
        "stops": [f for f in res.summary["safety"]["flags_seen"] if f in STOP_NAMES],
        "flags": list(res.summary["safety"]["flags_seen"]),
        "wall_s": res.summary["wall_s"],
        "cycles": res.summary["cycles"],
        "frames": res.summary["frames"],
    }
    if log_dir is not None:
        from anklebot_hil.io.offline_log import write_records_mcap

        path = Path(log_dir) / f"{spec.key}.mcap"
        describe = [o.describe() for o in res.extras["daemon"].observers]
        write_records_mcap(
            path, res.records, profile, res.summary, profile_path=profile_path, observers_describe=describe
        )
        out["log"] = str(path)
        from anklebot_hil.evaluation.catalogue import (
            register_session,  # the session catalogue, beside the logs
        )

        if (why := register_session(path)) is not None:
            out["catalogue_warning"] = why
    return out


#: What :func:`~anklebot_hil.evaluation.report.write_report` imports (~3 s on this project's 2-core
#: VM: scipy.stats alone 1.3 s). :func:`run_study` imports them in a thread while the workers simulate,
#: so the single-threaded report at the end does not wait for them.
REPORT_MODULES = (
    "anklebot_hil.evaluation.report",
    "anklebot_hil.evaluation.figures",
    "anklebot_hil.evaluation.new_observers",
    "scipy.stats",
    "statsmodels.stats.anova",
    "statsmodels.formula.api",
    "scikit_posthocs",
)


def _import_report_modules() -> None:
    for name in REPORT_MODULES:
        importlib.import_module(name)


def study_specs(
    users: Iterable[int],
    experiments: Iterable[int],
    seed: int,
    duration_s: float | None,
    patient_forms: Iterable[str | None] = (None,),
) -> list[SessionSpec]:
    """One session per (form, user, experiment); a session's seed does not depend on the form, so
    every form meets the same robots, users and noise."""
    return [
        SessionSpec(u, e, seed * 1000 + 10 * u + e, duration_s, f)
        for f in patient_forms
        for u in users
        for e in experiments
    ]


def run_study(
    profile_path: Path,
    out_dir: Path,
    *,
    users: Iterable[int] = range(1, 7),
    experiments: Iterable[int] = (1, 2, 3),
    seed: int = 0,
    duration_s: float | None = None,
    rate_hz: float = DEFAULT_RATE_HZ,
    workers: int | None = None,
    drop_s: float = DEFAULT_DROP_S,
    write_logs: bool = True,
    progress: Callable[[int, int, str], None] | None = None,
    emulator_profile_path: Path | None = None,
    plant_seed: int | None = None,
    scheduler: str | None = None,
    patient_forms: Iterable[str] | None = None,
) -> Path:
    """Run the sessions, write ``out_dir/report.md`` (+ figures, observations.csv, logs/).

    ``patient_forms``: run the protocol once per form (``observations.csv`` gains ``patient_form``; the
    report's statistics are the first form's, followed by one table per form and the SAKF's ratio to
    the best paper observer per form and condition). ``None``: the emulator profile's own form.

    ``plant_seed``: every session's emulator draws its true robot and users from this seed (the robot
    ``identify --seed S`` measured) instead of from the session's own seed. Sessions are tasks of
    the :class:`~anklebot_hil.app.engine.Engine`: a LocalCluster of ``workers`` processes, or the
    Dask cluster at ``scheduler``; a session that fails twice is named in the report
    (``failed_sessions``)."""
    from anklebot_hil.evaluation.report import write_report

    profile: Profile = load_profile(profile_path)
    for e in experiments:
        get_experiment(e)
    for u in users:
        profile.user(u)
    forms: list[str | None] = [None] if patient_forms is None else list(patient_forms)
    for f in forms:
        with_patient_form(profile, f)  # an unknown form: ProfileError before anything runs
    specs = study_specs(list(users), list(experiments), seed, duration_s, forms)
    log_dir = out_dir / "logs" if write_logs else None
    results: list[dict] = []
    failed: dict[str, str] = {}
    preload = threading.Thread(target=_import_report_modules, name="report-imports", daemon=True)
    args = [
        (
            str(profile_path),
            s,
            rate_hz,
            drop_s,
            str(log_dir) if log_dir else None,
            str(emulator_profile_path) if emulator_profile_path else None,
            plant_seed,
        )
        for s in specs
    ]
    with Engine(scheduler, workers or min(len(specs), os.cpu_count() or 1)) as engine:
        out_dir.mkdir(parents=True, exist_ok=True)  # once the cluster answers: nothing written if not
        if log_dir is not None:
            log_dir.mkdir(exist_ok=True)
        preload.start()
        if progress is not None:
            progress(0, len(specs), "")
        for i, (key, r) in enumerate(engine.map(run_session, args, [s.key for s in specs]), 1):
            if isinstance(r, TaskFailure):
                failed[key] = r.error
            else:
                results.append(r)
            if progress is not None:
                progress(i, len(specs), key)
        preload.join()
        if not results:
            raise ValueError(f"every session failed: {next(iter(failed.values()))}")
        results.sort(key=lambda r: r["key"])
        flags = {r["key"]: r["flags"] for r in results}
        obs = obs_all = pd.DataFrame([o for r in results for o in r["observations"]])
        obs.to_csv(out_dir / "observations.csv", index=False)
        if forms[0] is not None:  # the full statistics on the first form; every form's tables after them
            results = [r for r in results if r["key"].endswith(f"_{forms[0]}")]
            obs = obs[obs["patient_form"] == forms[0]]
        diag = pd.DataFrame([d for r in results for d in r["diagnostics"]])
        diag.to_csv(out_dir / "diagnostics.csv", index=False)
        series = {r["key"]: r["figure"] for r in results}
        meta = {
            "drop_initial_s": drop_s,
            "synthetic_users": True,
            "title": "anklebot-hil study: the paper's protocol on the emulator",
            "profile": str(profile_path),
            "emulator_profile": str(emulator_profile_path or profile_path),
            "seed": seed,
            "plant_seed": "per session" if plant_seed is None else plant_seed,
            "tuning_seeds": tuning_seeds(),
            "sessions": len(results),
            "rate_hz": rate_hz,
            "feedforward": f"friction {profile.controller.friction_feedforward}, "
            f"gravity {profile.controller.gravity_feedforward}",
            "plot_sessions": [k for k in series if k.startswith("user1_")],
            "sessions_with_stop_flags": {r["key"]: r["stops"] for r in results if r["stops"]} or "none",
            "failed_sessions": failed or "none",
        }
        if forms[0] is not None:
            meta["patient_forms"] = ", ".join(str(f) for f in forms) + f" (statistics below: {forms[0]})"
        # on the cluster: its idle workers draw the figures while this process writes the text
        report = write_report(out_dir, obs, series, meta, diagnostics=diag, executor=engine.executor)
    if forms[0] is not None:
        from anklebot_hil.evaluation.patient_forms import append_forms_section

        append_forms_section(report, obs_all, [str(f) for f in forms], flags)
    return report


def tuning_seeds() -> dict[str, list[int]]:
    """Study seeds each observer was developed and tuned on (its catalog entry; the report says so)."""
    from anklebot_hil.observers.catalog import current

    return {s.display: list(s.tuned_on_seeds) for s in current().specs if s.tuned_on_seeds}
