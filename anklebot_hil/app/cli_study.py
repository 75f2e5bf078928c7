"""``anklebot-hil study`` and ``tune``: the paper's protocol on the emulator; the observers' tuning.

Registered on the root app in ``cli.py``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from anklebot_hil.app import cli_values as cv
from anklebot_hil.app.cli_common import (
    EmulatorProfileOpt,
    PatientFormOpt,
    ProfileOpt,
    load_cli_profile,
    say_profile,
)
from anklebot_hil.app.cli_values import fail as _fail
from anklebot_hil.app.engine import ClusterOpt, SchedulerOpt
from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ
from anklebot_hil.device.patient_forms import FORMS
from anklebot_hil.device.profile import DEFAULT_PROFILE


def _int_list(text: str, what: str) -> list[int]:
    """``"1-6"``, ``"1,3,5"`` or ``"1-3,5"`` -> sorted unique ints."""
    out: set[int] = set()
    try:
        for part in text.split(","):
            part = part.strip()
            if not part:
                continue
            lo, sep, hi = part.partition("-")
            out.update(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    except ValueError:
        _fail(f"--{what} {text!r}: expected e.g. 1-6 or 1,2,3")
    if not out:
        _fail(f"--{what} {text!r}: empty")
    return sorted(out)


def _form_list(text: str | None) -> list[str] | None:
    """``--patient-forms``: ``all`` or a comma list of known forms (``None``: the profile's own)."""
    if text is None:
        return None
    names = list(FORMS) if text.strip() == "all" else [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in FORMS]
    if bad or not names:
        _fail(
            f"--patient-forms {text!r}: unknown form {', '.join(bad) or '(none)'} "
            f"(one of {', '.join(FORMS)}, or all)"
        )
    return names


def study(
    output: Annotated[Path, typer.Option("--output", "-o", help="report directory", metavar="DIR")] = Path(
        "reports/study"
    ),
    users: Annotated[str, typer.Option(help="users, e.g. 1-6 or 1,3", metavar="LIST")] = "1-6",
    experiments: Annotated[str, typer.Option(help="experiments, e.g. 1,2,3", metavar="LIST")] = "1,2,3",
    seed: Annotated[
        int, typer.Option(parser=cv.seed(), help="study seed (per-session seeds derive from it)", metavar="N")
    ] = 0,
    duration: Annotated[
        float | None,
        typer.Option(
            parser=cv.seconds("--duration", 0.5, lo_open=False),
            help="seconds per session (default: the protocol's)",
            metavar="S",
        ),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(parser=cv.integer("--workers", 1), help="worker processes (default: CPUs)", metavar="N"),
    ] = None,
    cluster: ClusterOpt = True,
    scheduler: SchedulerOpt = None,
    logs: Annotated[bool, typer.Option("--logs/--no-logs", help="write one MCAP per session")] = True,
    rate: Annotated[
        float, typer.Option(parser=cv.rate_hz(), help="loop rate (Hz)", metavar="HZ")
    ] = DEFAULT_RATE_HZ,
    profile: ProfileOpt = DEFAULT_PROFILE,
    emulator_profile: EmulatorProfileOpt = None,
    plant_seed: Annotated[
        int | None,
        typer.Option(
            parser=cv.seed("--plant-seed"),
            help="emulated robot and users drawn from this seed in every session: the ones "
            "'identify --seed S' measured (default: drawn per session)",
            metavar="N",
        ),
    ] = None,
    patient_form: PatientFormOpt = None,
    patient_forms: Annotated[
        str | None,
        typer.Option(
            help="run the protocol once per form: a comma list (tracking,spastic,...) or 'all'; "
            "observations.csv then has a patient_form column and the report one table per form",
            metavar="LIST",
        ),
    ] = None,
) -> None:
    """The paper's protocol (users x Experiments 1-3) on the emulator in lockstep, then the report."""
    import time

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from anklebot_hil.app.engine import EngineError
    from anklebot_hil.app.study import run_study

    prof = load_cli_profile(profile)
    cv.check_rate(prof, rate)
    emu_prof = load_cli_profile(emulator_profile) if emulator_profile is not None else None
    user_list, exp_list = _int_list(users, "users"), _int_list(experiments, "experiments")
    if patient_form is not None and patient_forms is not None:
        _fail("--patient-form and --patient-forms: give one of them")
    form_list = _form_list(patient_forms if patient_forms is not None else patient_form)
    console = Console(stderr=True)
    t0 = time.perf_counter()
    bar = Progress(
        TextColumn("[bold]sessions"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.description}"),
        TimeElapsedColumn(),
        console=console,
    )
    task = bar.add_task("", total=len(user_list) * len(exp_list) * len(form_list or [None]))

    started: list[bool] = []

    def say_profiles() -> None:  # once the cluster is up: a refusal before it stays one line
        started.append(True)
        say_profile(prof, profile)
        if emu_prof is not None:
            say_profile(emu_prof, emulator_profile or "", "emulated plant from")

    def progress(done: int, total: int, key: str) -> None:  # shown once the cluster is up
        if not started:
            say_profiles()
            bar.start()
        bar.update(task, completed=done, total=total, description=f"last: {key}" if key else "")

    try:
        report = run_study(
            profile,
            output,
            users=user_list,
            experiments=exp_list,
            seed=seed,
            duration_s=duration,
            rate_hz=rate,
            workers=workers,
            write_logs=logs,
            progress=progress,
            emulator_profile_path=emulator_profile,
            plant_seed=plant_seed,
            scheduler=scheduler,
            patient_forms=form_list,
        )
    except (ValueError, KeyError, EngineError) as exc:
        if started:
            bar.stop()
        _fail(f"study: {exc}")
    if not started:
        say_profiles()
    bar.stop()
    n = len(user_list) * len(exp_list) * len(form_list or [None])
    console.print(f"{n} sessions in {time.perf_counter() - t0:.1f} s wall")
    if logs:
        console.print(f"session logs: {output / 'logs'}")
    typer.echo(f"report: {report}")


def tune(
    sessions: Annotated[
        list[Path], typer.Argument(metavar="SESSIONS", hidden=True)  # described in the docstring (help)
    ],
    output: Annotated[Path, typer.Option("--output", "-o", help="output directory", metavar="DIR")] = Path(
        "reports/tune"
    ),
    eval_sessions: Annotated[
        list[Path] | None,
        typer.Option(
            "--eval",
            help="held-out sessions (default: a seeded third of SESSIONS, by session)",
            metavar="FILE",
        ),
    ] = None,
    param: Annotated[
        list[str] | None,
        typer.Option(help="instance.param to tune, e.g. kf_int.q (default: every tunable)", metavar="NAME"),
    ] = None,
    trials: Annotated[
        int, typer.Option(parser=cv.integer("--trials", 1), help="trials per observer", metavar="N")
    ] = 100,
    seed: Annotated[
        int, typer.Option(parser=cv.seed(), help="sampler seed (same seed, same trials)", metavar="N")
    ] = 0,
    storage: Annotated[
        str | None,
        typer.Option(help="Optuna storage URL (default: sqlite in --output; resumable)", metavar="URL"),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(
            parser=cv.integer("--workers", 1), help="LocalCluster workers (default: CPUs)", metavar="N"
        ),
    ] = None,
    cluster: ClusterOpt = True,
    scheduler: SchedulerOpt = None,
) -> None:
    """Tune the observers' parameters on recorded sessions (replay, NRMSE vs the load cell, Optuna).

    SESSIONS: session MCAPs of one patient, or folders of them (a study's output)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from anklebot_hil.app.engine import EngineError
    from anklebot_hil.app.tune import TuneError, run_tune

    console = Console(stderr=True)
    bar = Progress(
        TextColumn("[bold]trials"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("best (mean over observers) {task.description}"),
        TimeRemainingColumn(),
        console=console,
    )
    task = bar.add_task("–", total=trials)

    def progress(done: int, total: int, best: float) -> None:  # the bar shows once the inputs are checked
        bar.start()
        bar.update(task, completed=done, total=total, description=f"{best:.4f}")

    try:
        res = run_tune(
            sessions,
            output,
            eval_sessions=eval_sessions or (),
            params=param or (),
            n_trials=trials,
            seed=seed,
            storage=storage,
            scheduler=scheduler,
            workers=workers,
            progress=progress,
        )
    except (TuneError, EngineError) as exc:
        _fail(f"tune: {exc}")
    finally:
        bar.stop()
    console.print(f"{res.trials} trials in {res.wall_s:.1f} s: {res.trials_per_min:.2f} trials/min")
    for r in res.results:
        console.print(f"{r.instance}: {r.verdict} {r.after}")
    if res.fragment is not None:
        typer.echo(f"observers: {res.fragment}")
    typer.echo(f"report: {res.report}")
