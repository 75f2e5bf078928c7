"""``anklebot-hil credentials``: create the operator/observer credentials and the lab certificates."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

credentials_app = typer.Typer(
    help="Zenoh credentials for the operator and observer roles (docs/security.md).", rich_markup_mode=None
)


@credentials_app.command("init")
def init(
    directory: Annotated[
        Path | None,
        typer.Option(help="credentials directory (default: $ANKLEBOT_HIL_CREDENTIALS_DIR)", metavar="DIR"),
    ] = None,
    force: Annotated[bool, typer.Option(help="replace existing credentials (new passwords)")] = False,
) -> None:
    """Create operator.json (0600), observer.json (0640) and the daemon's zenoh-users.txt (0600)."""
    from anklebot_hil.io.security.credentials import USERS_FILE, credentials_dir, init_credentials

    existed = (credentials_dir(directory) / USERS_FILE).exists()
    d = init_credentials(directory, force=force)
    typer.echo(f"{d}: {'kept existing' if existed and not force else 'created'} credentials")
    for name in ("operator.json", "observer.json", USERS_FILE):
        p = d / name
        typer.echo(f"  {p} {p.stat().st_mode & 0o777:o}")


@credentials_app.command("certs")
def certs(
    directory: Annotated[
        Path, typer.Argument(help="output directory, e.g. /etc/anklebot-hil/tls", metavar="DIR")
    ],
    daemon_host: Annotated[
        list[str] | None, typer.Option(help="address/name clients connect to", metavar="HOST")
    ] = None,
    operator: Annotated[
        list[str] | None, typer.Option(help="operator certificate CN (repeatable)", metavar="CN")
    ] = None,
    observer: Annotated[
        list[str] | None, typer.Option(help="observer certificate CN (repeatable)", metavar="CN")
    ] = None,
) -> None:
    """A lab CA + daemon/operator/observer certificates for deploy/zenoh-lab.json5 (mTLS)."""
    from anklebot_hil.io.security.certs import create_lab_pki

    out = create_lab_pki(
        directory,
        operators=tuple(operator or ["operator"]),
        observers=tuple(observer or ["observer"]),
        daemon_hosts=tuple(daemon_host or ["localhost", "127.0.0.1"]),
    )
    for name, issued in out.items():
        typer.echo(f"{name}: {issued.cert} {issued.key} ({issued.key.stat().st_mode & 0o777:o})")
    typer.echo(
        f"Move {directory}/ca-key.pem off the daemon host; `chown root:anklebot` the daemon's key (0640)\n"
        "and give each operator/observer their own cert + key (0600)."
    )
