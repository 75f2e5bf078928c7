"""Only the page the operator opened can command through the dashboard (issue 36, points 1 and 6).

A foreign web page (Origin), a DNS-rebinding name (Host), a page without the per-start token and a
read-only dashboard never reach the daemon's command path: a real Zenoh publisher whose command
inbox is polled by a recording control stands in for the daemon. Plus the CLI's Foxglove binding.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiohttp
import orjson
import pytest
from helpers.dashlib import DEVICE, next_msg, open_stack, serve, until

from anklebot_hil.app.dashboard.access import Access
from anklebot_hil.app.dashboard.feed import ZenohFeed, dashboard_config
from anklebot_hil.app.dashboard.server import Dashboard
from anklebot_hil.commands.inbox import CommandInbox
from anklebot_hil.core.record import RecordRing
from anklebot_hil.device.resources import DEFAULT_ZENOH_CONFIG
from anklebot_hil.io.security.credentials import init_credentials, secure_daemon_config
from anklebot_hil.io.streaming import Publisher, load_config
from anklebot_hil.io.streaming.session import free_loopback_port, write_peer_config

CLI = str(Path(sys.executable).with_name("anklebot-hil"))
TOKEN = "per-start-token-0123456789"
ENABLE = {"type": "cmd", "id": 1, "verb": "enable_motor", "args": {}}


class Control:
    """The daemon's control surface: records what was applied (every verb succeeds)."""

    def __init__(self) -> None:
        self.applied: list[str] = []

    def __getattr__(self, verb: str) -> Any:
        def apply(*args: Any) -> tuple[bool, str]:
            self.applied.append(verb)
            return True, f"{verb} applied"

        return apply


@pytest.fixture
def daemon(tmp_path: Path) -> Iterator[dict[str, Any]]:
    """Publisher + feed whose command inbox a thread polls as the loop would."""
    inbox, control, stop = CommandInbox(timeout_s=5.0), Control(), threading.Event()

    def loop() -> None:
        while not stop.wait(0.001):
            inbox.poll(control)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    try:
        with open_stack(tmp_path, inbox) as st:
            yield {**st, "control": control}
    finally:
        stop.set()
        th.join(2)


def reached(d: dict[str, Any]) -> int:
    """Commands that reached the daemon's inbox (any outcome)."""
    return sum(d["inbox"].counters.values())


def run(coro_fn: Any) -> None:
    import asyncio

    asyncio.run(coro_fn())


def _own(server: Any) -> dict[str, str]:
    return {"Origin": f"http://127.0.0.1:{server.port}"}


def test_a_foreign_origin_is_refused_on_websocket_upgrade_and_post(daemon: dict[str, Any]) -> None:
    async def main() -> None:
        dash = Dashboard(daemon["feed"], access=Access(token=TOKEN, operator=True))
        server = await serve(dash)
        other_port = server.port + 1 if server.port < 65535 else server.port - 1
        try:
            async with aiohttp.ClientSession() as s:
                for origin in ("http://evil.example", f"http://127.0.0.1:{other_port}", "null",
                               f"https://127.0.0.1:{server.port}"):  # fmt: skip
                    with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
                        await s.ws_connect(server.make_url(f"/ws?token={TOKEN}"), origin=origin)
                    assert exc.value.status == 403, origin
                # no Origin at all from a browser context (it sends Sec-Fetch-*): refused too
                with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
                    await s.ws_connect(
                        server.make_url(f"/ws?token={TOKEN}"), headers={"Sec-Fetch-Mode": "websocket"}
                    )
                assert exc.value.status == 403
                async with s.post(server.make_url("/"), headers={"Origin": "http://evil.example"}) as r:
                    assert r.status == 403
                assert dash.pages == set() and reached(daemon) == 0
                # the served origin itself: the operator's page, whose enable_motor reaches the daemon
                await until(lambda: daemon["feed"].alive)
                async with s.ws_connect(
                    server.make_url(f"/ws?token={TOKEN}"), origin=_own(server)["Origin"]
                ) as ws:
                    assert (await next_msg(ws, "access"))["controls"] is True
                    await ws.send_str(orjson.dumps(ENABLE).decode())
                    r = await next_msg(ws, "reply")
                    assert r["ok"] and r["verb"] == "enable_motor", r
                assert daemon["control"].applied == ["enable_motor"]
        finally:
            await server.close()

    run(main)


