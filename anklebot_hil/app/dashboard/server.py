"""``anklebot-hil dashboard``: one page over HTTP, decimated data over a WebSocket (aiohttp).

aiohttp rather than Starlette + uvicorn: one dependency gives the HTTP server, the WebSocket server
with per-connection write back-pressure (``send_str`` waits for the socket to drain past 64 KiB) and
the WebSocket client the tests and the benchmark use; no ASGI layer in between.

Fan-out: every tick (``1 / push_hz``) the Zenoh queue is drained into the :class:`Window`, the new
rows are serialised once and offered to each page's bounded queue. A page that does not read (a
frozen tab) fills its queue: further frames are dropped and counted for it (memory stays bounded)
and it gets the whole window again once it reads. Messages from the page are JSON
``{"type": "cmd", "id": n, "verb": "...", "args": {...}}``; anything else is answered with an error
and counted, never fatal.

Access (:mod:`.access`): every request's ``Host`` and, on WebSocket upgrades and non-GET requests,
its ``Origin`` are checked first; a page is an operator page only with ``--operator`` and the
per-start token (URL once, then the cookie). Every other page is read-only: its command messages
are answered with the reason and never reach Zenoh.
"""

from __future__ import annotations

import asyncio
import contextlib
import re
import time
from dataclasses import dataclass, field
from importlib.resources import files
from typing import Any

import orjson
from aiohttp import WSMsgType, hdrs, web

from anklebot_hil.app.dashboard.access import (
    SAFE_METHODS,
    Access,
    cookie_name,
    host_allowed,
    is_browser,
    origin_allowed,
    token_ok,
)
from anklebot_hil.app.dashboard.feed import VERBS, ZenohFeed
from anklebot_hil.app.dashboard.window import Window

#: set by the guard on every admitted request: it carried the valid token (query or cookie)
AUTHENTICATED = web.RequestKey("authenticated", bool)
STATIC = files("anklebot_hil.app.dashboard").joinpath("static")
#: the operator card of index.html, between these markers: left out of a read-only dashboard's page
CONTROLS = re.compile(rb"<!--controls-->.*?<!--/controls-->", re.S)
#: on every response: no framing by other sites (clickjacking), no token in a Referer
SECURITY_HEADERS = {
    "X-Frame-Options": "DENY",
    "Content-Security-Policy": "frame-ancestors 'none'",
    "Referrer-Policy": "no-referrer",
}


