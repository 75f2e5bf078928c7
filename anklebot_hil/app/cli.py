"""``anklebot-hil`` command line (typer)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import orjson
import typer

from anklebot_hil.app import cli_values as cv
from anklebot_hil.app.cli_values import fail as _fail
from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ
from anklebot_hil.device.patient_forms import CLI_HELP, FORMS
from anklebot_hil.device.profile import (
    DEFAULT_PROFILE,
    Profile,
    ProfileError,
    load_profile,
    with_patient_form,
)

app = typer.Typer(
    help="Real-time hardware-in-the-loop daemon for Anklebot-class ankle robots.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # click's plain layout: a full-width description column at 80 columns
)

from anklebot_hil.app.credentials import credentials_app  # noqa: E402

app.add_typer(credentials_app, name="credentials")

#: the packaged profile, shown by name in --help (its path is printed when a command uses it)
PROFILE_DEFAULT_HELP = "packaged anklebot"
ProfileOpt = Annotated[
    Path,
    typer.Option(
        "--profile", help="device profile (TOML)", metavar="FILE", show_default=PROFILE_DEFAULT_HELP
    ),
]
EmulatorProfileOpt = Annotated[
    Path | None,
    typer.Option(help="profile the emulator's true plant derives from (default: --profile)", metavar="FILE"),
]
PatientFormOpt = Annotated[str | None, typer.Option("--patient-form", help=CLI_HELP, metavar="NAME")]

from anklebot_hil.app.engine import ClusterOpt, SchedulerOpt  # noqa: E402
from anklebot_hil.app.identify_cli import identify_app  # noqa: E402 - sub-app (issue 9)

app.add_typer(identify_app, name="identify")

from anklebot_hil.app.sessions_cli import sessions_app  # noqa: E402 - sub-app (issue 39)

app.add_typer(sessions_app, name="sessions")


@contextmanager
def _bars(*columns: Any) -> Iterator[Any]:
    """Rich progress bars on stderr; on an error they are removed first, so that the error's one line
    is all the command prints."""
    from rich.console import Console
    from rich.progress import Progress

    with Progress(*columns, console=Console(stderr=True)) as bar:
        try:
            yield bar
        except BaseException:
            for task in list(bar.task_ids):
                bar.remove_task(task)
            raise


def _load_profile(path: Path, patient_form: str | None = None) -> Profile:
    try:
        return with_patient_form(load_profile(path), patient_form)
    except ProfileError as exc:
        _fail(str(exc))  # "FILE: field: reason", one line per problem


def _say_profile(prof: Profile, path: Path | str, what: str = "profile") -> None:
    """One line on stderr: the profile a command uses (after its checks: an error stays one line)."""
    typer.echo(f"{what}: {prof.name} ({path})", err=True)


@app.command()
def demo(
    experiment: Annotated[
        int,
        typer.Option(
            "--experiment",
            "-e",
            parser=cv.integer("--experiment", 1, 3),
            help="1 sine, 2/3 gait",
            metavar="N",
        ),
    ] = 1,
    user: Annotated[
        int,
        typer.Option("--user", "-u", parser=cv.integer("--user", 1), help="synthetic user 1-6", metavar="N"),
    ] = 1,
    duration: Annotated[
        float | None,
        typer.Option(parser=cv.seconds("--duration"), help="seconds (default: the protocol's)", metavar="S"),
    ] = None,
    realtime: Annotated[
        bool, typer.Option("--realtime", help="wall-clock 2 kHz instead of lockstep")
    ] = False,
    seed: Annotated[int, typer.Option(parser=cv.seed(), help="emulator seed", metavar="N")] = 0,
    output: Annotated[Path, typer.Option("--output", "-o", help="output directory", metavar="DIR")] = Path(
        "runs"
    ),
    rate: Annotated[
        float, typer.Option(parser=cv.rate_hz(), help="loop rate (Hz)", metavar="HZ")
    ] = DEFAULT_RATE_HZ,
    profile: ProfileOpt = DEFAULT_PROFILE,
    fault: Annotated[
        list[str] | None,
        typer.Option(parser=cv.fault_spec, help="emulator fault, e.g. drop:encoder@2.0+0.5", metavar="SPEC"),
    ] = None,
    log: Annotated[bool, typer.Option("--log/--no-log", help="write an MCAP session log")] = True,
    zenoh: Annotated[bool, typer.Option("--zenoh/--no-zenoh", help="publish on Zenoh (loopback)")] = False,
    zenoh_config: Annotated[Path | None, typer.Option(help="Zenoh JSON5 config", metavar="FILE")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as JSON")] = False,
    rt_priority: Annotated[
        int | None,
        typer.Option(
            parser=cv.fifo_priority("--rt-priority"),
            help="--realtime: SCHED_FIFO priority for the loop (needs root/CAP_SYS_NICE)",
            metavar="N",
        ),
    ] = None,
    emulator: Annotated[
        str | None,
        typer.Option(
            help="--realtime: where the emulator runs: 'process' (default; its own process and GIL, "
            "frames over shared memory) or 'thread' (beside the loop, sharing its GIL; for comparison)",
            metavar="KIND",
        ),
    ] = None,
    emulator_profile: EmulatorProfileOpt = None,
    plant_seed: Annotated[
        int | None,
        typer.Option(
            help="emulated robot and user drawn from this seed: the ones 'identify --seed S' measured "
            "(default: --seed); lockstep or --emulator thread",
            metavar="N",
        ),
    ] = None,
    patient_form: PatientFormOpt = None,
) -> None:
    """Emulator + daemon together: Experiment 1, user 1, lockstep, 60 s by default.

    With --realtime the loop runs on the wall clock and the emulator in its own process
    (docs/hot-path.md, "The pieces"); lockstep keeps both in one process.
    """
    from anklebot_hil.app.demo import run_demo
    from anklebot_hil.app.preflight import preflight_demo

    if emulator is not None and emulator not in ("process", "thread"):
        _fail(f"--emulator {emulator!r}: expected 'process' or 'thread'")
    if emulator is not None and not realtime:
        _fail("--emulator applies to --realtime only (lockstep runs the emulator in-process)")
    if plant_seed is not None and realtime and emulator != "thread":
        _fail("--plant-seed needs an in-process emulator: lockstep or --realtime --emulator thread")
    prof = _load_profile(profile, patient_form)
    cv.check_rate(prof, rate)  # before the I/O process and the emulator start
    if realtime and prof.can.protocol == "canopen":
        _fail(f"{profile}: can.protocol = canopen runs lockstep only (drop --realtime)")
    emu_prof = _load_profile(emulator_profile, patient_form) if emulator_profile else None
    try:
        preflight_demo(prof, profile, user, output, zenoh, zenoh_config)
    except ProfileError as exc:
        _fail(str(exc))
    _say_profile(prof, profile)
    if emu_prof is not None:
        _say_profile(emu_prof, emulator_profile or "", "emulated plant from")
    from anklebot_hil.device.canopen_hardware import CanopenConfigError

    try:
        summary = run_demo(
            prof,
            experiment=experiment,
            user=user,
            duration_s=duration,
            realtime=realtime,
            seed=seed,
            output=output,
            rate_hz=rate,
            faults=fault or [],
            log=log,
            zenoh=zenoh,
            zenoh_config=zenoh_config,
            quiet=as_json,
            profile_path=profile,
            rt_priority=rt_priority,
            emulator=emulator or "process",
            emulator_profile=emu_prof,
            emulator_profile_path=emulator_profile,
            plant_seed=plant_seed,
        )
    except CanopenConfigError as exc:  # the CANopen start-up: one line saying what to fix
        _fail(str(exc))
    if as_json:
        sys.stdout.write(
            orjson.dumps(summary, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY).decode()
        )
        sys.stdout.write("\n")
    if "error" in summary:  # the I/O process did not finish the log in time (docs/shutdown-and-errors.md)
        from anklebot_hil.app.service import EXIT_IO

        raise typer.Exit(EXIT_IO)


@app.command()
def run(
    config: Annotated[Path, typer.Option("--config", "-c", help="daemon config (TOML)", metavar="FILE")],
    duration: Annotated[
        float | None,
        typer.Option(parser=cv.seconds("--duration"), help="stop after this many seconds", metavar="S"),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON summary at exit")] = False,
) -> None:
    """The service entry point: bus, profile, Zenoh and logs from the config file."""
    from anklebot_hil.app.config import load_config
    from anklebot_hil.app.preflight import preflight_config
    from anklebot_hil.app.service import run_service

    try:
        cfg = load_config(config)
        prof = load_profile(cfg.profile)
        preflight_config(cfg, prof, config)  # before any process is spawned
    except ProfileError as exc:
        _fail(str(exc))  # "FILE: field: reason", exit 2
    _say_profile(prof, cfg.profile)
    code = run_service(cfg, prof, duration_s=duration, as_json=as_json)
    raise typer.Exit(code)


@app.command()
def monitor(
    connect: Annotated[
        str | None,
        typer.Option(help="Zenoh endpoint of the daemon (default tcp/127.0.0.1:7447)", metavar="ENDPOINT"),
    ] = None,
    device_id: Annotated[
        str, typer.Option(help="device id (key prefix anklebot/<id>/)", metavar="ID")
    ] = "anklebot01",
    duration: Annotated[
        float | None,
        typer.Option(parser=cv.seconds("--duration"), help="stop after this many seconds", metavar="S"),
    ] = None,
    plain: Annotated[bool, typer.Option("--plain", help="one text line per second (no full screen)")] = False,
    zenoh_config: Annotated[
        Path | None,
        typer.Option(help="Zenoh JSON5 config for the monitor's session (e.g. credentials)", metavar="FILE"),
    ] = None,
    operator: Annotated[
        bool,
        typer.Option("--operator", help="log in with the operator credential (default: the observer's)"),
    ] = False,
) -> None:
    """Live terminal dashboard: a Zenoh subscriber in its own process."""
    from anklebot_hil.app.monitor import MonitorError, monitor_login, run_monitor

    try:
        login = monitor_login(connect, zenoh_config, operator)
        run_monitor(device_id=device_id, duration_s=duration, plain=plain, login=login)
    except MonitorError as exc:
        _fail(f"monitor: {exc}", 1)


@app.command()
def dashboard(
    connect: Annotated[
        str | None, typer.Option(help="Zenoh endpoint of the daemon", metavar="ENDPOINT")
    ] = None,
    device_id: Annotated[
        str, typer.Option(help="device id (key prefix anklebot/<id>/)", metavar="ID")
    ] = "anklebot01",
    listen: Annotated[
        str, typer.Option(help="HOST:PORT of the page (loopback by default)", metavar="HOST:PORT")
    ] = "127.0.0.1:8080",
    allow_remote: Annotated[
        bool,
        typer.Option(
            "--allow-remote",
            help="allow a non-loopback --listen: every request then needs the printed token "
            "(refused with --foxglove)",
        ),
    ] = False,
    zenoh_config: Annotated[
        Path | None,
        typer.Option(
            help="Zenoh JSON5 config for the dashboard's session, used as is (its own credentials)",
            metavar="FILE",
        ),
    ] = None,
    operator: Annotated[
        bool,
        typer.Option(
            "--operator",
            help="operator controls (start/stop, mode, motor, reset faults) on the page opened with the "
            "printed URL (a per-start token); Zenoh login as operator. Default: read-only, observer login",
        ),
    ] = False,
    foxglove: Annotated[
        bool,
        typer.Option(
            "--foxglove",
            help="also serve Foxglove's WebSocket protocol, on the --listen host (loopback only: it has no "
            "authentication)",
        ),
    ] = False,
    foxglove_port: Annotated[int, typer.Option(help="Foxglove WebSocket port", metavar="PORT")] = 8765,
    foxglove_every: Annotated[
        int, typer.Option(min=1, help="Foxglove: send every N-th cycle", metavar="N")
    ] = 10,
) -> None:
    """Browser dashboard (and optionally Foxglove live) in its own process, fed from Zenoh.

    Read-only by default; with --operator the page opened with the printed URL (it carries a token
    made for this start) gets the controls. Host and Origin are checked on every request."""
    from anklebot_hil.app.dashboard.run import DashboardError, run_dashboard

    try:
        run_dashboard(
            connect=connect,
            device_id=device_id,
            listen=listen,
            allow_remote=allow_remote,
            zenoh_config=zenoh_config,
            operator=operator,
            foxglove=foxglove,
            foxglove_port=foxglove_port,
            foxglove_every=foxglove_every,
        )
    except (DashboardError, ValueError, OSError) as exc:  # bad option, credential, port in use
        _fail(f"dashboard: {exc}")


@app.command()
def doctor(
    config: Annotated[
        Path | None, typer.Option("--config", "-c", help="daemon config (TOML)", metavar="FILE")
    ] = None,
) -> None:
    """Check this host for running the service and say what to fix (non-zero exit if it cannot run)."""
    from anklebot_hil.app.doctor import run_doctor

    code, lines = run_doctor(config)
    for line in lines:
        typer.echo(line)
    raise typer.Exit(code)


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


@app.command()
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

    prof = _load_profile(profile)
    cv.check_rate(prof, rate)
    emu_prof = _load_profile(emulator_profile) if emulator_profile is not None else None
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

    def say_profile() -> None:  # once the cluster is up: a refusal before it stays one line
        started.append(True)
        _say_profile(prof, profile)
        if emu_prof is not None:
            _say_profile(emu_prof, emulator_profile or "", "emulated plant from")

    def progress(done: int, total: int, key: str) -> None:  # shown once the cluster is up
        if not started:
            say_profile()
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
        say_profile()
    bar.stop()
    n = len(user_list) * len(exp_list) * len(form_list or [None])
    console.print(f"{n} sessions in {time.perf_counter() - t0:.1f} s wall")
    if logs:
        console.print(f"session logs: {output / 'logs'}")
    typer.echo(f"report: {report}")


@app.command()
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


@app.command()
def analyze(
    files: Annotated[
        list[Path], typer.Argument(metavar="FILE", hidden=True)  # described in the docstring (help)
    ],
    output: Annotated[Path, typer.Option("--output", "-o", help="report directory", metavar="DIR")] = Path(
        "reports/analyze"
    ),
    drop: Annotated[
        float,
        typer.Option(
            parser=cv.seconds("--drop", lo_open=False),
            help="seconds dropped at the start of each mode segment",
            metavar="S",
        ),
    ] = 2.0,
) -> None:
    """The study report (NRMSE, lag, statistics, figures) from recorded sessions.

    FILE...: session MCAP files (a directory stands for its *.mcap).
    """
    import pandas as pd
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn

    from anklebot_hil.evaluation.analyze import AnalyzeError, analyze_files
    from anklebot_hil.evaluation.report import too_few_sessions
    from anklebot_hil.evaluation.stats import clean_observations

    notes: list[str] = []
    profiles: list[str] = []
    cols = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    try:
        with _bars(*cols) as bar:
            loading = bar.add_task("sessions", total=None)
            writing = bar.add_task("report", total=1, start=False)

            def progress(done: int, total: int, key: str) -> None:
                bar.update(loading, completed=done, total=total, description=f"sessions (last: {key})")
                if done == total:
                    bar.start_task(writing)

            report = analyze_files(
                files, output, drop_s=drop, notes=notes, profiles=profiles, progress=progress
            )
            bar.update(writing, completed=1)
    except (AnalyzeError, OSError) as exc:
        _fail(f"analyze: {exc}")
    for p in profiles:
        typer.echo(f"profile: {p}", err=True)
    few = too_few_sessions(clean_observations(pd.read_csv(output / "observations.csv"))[0])
    for line in few or []:
        typer.echo(line)
    for note in notes:  # damaged logs: what was used (docs/shutdown-and-errors.md)
        typer.secho(f"analyze: {note}", err=True, fg=typer.colors.YELLOW)
    typer.echo(f"report: {report}")


@app.command()
def replay(
    file: Annotated[
        Path, typer.Argument(help="a session MCAP file", exists=True, dir_okay=False, metavar="FILE")
    ],
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            parser=cv.observer_set,
            help="observer.param=value, e.g. kf_int.q=0.5 or gmo_act.K_I=8 (repeatable)",
            metavar="NAME=VALUE",
        ),
    ] = None,
    output: Annotated[
        Path | None,
        typer.Option("--output", "-o", help="write the replayed session here (MCAP)", metavar="OUT"),
    ] = None,
    profile: Annotated[
        Path | None,
        typer.Option("--profile", help="device profile (default: the one in the log)", metavar="FILE"),
    ] = None,
) -> None:
    """Re-run the observers on a recorded session (same code as the daemon) and compare NRMSE."""
    from rich.console import Console
    from rich.progress import BarColumn, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from anklebot_hil.evaluation.replay import ReplayError, comparison_rows, fmt, replay_file, write_replay

    prof = _load_profile(profile) if profile is not None else None
    cols = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"))
    try:
        with _bars(*cols, TimeElapsedColumn()) as bar:
            tasks = {"read": bar.add_task(f"reading {file.name}", total=1.0)}
            tasks["replay"] = bar.add_task("replaying the observers", total=1.0, start=False)

            def progress(stage: str, fraction: float) -> None:
                if stage == "replay":
                    bar.start_task(tasks["replay"])
                bar.update(tasks[stage], completed=fraction)

            res = replay_file(file, set_ or [], profile=prof, progress=progress)
    except ReplayError as exc:
        _fail(f"replay: {exc}")
    if res.note is not None:
        typer.secho(f"replay: {res.note}", err=True, fg=typer.colors.YELLOW)
    if prof is None:
        from anklebot_hil.io.mcap_log import profile_of_log

        typer.echo(f"profile: {profile_of_log(res.metadata)}", err=True)
    else:
        _say_profile(prof, profile or "")
    console = Console()
    same = res.identical
    n = len(res.records)
    if all(same.values()):
        k = len(same)
        console.print(f"{n} cycles replayed: all {k} estimates identical to the recorded ones (bit for bit)")
    else:
        diff = res.max_abs_diff()
        changed = ", ".join(f"{c} (max |Δ| {diff[c]:.3g} N m)" for c, ok in same.items() if not ok)
        console.print(f"{n} cycles replayed; estimates differ from the recorded ones: {changed}")
    if set_:
        console.print("overrides: " + ", ".join(set_))
    t = Table(title="NRMSE (Eq. 16) and lag (s) per mode segment: recorded → replayed")
    for c in ("mode", "model", "estimator", "NRMSE rec", "NRMSE rep", "lag rec", "lag rep"):
        t.add_column(c, justify="right", no_wrap=True)
    for r in comparison_rows(res):
        t.add_row(
            r["mode"],
            r["model"],
            r["estimator"],
            fmt(r["nrmse_before"]),
            fmt(r["nrmse_after"]),
            f"{r['lag_before_s']:+.3f}",
            f"{r['lag_after_s']:+.3f}",
        )
    console.print(t)
    if output is not None:
        console.print(f"replayed session: {write_replay(res, output)}")


@app.command()
def export(
    file: Annotated[Path, typer.Argument(help="a session MCAP file", metavar="FILE")],
    format_: Annotated[
        str, typer.Option("--format", "-f", help="parquet, csv or mat", metavar="FORMAT")
    ] = "parquet",
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="output directory (default: beside FILE)", metavar="DIR"),
    ] = None,
) -> None:
    """Per-cycle table, events and command audit of a session log as Parquet, CSV or MATLAB .mat."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from anklebot_hil.evaluation.export import ExportError, check_input, export_session

    try:
        check_input(file, format_)  # before the progress bar
        with Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            TextColumn("{task.percentage:>3.0f}%"),
            TimeElapsedColumn(),
            console=Console(stderr=True),
        ) as bar:
            tasks = {"read": bar.add_task(f"reading {file.name}", total=1.0)}
            tasks["write"] = bar.add_task(f"writing {format_}", total=1.0, start=False)

            def progress(stage: str, fraction: float) -> None:
                if stage == "write":
                    bar.update(tasks["read"], completed=1.0)
                    bar.start_task(tasks["write"])
                bar.update(tasks[stage], completed=fraction)

            res = export_session(file, format_, out, progress=progress)
    except ExportError as exc:
        _fail(f"export: {exc}")
    if res.note is not None:
        typer.secho(f"export: {res.note}", err=True, fg=typer.colors.YELLOW)
    rows = ", ".join(f"{name} {n}" for name, n in res.rows.items())
    typer.echo(f"{file}: {rows} rows -> " + ", ".join(map(str, res.paths)))


@app.command()
def recover(
    file: Annotated[
        Path, typer.Argument(help="a session MCAP file (e.g. left by a killed daemon)", metavar="FILE")
    ],
    output: Annotated[
        Path | None, typer.Option("--output", "-o", help="default: FILE.recovered.mcap", metavar="OUT")
    ] = None,
) -> None:
    """Rewrite what a killed or damaged log still holds as a finished, indexed MCAP file."""
    from anklebot_hil.io.mcap_damage import LogError
    from anklebot_hil.io.mcap_recover import recover as recover_file

    out = output or file.with_suffix(".recovered.mcap")
    try:
        rep = recover_file(file, out)
    except LogError as exc:
        _fail(f"recover: {exc}")
    n = rep.rows
    if n == 0:
        out.unlink(missing_ok=True)
        _fail(f"recover: {file}: no usable cycles on /state" + (f" ({rep.error})" if rep.error else ""))
    state = "finished" if rep.complete else f"unfinished: {rep.error}" if rep.error else "unfinished"
    typer.echo(f"{file} ({state}): {n} cycles, {sum(rep.messages.values())} messages -> {out}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
