"""What the ``anklebot-hil`` commands share: the profile options, loading a profile with a one-line
error, the line naming the profile used, and progress bars that vanish before an error."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

from anklebot_hil.app.cli_values import fail
from anklebot_hil.device.patient_forms import CLI_HELP
from anklebot_hil.device.profile import Profile, ProfileError, load_profile, with_patient_form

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


@contextmanager
def progress_bars(*columns: Any) -> Iterator[Any]:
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


def load_cli_profile(path: Path, patient_form: str | None = None) -> Profile:
    """The profile at ``path`` (with ``--patient-form``), or exit 2 with its one-line error."""
    try:
        return with_patient_form(load_profile(path), patient_form)
    except ProfileError as exc:
        fail(str(exc))  # "FILE: field: reason", one line per problem


def say_profile(prof: Profile, path: Path | str, what: str = "profile") -> None:
    """One line on stderr: the profile a command uses (after its checks: an error stays one line)."""
    typer.echo(f"{what}: {prof.name} ({path})", err=True)