def parse_listen(listen: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port) with a clear error."""
    host, sep, port = listen.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"--listen {listen!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
    return host.strip("[]"), int(port)


@dataclass(eq=False)
class Page:
    """One connected page and its bounded outgoing queue."""

    ws: web.WebSocketResponse
    queue: asyncio.Queue[str] = field(default_factory=lambda: asyncio.Queue(maxsize=32))
    sent: int = 0
    dropped: int = 0
    bad_messages: int = 0
    resync: bool = False
    read_only: str | None = None  # why this page may not command (None: an operator page)

    def offer(self, text: str) -> None:
        try:
            self.queue.put_nowait(text)
        except asyncio.QueueFull:
            self.dropped += 1
            self.resync = True


class Dashboard:
    def __init__(
        self,
        feed: ZenohFeed,
        *,
        access: Access | None = None,
        push_hz: float = 40.0,
        panel_hz: float = 5.0,
        decimate: int = 10,
        window_s: float = 10.0,
        bridges: list[Any] | None = None,
    ) -> None:
        self.feed = feed
        self.window = Window(window_s=window_s, decimate=decimate)
        self.access = access or Access()
        self.push_period = 1.0 / push_hz
        self.panel_period = 1.0 / panel_hz
        self.pages: set[Page] = set()
        self.bridges = bridges or []  # e.g. the Foxglove bridge: .feed(kind, msg)
        self.bad_payloads = 0
        self.commands = 0
        self.refused_commands = 0  # from read-only pages: answered, never sent
        self.ticks = 0
        self._event = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._n_estimators = 0
        self._alive_seen = False

    # -- app ---------------------------------------------------------------------------------------
    def app(self) -> web.Application:
        app = web.Application(middlewares=[self._guard])
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/stats", self._stats)
        app.router.add_get("/static/{path:.+}", self._static)
        app.on_startup.append(self._on_startup)
        app.on_cleanup.append(self._on_cleanup)
        return app

    @web.middleware
    async def _guard(self, request: web.Request, handler: Any) -> web.StreamResponse:
        """Host, Origin, token (module doc of :mod:`.access`), before any handler runs."""
        refused = self._refusal(request)
        if refused is not None:
            return refused
        resp = await handler(request)
        if not resp.prepared:
            resp.headers.update(SECURITY_HEADERS)
        return resp

    def _refusal(self, request: web.Request) -> web.StreamResponse | None:
        sock = request.transport.get_extra_info("sockname") if request.transport is not None else None
        host = request.headers.get(hdrs.HOST)
        if not sock or not host_allowed(host, sock[0], sock[1], self.access.names):
            return web.Response(status=421, text=f"Host {host!r} is not this dashboard: refused\n")
        upgrade = request.headers.get(hdrs.UPGRADE, "").lower() == "websocket"
        if upgrade or request.method not in SAFE_METHODS:
            origin = request.headers.get(hdrs.ORIGIN)
            if origin is None and (not upgrade or is_browser(request.headers)):
                return web.Response(status=403, text="no Origin header: refused\n")
            if origin is not None and not origin_allowed(origin, host or ""):
                return web.Response(status=403, text=f"Origin {origin!r} is not http://{host}: refused\n")
        a, cookie = self.access, cookie_name(sock[1])
        given = request.query.get("token")
        if given is not None and not token_ok(given, a.token):
            return web.Response(status=401, text="wrong access token: open the URL printed at start\n")
        authed = token_ok(given, a.token) or token_ok(request.cookies.get(cookie), a.token)
        if a.private and not authed:
            return web.Response(status=401, text="access token required: open the URL printed at start\n")
        request[AUTHENTICATED] = authed
        if given is not None and not upgrade:  # keep it in the cookie, show the clean URL
            resp = web.Response(
                status=303, headers={hdrs.LOCATION: str(request.rel_url.without_query_params("token"))}
            )
            resp.set_cookie(cookie, given, httponly=True, samesite="Strict", path="/")
            resp.headers.update(SECURITY_HEADERS)
            return resp
        return None

    async def _index(self, request: web.Request) -> web.Response:
        html = STATIC.joinpath("index.html").read_bytes()
        if not self.access.operator:
            html = CONTROLS.sub(b"", html)
        return web.Response(body=html, content_type="text/html", headers={"Cache-Control": "no-store"})

    async def _static(self, request: web.Request) -> web.Response:
        parts = request.match_info["path"].split("/")
        if any(p in ("", ".", "..") for p in parts):
            raise web.HTTPNotFound()
        node = STATIC
        for p in parts:
            node = node.joinpath(p)
        if not node.is_file():
            raise web.HTTPNotFound()
        ctype = {"js": "text/javascript", "css": "text/css"}.get(parts[-1].rsplit(".", 1)[-1], "text/plain")
        return web.Response(body=node.read_bytes(), content_type=ctype)

    async def _stats(self, request: web.Request) -> web.Response:
        return web.json_response(self.stats())

    def stats(self) -> dict[str, Any]:
        return {
            "alive": self.feed.alive,
            "zenoh_messages": self.feed.received,
            "ticks": self.ticks,
            "bad_payloads": self.bad_payloads,
            "commands": self.commands,
            "refused_commands": self.refused_commands,
            "window_rows": len(self.window.cycles),
            "malformed_batches": self.window.malformed,
            "pages": [
                {
                    "sent": p.sent,
                    "dropped": p.dropped,
                    "queued": p.queue.qsize(),
                    "bad_messages": p.bad_messages,
                }
                for p in self.pages
            ],
        }

    # -- background tick ---------------------------------------------------------------------------
    async def _on_startup(self, app: web.Application) -> None:
        loop = self._loop = asyncio.get_running_loop()

        def wake() -> None:  # from a Zenoh thread: push a panel now, not at the next tick
            loop.call_soon_threadsafe(self._event.set)

        self.feed.set_listener(wake)
        self._task = asyncio.create_task(self._run())

    async def _on_cleanup(self, app: web.Application) -> None:
        self._task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._task
        for p in list(self.pages):
            await p.ws.close()

    async def _run(self) -> None:
        next_panel = 0.0
        alive = self.feed.alive
        flag_changes = 0
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._event.wait(), self.push_period)
            self._event.clear()
            self.ticks += 1
            self._ingest()
            w = self.window
            if len(w.estimators) != self._n_estimators:
                self._n_estimators = len(w.estimators)
                self._broadcast(self._hello())
            delta = w.delta()
            if delta is not None:
                self._broadcast(delta)
            now = time.monotonic()
            if now >= next_panel or self.feed.alive != alive or w.flag_changes != flag_changes:
                flag_changes = w.flag_changes
                alive = self.feed.alive
                if self.feed.status is not None:
                    w.feed_status(self.feed.status)
                self._broadcast(w.panel(alive))
                next_panel = now + self.panel_period

    def _ingest(self) -> None:
        for kind, payload in self.feed.drain():
            try:
                msg = orjson.loads(payload)
                if not isinstance(msg, dict):
                    raise ValueError("not an object")
            except ValueError:
                self.bad_payloads += 1
                continue
            if kind != "safety":
                self.window.feed(kind, msg)
            for b in self.bridges:
                b.feed(kind, msg)

    def _broadcast(self, msg: dict[str, Any]) -> None:
        if not self.pages:
            return
        text = orjson.dumps(msg).decode()
        for p in self.pages:
            p.offer(text)

    # -- one page ----------------------------------------------------------------------------------
    async def _ws(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=30.0, max_msg_size=1 << 16)
        await ws.prepare(request)
        page = Page(ws, read_only=self.access.read_only_reason(request[AUTHENTICATED]))
        self._greet(page)
        self.pages.add(page)
        pump = asyncio.create_task(self._pump(page))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    self._on_message(page, msg.data)
                elif msg.type == WSMsgType.BINARY:
                    page.bad_messages += 1
                    self._reply(page, {"type": "error", "error": "binary messages are not accepted"})
        finally:
            self.pages.discard(page)
            pump.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await pump
        return ws

    def _greet(self, page: Page) -> None:
        w = self.window
        access = {"type": "access", "controls": page.read_only is None, "read_only": page.read_only}
        for m in (self._hello(), access, w.snapshot(), w.panel(self.feed.alive)):
            page.offer(orjson.dumps(m).decode())

    async def _pump(self, page: Page) -> None:
        while True:
            text = await page.queue.get()
            if page.resync and page.queue.empty():  # it fell behind: send the whole window again
                page.resync = False
                text = orjson.dumps(self.window.snapshot()).decode()
            try:
                await page.ws.send_str(text)
            except (ConnectionResetError, RuntimeError):
                return
            page.sent += 1

    def _hello(self) -> dict[str, Any]:
        return {**self.window.hello(), "device_id": self.feed.keys.device_id}

    def _reply(self, page: Page, msg: dict[str, Any]) -> None:
        page.offer(orjson.dumps(msg).decode())

    def _on_message(self, page: Page, data: str) -> None:
        try:
            msg = orjson.loads(data)
            if not isinstance(msg, dict) or msg.get("type") != "cmd":
                raise ValueError('expected {"type": "cmd", "verb": ..., "args": {...}}')
            verb, args, cid = msg.get("verb"), msg.get("args", {}), msg.get("id")
            if not isinstance(verb, str) or not isinstance(args, dict):
                raise ValueError("verb must be a string and args an object")
        except ValueError as exc:
            page.bad_messages += 1
            self._reply(page, {"type": "error", "error": f"malformed message: {exc}"[:300]})
            return
        if page.read_only is not None:
            self.refused_commands += 1
            self._reply(
                page, {"type": "reply", "id": cid, "verb": verb, "ok": False, "error": page.read_only}
            )
            return
        if verb not in VERBS:
            self._reply(
                page,
                {"type": "reply", "id": cid, "verb": verb, "ok": False,
                 "error": f"unknown command {verb!r} (have {', '.join(VERBS)})"},
            )  # fmt: skip
            return
        self.commands += 1
        asyncio.create_task(self._command(page, cid, verb, args))

    async def _command(self, page: Page, cid: Any, verb: str, args: dict[str, Any]) -> None:
        out = await asyncio.to_thread(self.feed.command, verb, args)
        self._reply(page, {"type": "reply", "id": cid, "verb": verb, **out, "ok": bool(out.get("ok"))})
