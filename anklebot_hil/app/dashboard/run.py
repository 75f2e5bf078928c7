"""Start the dashboard process: Zenoh feed, aiohttp server, optional Foxglove bridge."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
from pathlib import Path

from aiohttp import web

from anklebot_hil.app.dashboard.access import Access, host_literal, is_loopback, new_token
from anklebot_hil.app.dashboard.feed import ZenohFeed, dashboard_config
from anklebot_hil.app.dashboard.server import Dashboard, parse_listen
from anklebot_hil.io.security.credentials import OBSERVER_USER, OPERATOR_USER

#: why ``--allow-remote --foxglove`` is refused (foxglove-sdk 0.30: its WebSocket server takes a TLS
#: server certificate but has no client authentication: no token, no client certificate, no hook to
#: turn a client away)
FOXGLOVE_REMOTE = (
    "--foxglove with --allow-remote: refused: the Foxglove WebSocket has no authentication, so anyone "
    "on the network could read the live patient stream; keep --listen on loopback (ssh -L to reach it)"
)


class DashboardError(ValueError):
    """Bad dashboard options (reported as one clear line)."""


async def _serve(dash: Dashboard, host: str, port: int, show: str, token: str | None) -> None:
    runner = web.AppRunner(dash.app(), access_log=None, handle_signals=False)
    await runner.setup()
    await web.TCPSite(runner, host, port).start()
    bound = runner.addresses[0][1] if runner.addresses else port  # port 0: the one the OS chose
    print(f"dashboard: http://{show}:{bound}/" + (f"?token={token}" if token else ""), flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    try:
        await stop.wait()
    finally:
        await runner.cleanup()


def run_dashboard(
    *,
    connect: str | None,
    device_id: str,
    listen: str = "127.0.0.1:8080",
    allow_remote: bool = False,
    zenoh_config: Path | None = None,
    operator: bool = False,
    foxglove: bool = False,
    foxglove_port: int = 8765,
    foxglove_every: int = 10,
    decimate: int = 10,
    push_hz: float = 40.0,
) -> None:
    """Serve until SIGINT/SIGTERM. Read-only (observer login) unless ``operator``; the token, when
    there is one (``operator`` or a non-loopback ``listen``), is printed once, in the URL."""
    host, port = parse_listen(listen)
    remote = not is_loopback(host)
    if remote and not allow_remote:
        raise DashboardError(
            f"--listen {listen}: not a loopback address; pass --allow-remote to serve it "
            "(a random access token is then required and printed)"
        )
    if remote and foxglove:
        raise DashboardError(FOXGLOVE_REMOTE)
    token = new_token() if operator or remote else None
    access = Access(token=token, operator=operator, private=remote, names=(host,))
    bridges = []
    if foxglove:
        try:
            from anklebot_hil.app.dashboard.foxglove_bridge import FoxgloveBridge
        except ImportError as exc:
            raise DashboardError(
                f"--foxglove needs foxglove-sdk: pip install 'anklebot-hil[foxglove]' ({exc})"
            ) from exc
        fox = FoxgloveBridge(host, foxglove_port, foxglove_every)  # where the page is: loopback
        bridges.append(fox)
        print(f"foxglove: ws://{host_literal(host)}:{fox.port} (Foxglove app: open connection, "
              "Foxglove WebSocket)", flush=True)  # fmt: skip
    role = OPERATOR_USER if operator else OBSERVER_USER
    feed = ZenohFeed(dashboard_config(connect, zenoh_config, role=role), device_id).start()
    dash = Dashboard(feed, access=access, decimate=decimate, push_hz=push_hz, bridges=bridges)
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host_literal(host)
    print("dashboard: " + ("operator controls on the page opened with this URL (token printed once)"
          if operator else "read-only (observer); --operator adds the controls"),
          file=sys.stderr, flush=True)  # fmt: skip
    try:
        asyncio.run(_serve(dash, host, port, shown, token))
    finally:
        feed.close()
        for b in bridges:
            b.close()
