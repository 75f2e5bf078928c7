"""``anklebot-hil`` command line (typer): the root app, which registers each command from its module.

The commands live in ``cli_daemon`` (demo, run, doctor), ``cli_clients`` (monitor, dashboard),
``cli_study`` (study, tune) and ``cli_logs`` (analyze, replay, export, recover); the sub-apps in
``credentials``, ``identify_cli`` and ``sessions_cli``. What they share is in ``cli_common`` and
``cli_values``. The order below is the order of ``--help``.
"""

from __future__ import annotations

import typer

from anklebot_hil.app import cli_clients, cli_daemon, cli_logs, cli_study
from anklebot_hil.app.credentials import credentials_app
from anklebot_hil.app.identify_cli import identify_app
from anklebot_hil.app.sessions_cli import sessions_app

app = typer.Typer(
    help="Real-time hardware-in-the-loop daemon for Anklebot-class ankle robots.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # click's plain layout: a full-width description column at 80 columns
)

app.add_typer(credentials_app, name="credentials")
app.add_typer(identify_app, name="identify")  # issue 9
app.add_typer(sessions_app, name="sessions")  # issue 39
for command in (
    cli_daemon.demo,
    cli_daemon.run,
    cli_clients.monitor,
    cli_clients.dashboard,
    cli_daemon.doctor,
    cli_study.study,
    cli_study.tune,
    cli_logs.analyze,
    cli_logs.replay,
    cli_logs.export,
    cli_logs.recover,
):
    app.command()(command)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
