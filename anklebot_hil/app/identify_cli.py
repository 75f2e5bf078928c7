"""``anklebot-hil identify friction | impedance | all`` (typer sub-app, registered in cli.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from anklebot_hil.app import cli_values as cv
from anklebot_hil.app.cli_common import PatientFormOpt, ProfileOpt
from anklebot_hil.app.engine import ClusterOpt, SchedulerOpt
from anklebot_hil.device.profile import (
    DEFAULT_PROFILE,
    Profile,
    ProfileError,
    load_profile,
    with_patient_form,
)

identify_app = typer.Typer(
    help="System identification (paper Sections 2.3, 2.3.1).", no_args_is_help=True, rich_markup_mode=None
)
OutOpt = Annotated[Path, typer.Option("-o", "--output", help="output directory", metavar="DIR")]
SeedOpt = Annotated[
    int, typer.Option(parser=cv.seed(), help="emulator seed (the plant identified)", metavar="N")
]


def _frf_duration(value: object) -> float:
    """``--duration``: finite, at least what the FRF fit needs (``identify.MIN_FRF_DURATION_S``)."""
    from anklebot_hil.identification.plan import MIN_FRF_DURATION_S

    parse = cv.seconds("--duration", MIN_FRF_DURATION_S, lo_open=False, why="the FRF fit's shortest record")
    return parse(value)  # type: ignore[return-value]


def _profile(path: Path) -> Profile:
    try:
        prof = load_profile(path)
    except ProfileError as exc:
        typer.secho(f"bad profile:\n{exc}", err=True, fg=typer.colors.RED)
        raise typer.Exit(2) from None
    typer.echo(f"profile: {prof.name} ({path})", err=True)
    return prof


def _emulated(prof: Profile, form: str | None) -> Profile:
    """The profile the identification runs on: ``prof`` with the emulated patient ``--patient-form``
    (the identified profile is written from ``prof``: the form is the emulator's, not the robot's)."""
    try:
        return with_patient_form(prof, form)
    except ProfileError as exc:
        typer.secho(str(exc), err=True, fg=typer.colors.RED)
        raise typer.Exit(2) from None


def _bar():  # noqa: ANN202
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeElapsedColumn(),
    )


def _written(written: dict[str, str], head: str = "") -> None:
    """What was written; exit 1 with one line saying why when identified.toml was not."""
    items = [f"{k}: {v}" for k, v in written.items() if k != "not_written"]
    typer.echo("; ".join(([head] if head else []) + items))
    if "profile" not in written:
        typer.secho(f"identified.toml not written: {written.get('not_written', '?')}", err=True, fg="red")
        raise typer.Exit(1)


def _refused(exc: Exception) -> None:
    typer.secho(f"refused (nothing moved): {exc}", err=True, fg=typer.colors.RED)
    raise typer.Exit(2)


@identify_app.command()
def friction(
    profile: ProfileOpt = DEFAULT_PROFILE,
    slope: Annotated[
        list[float] | None,
        typer.Option(
            parser=cv.number("--slope", 0.0, lo_open=True, unit="N m/s"),
            help="ramp slope h, N m/s (repeat)",
            metavar="H",
        ),
    ] = None,
    theta_max: Annotated[
        float | None,
        typer.Option(
            parser=cv.number("--theta-max", 0.0, lo_open=True, unit="rad"),
            help="ramp end angle, rad",
            metavar="RAD",
        ),
    ] = None,
    seed: SeedOpt = 0,
    output: OutOpt = Path("identification"),
) -> None:
    """Eq. 5 torque ramps in open-loop torque mode, both directions, each slope."""
    from anklebot_hil.app.identify import IdentifyError, Protocol, identify_friction
    from anklebot_hil.identification.report import write_outputs

    prof = _profile(profile)
    with _bar() as bar:
        task = bar.add_task("friction", total=1.0)
        try:
            fr = identify_friction(
                prof,
                slopes=slope,
                theta_max=theta_max,
                seed=seed,
                log_dir=output / "logs",
                progress=lambda t, tot: bar.update(task, completed=t / tot),
            )
        except IdentifyError as exc:
            _refused(exc)
    written = write_outputs(Protocol(friction=fr, users=[]), prof, output, 0)
    typer.echo(fr.theta_note)
    if fr.error:
        typer.secho(fr.error, err=True, fg=typer.colors.YELLOW)
    _written(written)


@identify_app.command()
def impedance(
    user: Annotated[str, typer.Option("--user", metavar="N")],
    mode: Annotated[str, typer.Option("--mode", help="passive | resistive", metavar="MODE")],
    profile: ProfileOpt = DEFAULT_PROFILE,
    duration: Annotated[
        float, typer.Option(parser=_frf_duration, help="perturbation length, s", metavar="S")
    ] = 60.0,
    amplitude: Annotated[
        float,
        typer.Option(
            parser=cv.number("--amplitude", 0.0, lo_open=True, unit="N m"),
            help="perturbation peak, N m",
            metavar="NM",
        ),
    ] = 7.7,
    seed: SeedOpt = 0,
    output: OutOpt = Path("identification"),
    patient_form: PatientFormOpt = None,
) -> None:
    """Random-torque perturbation at theta_ref = 0 and the Eq. 6 fit (uses the profile's friction)."""
    from anklebot_hil.app.identify import IdentifyError, Protocol, identify_impedance
    from anklebot_hil.identification.report import write_outputs

    prof = _profile(profile)
    emulated = _emulated(prof, patient_form)
    with _bar() as bar:
        task = bar.add_task(f"user {user} {mode}", total=1.0)
        try:
            r = identify_impedance(
                emulated,
                user,
                mode,
                duration_s=duration,
                amplitude=amplitude,
                seed=seed,
                log_dir=output / "logs",
                progress=lambda t, tot: bar.update(task, completed=t / tot),
            )
        except IdentifyError as exc:
            _refused(exc)
    written = write_outputs(Protocol(impedance=[r]), prof, output, duration)
    if r.warning:
        typer.secho(f"warning: user {r.user}: {r.warning}", err=True, fg=typer.colors.YELLOW)
    if r.error:
        typer.secho(r.error, err=True, fg=typer.colors.YELLOW)
    _written(written)


@identify_app.command(name="all")
def all_(
    profile: ProfileOpt = DEFAULT_PROFILE,
    output: OutOpt = Path("identification"),
    duration: Annotated[
        float,
        typer.Option(parser=_frf_duration, help="perturbation length per run, s (paper: 60)", metavar="S"),
    ] = 60.0,
    user: Annotated[
        list[str] | None, typer.Option(help="users (default: all in the profile)", metavar="N")
    ] = None,
    seed: SeedOpt = 0,
    compare_study: Annotated[
        bool,
        typer.Option(
            "--compare-study/--no-compare-study",
            help="then run the study with the input and with the identified profile (same seeds, the "
            "same emulated robot) and add the NRMSE comparison to report.md",
        ),
    ] = False,
    study_duration: Annotated[
        float | None,
        typer.Option(
            parser=cv.seconds("--study-duration", 0.5, lo_open=False),
            help="seconds per study session (default: the protocol's)",
            metavar="S",
        ),
    ] = None,
    friction: Annotated[
        bool | None,
        typer.Option(
            "--friction/--no-friction",
            help="run the Eq. 5 ramps (default: only if the profile's friction is not identified yet)",
        ),
    ] = None,
    cluster: ClusterOpt = True,
    scheduler: SchedulerOpt = None,
    patient_form: PatientFormOpt = None,
) -> None:
    """Friction, then each user named (default: all) x passive, resistive; writes identified.toml (the
    users not named kept from the input profile) + report.md."""
    from anklebot_hil.app.identify import IdentifyError, identify_all
    from anklebot_hil.identification.report import write_outputs

    prof = _profile(profile)
    tasks: dict[str, int] = {}
    with _bar() as bar:

        def progress(name: str, t: float, total: float) -> None:
            if name not in tasks:
                tasks[name] = bar.add_task(name, total=1.0)
            bar.update(tasks[name], completed=t / total)

        try:
            proto = identify_all(
                _emulated(prof, patient_form),
                output,
                users=user,
                duration_s=duration,
                seed=seed,
                friction=friction,
                progress=progress,
            )
        except IdentifyError as exc:
            _refused(exc)
    written = write_outputs(proto, prof, output, duration)
    for r in proto.impedance:
        if r.warning:
            typer.secho(f"warning: user {r.user}: {r.warning}", err=True, fg=typer.colors.YELLOW)
    _written(written, f"wall time {proto.wall_s:.0f} s")
    if compare_study:
        _compare(profile, Path(written["profile"]), output, seed, user, study_duration, scheduler)


def _compare(
    profile: Path,
    identified: Path,
    output: Path,
    seed: int,
    users: list[str] | None,
    duration: float | None,
    scheduler: str | None = None,
) -> None:
    """The three studies (input, identified, emulator-truth profile), then the comparison section
    appended to report.md."""
    import time

    from anklebot_hil.app.identify_compare import comparison_section, run_comparison

    t0 = time.perf_counter()
    tasks: dict[str, int] = {}
    from anklebot_hil.app.engine import EngineError

    with _bar() as bar:

        def progress(name: str, done: int, total: int) -> None:
            if name not in tasks:
                tasks[name] = bar.add_task(f"study, {name} profile", total=total)
            bar.update(tasks[name], completed=done)

        try:
            c = run_comparison(
                profile,
                identified,
                output,
                plant_seed=seed,
                seed=seed,
                users=[int(u) for u in users] if users else range(1, 7),
                duration_s=duration,
                progress=progress,
                scheduler=scheduler,
            )
        except EngineError as exc:
            typer.secho(f"identify: {exc}", err=True, fg=typer.colors.RED)
            raise typer.Exit(2) from None
    with (output / "report.md").open("a") as f:
        f.write("\n" + "\n".join(comparison_section(c, seed, seed)) + "\n")
    typer.echo(
        f"study comparison ({time.perf_counter() - t0:.0f} s): mean NRMSE ratio identified/default "
        f"{c.mean_ratio:.2f}, never worse: {c.never_worse}; report: {output / 'report.md'}"
    )
