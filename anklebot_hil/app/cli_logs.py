"""``anklebot-hil analyze``, ``replay``, ``export`` and ``recover``: commands on recorded session logs.

Registered on the root app in ``cli.py``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from anklebot_hil.app import cli_values as cv
from anklebot_hil.app.cli_common import load_cli_profile, progress_bars, say_profile
from anklebot_hil.app.cli_values import fail as _fail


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
        with progress_bars(*cols) as bar:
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

    prof = load_cli_profile(profile) if profile is not None else None
    cols = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"))
    try:
        with progress_bars(*cols, TimeElapsedColumn()) as bar:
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
        say_profile(prof, profile or "")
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
