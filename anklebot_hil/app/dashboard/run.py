"""Start the dashboard process: Zenoh feed, aiohttp server, optional Foxglove bridge."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import sys
from pathlib import Path

from aiohttp import web

from anklebot_hil.app.dashboard.feed import ZenohFeed, dashboard_config
from anklebot_hil.app.dashboard.server import Dashboard, is_loopback, new_token, parse_listen


class DashboardError(ValueError):
    """Bad dashboard options (reported as one clear line)."""


async def _serve(dash: Dashboard, host: str, port: int, url: str) -> None:
    runner = web.AppRunner(dash.app(), access_log=None, handle_signals=False)
    await runner.setup()
    site = web.TCPSite(runner, host, port)
    await site.start()
    server = site._server
    socks = getattr(server, "sockets", None) or []
    bound = socks[0].getsockname()[1] if socks else port
    print(url.replace(f":{port}/", f":{bound}/"), flush=True)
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
    foxglove: bool = False,
    foxglove_port: int = 8765,
    foxglove_every: int = 10,
    decimate: int = 10,
    push_hz: float = 40.0,
) -> None:
    host, port = parse_listen(listen)
    token = None
    if not is_loopback(host):
        if not allow_remote:
            raise DashboardError(
                f"--listen {listen}: not a loopback address; pass --allow-remote to serve it "
                "(a random access token is then required and printed)"
            )
        token = new_token()
    bridges = []
    if foxglove:
        try:
            from anklebot_hil.app.dashboard.foxglove_bridge import FoxgloveBridge
        except ImportError as exc:
            raise DashboardError(
                f"--foxglove needs foxglove-sdk: pip install 'anklebot-hil[foxglove]' ({exc})"
            ) from exc
        fox = FoxgloveBridge("127.0.0.1" if token is None else host, foxglove_port, foxglove_every)
        bridges.append(fox)
        print(f"foxglove: ws://127.0.0.1:{fox.port} (Foxglove app: open connection, Foxglove WebSocket)",
              flush=True)  # fmt: skip
    feed = ZenohFeed(dashboard_config(connect, zenoh_config), device_id).start()
    dash = Dashboard(feed, token=token, decimate=decimate, push_hz=push_hz, bridges=bridges)
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    url = f"http://{shown}:{port}/" + (f"?token={token}" if token else "")
    if token:
        print(f"access token: {token}", file=sys.stderr, flush=True)
    try:
        asyncio.run(_serve(dash, host, port, f"dashboard: {url}"))
    finally:
        feed.close()
        for b in bridges:
            b.close()