def test_a_foreign_host_is_refused_for_the_page_and_the_websocket(daemon: dict[str, Any]) -> None:
    async def main() -> None:
        dash = Dashboard(daemon["feed"], access=Access(token=TOKEN, operator=True))
        server = await serve(dash)
        p = server.port
        try:
            async with aiohttp.ClientSession() as s:
                for host in (
                    f"evil.example:{p}",
                    "evil.example",
                    f"127.0.0.1:{p + 1}",
                    f"attacker.localhost:{p}",
                ):
                    async with s.get(server.make_url("/"), headers={"Host": host}) as r:
                        assert r.status == 421, host
                    with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
                        await s.ws_connect(
                            server.make_url(f"/ws?token={TOKEN}"),
                            headers={"Host": host},
                            origin=f"http://{host}",  # the rebinding page's own origin
                        )
                    assert exc.value.status == 421, host
                for host in (f"127.0.0.1:{p}", f"localhost:{p}", f"LOCALHOST:{p}"):
                    async with s.get(server.make_url("/"), headers={"Host": host}) as r:
                        assert r.status == 200, host
            assert reached(daemon) == 0
        finally:
            await server.close()

    run(main)


def test_without_the_token_a_page_is_read_only_and_nothing_reaches_the_daemon(
    daemon: dict[str, Any],
) -> None:
    async def main() -> None:
        dash = Dashboard(daemon["feed"], access=Access(token=TOKEN, operator=True))
        server = await serve(dash)
        try:
            await until(lambda: daemon["feed"].alive)
            async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as s:
                async with s.get(server.make_url("/")) as r:  # loopback: the page is readable
                    assert r.status == 200
                    assert 'id="controls" hidden' in await r.text()  # shown only to an operator page
                s.cookie_jar.update_cookies({f"anklebot_dashboard_{server.port}": "stale-or-forged"})
                async with s.ws_connect(server.make_url("/ws"), origin=_own(server)["Origin"]) as ws:
                    access = await next_msg(ws, "access")
                    assert access["controls"] is False and "open the operator URL" in access["read_only"]
                    for verb in ("enable_motor", "reset_faults", "set_mode"):
                        await ws.send_str(orjson.dumps({**ENABLE, "verb": verb}).decode())
                        r = await next_msg(ws, "reply")
                        assert r["verb"] == verb and r["ok"] is False
                        assert r["error"].startswith("read-only page: open the operator URL")
                    assert (await next_msg(ws, "data"))["cycle"]  # still a live (read-only) view
            assert reached(daemon) == 0 and daemon["control"].applied == []
            assert dash.stats()["refused_commands"] == 3 and dash.commands == 0
        finally:
            await server.close()

    run(main)


def test_the_token_sets_an_httponly_strict_cookie_then_commands_are_accepted(
    daemon: dict[str, Any],
) -> None:
    async def main() -> None:
        dash = Dashboard(daemon["feed"], access=Access(token=TOKEN, operator=True))
        server = await serve(dash)
        try:
            await until(lambda: daemon["feed"].alive)
            async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as s:
                async with s.get(server.make_url(f"/?token={TOKEN}"), allow_redirects=False) as r:
                    assert r.status == 303 and r.headers["Location"] == "/"  # the token leaves the URL bar
                    cookie = r.cookies[f"anklebot_dashboard_{server.port}"]
                    assert cookie.value == TOKEN and cookie["httponly"] is True
                    assert cookie["samesite"] == "Strict" and cookie["path"] == "/"
                async with s.get(server.make_url("/")) as r:  # the cookie now carries it
                    html = await r.text()
                    assert r.status == 200 and 'id="btn-enable"' in html
                    assert r.headers["X-Frame-Options"] == "DENY"
                async with s.ws_connect(server.make_url("/ws"), origin=_own(server)["Origin"]) as ws:
                    assert (await next_msg(ws, "access")) == {
                        "type": "access",
                        "controls": True,
                        "read_only": None,
                    }
                    await ws.send_str(orjson.dumps(ENABLE).decode())
                    r = await next_msg(ws, "reply")
                    assert r["ok"] is True and r["result"]["message"] == "enable_motor applied", r
            assert daemon["control"].applied == ["enable_motor"]
        finally:
            await server.close()

    run(main)


def test_a_wrong_token_is_refused(daemon: dict[str, Any]) -> None:
    async def main() -> None:
        dash = Dashboard(daemon["feed"], access=Access(token=TOKEN, operator=True))
        server = await serve(dash)
        try:
            async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as s:
                for wrong in (TOKEN[:-1], TOKEN + "x", "", TOKEN.upper()):
                    async with s.get(
                        server.make_url("/"), params={"token": wrong}, allow_redirects=False
                    ) as r:
                        assert r.status == 401 and "wrong access token" in await r.text(), wrong
                        assert not r.cookies
                    with pytest.raises(aiohttp.WSServerHandshakeError) as exc:
                        await s.ws_connect(
                            server.make_url("/ws"), params={"token": wrong}, origin=_own(server)["Origin"]
                        )
                    assert exc.value.status == 401
            assert reached(daemon) == 0 and dash.pages == set()
        finally:
            await server.close()

    run(main)


