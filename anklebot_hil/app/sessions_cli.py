"""``anklebot-hil sessions``: list, query and rebuild the session catalogue (evaluation/catalogue.py)."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from typing import Annotated

import typer

from anklebot_hil.app.cli_values import fail as _fail

sessions_app = typer.Typer(help="The session catalogue (DuckDB, beside the logs).", no_args_is_help=True)

DEFAULT_DB = Path("runs") / "sessions.duckdb"
DbOpt = Annotated[Path, typer.Option("--db", metavar="PATH", help="catalogue file")]


def _since(text: str | None) -> datetime | None:
    if text is None:
        return None
    try:
        return datetime.fromisoformat(text)
    except ValueError:
        _fail(f"sessions list: --since {text!r}: not a date (YYYY-MM-DD or YYYY-MM-DDTHH:MM)")


def _print(names: list[str], rows: list[dict]) -> None:
    typer.echo("\t".join(names))
    for r in rows:
        typer.echo("\t".join("" if r[n] is None else str(r[n]) for n in names))


@sessions_app.command("list")
def list_cmd(
    db: DbOpt = DEFAULT_DB,
    user: Annotated[int | None, typer.Option("--user", metavar="N", help="only this user")] = None,
    since: Annotated[
        str | None, typer.Option("--since", metavar="DATE", help="started on/after (UTC)")
    ] = None,
    flag: Annotated[
        str | None, typer.Option("--flag", metavar="NAME", help="only sessions that latched it")
    ] = None,
) -> None:
    """Sessions in the catalogue, newest first."""
    from anklebot_hil.evaluation.catalogue import Catalogue, CatalogueError

    try:
        rows = Catalogue(db).find(user=user, since=_since(since), flag=flag)
    except CatalogueError as exc:
        _fail(str(exc))
    names = [
        "start_utc",
        "user_id",
        "experiment",
        "device",
        "profile_name",
        "duration_s",
        "flags_latched",
        "path",
    ]
    _print(names, rows)
    typer.echo(f"{len(rows)} session(s)", err=True)


@sessions_app.command("query")
def query_cmd(
    sql: Annotated[str, typer.Argument(metavar="SQL", hidden=True)],  # described in the docstring (help)
    db: DbOpt = DEFAULT_DB,
) -> None:
    """Run SQL on the catalogue (tables ``sessions``, ``estimates``; read-only).

    SQL: one query, e.g. "select path, duration_s from sessions where user = 3"."""
    from anklebot_hil.evaluation.catalogue import Catalogue, CatalogueError

    try:
        names, rows = Catalogue(db).query(sql)
    except CatalogueError as exc:
        _fail(str(exc))
    _print(names, rows)


@sessions_app.command("index")
def index_cmd(
    directory: Annotated[Path, typer.Argument(metavar="DIR", help="directory of MCAP logs (recursive)")],
    db: Annotated[
        Path | None, typer.Option("--db", metavar="PATH", help="default: DIR/sessions.duckdb")
    ] = None,
) -> None:
    """Register every MCAP file under DIR (damaged files are listed, not fatal)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from anklebot_hil.evaluation.catalogue import Catalogue, CatalogueError, default_path

    if not directory.is_dir():
        _fail(f"sessions index: {directory}: not a directory")
    target = db or default_path(directory)
    console = Console(stderr=True)
    with Progress(
        TextColumn("[bold]indexing"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=console
    ) as bar:
        task = bar.add_task("index", total=None)

        def progress(done: int, total: int, _f: Path) -> None:
            bar.update(task, completed=done, total=total)

        try:
            res = Catalogue(target).index(directory, progress)
        except CatalogueError as exc:
            _fail(str(exc))
    for f, why in res.damaged:
        typer.echo(f"damaged: {why}" if why.startswith(str(f)) else f"damaged: {f}: {why}")
    typer.echo(f"{len(res.registered)} session(s) registered in {target}, {len(res.damaged)} damaged file(s)")
