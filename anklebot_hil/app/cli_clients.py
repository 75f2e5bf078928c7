"""``anklebot-hil monitor`` and ``dashboard``: the Zenoh clients watching a running daemon.

Registered on the root app in ``cli.py``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from anklebot_hil.app import cli_values as cv
from anklebot_hil.app.cli_values import fail as _fail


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