def test_the_default_read_only_dashboard_shows_no_controls_and_refuses_commands(
    daemon: dict[str, Any],
) -> None:
    async def main() -> None:
        dash = Dashboard(daemon["feed"])  # what `dashboard` without --operator builds
        server = await serve(dash)
        try:
            await until(lambda: daemon["feed"].alive)
            async with aiohttp.ClientSession() as s:
                async with s.get(server.make_url("/")) as r:
                    html = await r.text()
                    assert r.status == 200 and 'id="readonly"' in html
                    for control in ("btn-enable", "btn-reset", "btn-mode", "btn-start", "btn-disable"):
                        assert control not in html
                async with s.get(server.make_url("/?token=guess")) as r:
                    assert r.status == 401  # no token exists: nothing can make a page an operator page
                async with s.ws_connect(server.make_url("/ws"), origin=_own(server)["Origin"]) as ws:
                    assert (await next_msg(ws, "hello"))["device_id"] == DEVICE
                    access = await next_msg(ws, "access")
                    assert access["controls"] is False and "without --operator" in access["read_only"]
                    await ws.send_str(orjson.dumps(ENABLE).decode())
                    r = await next_msg(ws, "reply")
                    assert r["ok"] is False and r["error"].startswith("read-only dashboard")
            assert reached(daemon) == 0 and daemon["control"].applied == []
        finally:
            await server.close()

    run(main)


def test_the_default_zenoh_login_is_the_observer_which_the_acl_keeps_from_commands(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On the shipped config (usrpwd + access control), as the daemon's I/O process opens it: the
    dashboard's default session (observer) sees the daemon but its commands never reach the inbox;
    the ``--operator`` session's do (whatever the daemon then answers)."""
    monkeypatch.setenv("ANKLEBOT_HIL_CREDENTIALS_DIR", str(init_credentials(tmp_path / "creds")))
    port = free_loopback_port()
    cfg = tmp_path / "zenoh.json5"
    cfg.write_text(DEFAULT_ZENOH_CONFIG.read_text().replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}"))
    inbox = CommandInbox(timeout_s=0.3)
    pub = Publisher(
        RecordRing(1 << 10), DEVICE, config=secure_daemon_config(load_config(cfg)), status=dict, inbox=inbox
    ).start()
    feeds = []
    try:
        ep = f"tcp/127.0.0.1:{port}"
        # `dashboard` builds the first without --operator (the default role), the second with it
        for role, zcfg in (
            ("observer", dashboard_config(ep)),
            ("operator", dashboard_config(ep, role="operator")),
        ):
            feed = ZenohFeed(zcfg, DEVICE).start()
            feeds.append(feed)
            run(lambda f=feed: until(lambda: f.alive))  # logged in: it sees the daemon's alive token
            out = feed.command("enable_motor", {}, timeout_s=3.0)
            if role == "observer":
                assert out["ok"] is False and sum(inbox.counters.values()) == 0, out
            else:
                assert sum(inbox.counters.values()) == 1, (out, inbox.counters)
    finally:
        for f in feeds:
            f.close()
        pub.close()


def _env(tmp_path: Path) -> dict[str, str]:
    return {**os.environ, "ANKLEBOT_HIL_CREDENTIALS_DIR": str(tmp_path / "creds")}


def test_allow_remote_with_foxglove_is_refused_in_one_line_exit_2(tmp_path: Path) -> None:
    out = subprocess.run(
        [CLI, "dashboard", "--listen", "0.0.0.0:0", "--allow-remote", "--foxglove"],
        capture_output=True,
        text=True,
        timeout=120,
        env=_env(tmp_path),
    )
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    assert "--foxglove with --allow-remote: refused" in lines[0] and "no authentication" in lines[0]
    assert out.stdout == ""  # nothing was served


def test_foxglove_binds_on_the_dashboards_host_and_the_token_is_printed_once(tmp_path: Path) -> None:
    pytest.importorskip("foxglove", reason="foxglove-sdk not installed (pip install anklebot-hil[foxglove])")
    # a peer that connects to nothing: no daemon needed here
    cfg = write_peer_config(tmp_path / "dash.json5", f"tcp/127.0.0.1:{free_loopback_port()}")
    fox_port = free_loopback_port()
    proc = subprocess.Popen(
        [CLI, "dashboard", "--listen", "127.0.0.2:0", "--operator", "--zenoh-config", str(cfg),
         "--foxglove", "--foxglove-port", str(fox_port)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(tmp_path),
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        lines = [proc.stdout.readline() for _ in range(2)]  # foxglove, then the page's URL
        assert lines[0].startswith(f"foxglove: ws://127.0.0.2:{fox_port} "), lines
        assert lines[1].startswith("dashboard: http://127.0.0.2:") and "/?token=" in lines[1], lines
        with socket.create_connection(("127.0.0.2", fox_port), timeout=30):
            pass  # Foxglove listens where the page does ...
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(("127.0.0.1", fox_port), timeout=30).close()  # ... and only there
        token = lines[1].split("?token=")[1].strip()
        assert len(token) >= 24
    finally:
        proc.send_signal(signal.SIGTERM)
        rest, err = proc.communicate(timeout=60)
    assert (lines[1] + rest + err).count(token) == 1  # printed once, in the URL
