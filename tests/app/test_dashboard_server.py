"""Dashboard server and window: bad input from pages, a page that stops reading, the access token,
estimator discovery, and the Foxglove bridge, on a real Zenoh publisher over loopback (free ports).
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import socket
import struct
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np
import pytest
from helpers.dashlib import DEVICE, DT, next_msg, open_stack, serve, until

from anklebot_hil.app.dashboard.access import Access
from anklebot_hil.app.dashboard.run import DashboardError, run_dashboard
from anklebot_hil.app.dashboard.server import Dashboard, Page
from anklebot_hil.app.dashboard.window import Window, estimators_of
from anklebot_hil.core.record import N_FIELDS
from anklebot_hil.evaluation.metrics import nrmse
from anklebot_hil.io.streaming.session import free_loopback_port
from anklebot_hil.safety.flags import MASK


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[dict[str, Any]]:
    with open_stack(tmp_path) as st:
        yield st


# -- the window (pure) --------------------------------------------------------------------------------
def test_estimators_come_from_the_field_names_so_new_observers_appear() -> None:
    fields = ["t_s", "est_gmo_int_nm", "est_kfm_act_nm", "est_ukf_int_nm", "est_bank3_int_nm", "tau_lc_nm"]
    ests = estimators_of(fields)
    assert [(e.observer, e.model, e.reference) for e in ests] == [
        ("gmo", "int", "tau_lc_nm"),
        ("kfm", "act", "true_tau_a_nm"),
        ("ukf", "int", "tau_lc_nm"),
        ("bank3", "int", "tau_lc_nm"),
    ]
    assert ests[1].label == "KF-M (act)"


def _batches(first: int, n: int, flags: list[int] | None = None) -> tuple[dict, dict]:
    t = [(first + i) * DT for i in range(n)]
    lc = [np.sin(3 * x) for x in t]
    state = {"batch_seq": first // n, "seq_first": first, "count": n, "t_s": t, "tau_lc_nm": lc,
             "theta_rad": [np.sin(x) for x in t], "theta_ref_rad": t, "tau_cmd_nm": t,
             "true_tau_a_nm": [np.cos(x) for x in t], "mode": [0] * n, "experiment": [1] * n,
             "flags": flags or [0] * n, "severity": [0] * n}  # fmt: skip
    est = {"batch_seq": first // n, "seq_first": first, "count": n, "t_s": t,
           "est_gmo_int_nm": [v + 0.1 for v in lc], "est_ukf_int_nm": [v * 0.9 for v in lc]}  # fmt: skip
    return state, est


def test_window_joins_decimates_and_computes_eq16_over_the_last_10_s() -> None:
    w = Window(window_s=1.0, decimate=10)
    for b in range(0, 4000, 20):  # 2 s at 2 kHz, estimates arriving before state half the time
        s, e = _batches(b, 20)
        for kind, msg in (("estimates", e), ("state", s)) if b % 40 else (("state", s), ("estimates", e)):
            w.feed(kind, msg)
    assert [x.column for x in w.estimators] == ["est_gmo_int_nm", "est_ukf_int_nm"]
    cycles = list(w.cycles)
    assert all(c % 10 == 0 for c in cycles) and cycles == list(range(cycles[0], 4000, 10))
    assert cycles[-1] * DT - cycles[0] * DT <= 1.0
    lc = np.sin(3 * np.array(cycles) * DT)
    got = w.nrmse()
    assert got["est_gmo_int_nm"] == pytest.approx(nrmse(lc, lc + 0.1))
    assert got["est_ukf_int_nm"] == pytest.approx(nrmse(lc, lc * 0.9))
    assert w.stats["state"].lost_batches == 0 and w.stats["state"].messages == 200
    # a restarted daemon (cycles from 0 again) starts a fresh window, sent to pages as a reset
    w.delta()
    s, e = _batches(0, 20)
    w.feed("state", s)
    w.feed("estimates", e)
    d = w.delta()
    assert d is not None and d["reset"] and d["cycle"] == [0, 10]


def test_latching_flag_latches_from_the_rows_and_clears_on_the_status_after_reset() -> None:
    w = Window()
    estop, stale = MASK["FW_ESTOP"], MASK["ENC_STALE"]
    s, _ = _batches(0, 20, [0] * 5 + [estop | stale] * 10 + [0] * 5)
    w.feed("state", s)
    flags = {f["name"]: f for f in w.panel(True)["flags"]}
    assert flags["FW_ESTOP"]["state"] == "latched" and flags["FW_ESTOP"]["last_event_t"] == 15 * DT
    assert flags["ENC_STALE"]["state"] == "clear" and flags["ENC_STALE"]["last_event_t"] == 15 * DT
    w.feed_status({"t_s": 0.001, "safety": {"latched": ["FW_ESTOP"]}})
    assert {f["name"]: f for f in w.panel(True)["flags"]}["FW_ESTOP"]["state"] == "latched"
    w.feed_status({"t_s": 0.02, "safety": {"latched": []}})  # after reset_faults
    assert {f["name"]: f for f in w.panel(True)["flags"]}["FW_ESTOP"]["state"] == "clear"
    assert not w.panel(True)["latched_any"]
    w.feed("state", {"count": "x"})  # malformed batch: counted, nothing raised
    assert w.malformed == 1


# -- the server on real Zenoh -------------------------------------------------------------------------
def test_malformed_messages_and_unknown_commands_get_error_replies(stack: dict[str, Any]) -> None:
    async def main() -> None:
        dash = Dashboard(stack["feed"], access=Access(token="t0ken", operator=True))
        server = await serve(dash)
        try:
            async with aiohttp.ClientSession() as s, s.ws_connect(server.make_url("/ws?token=t0ken")) as ws:
                hello = await next_msg(ws, "hello")
                assert hello["device_id"] == DEVICE
                await ws.send_str("{not json")
                assert "malformed message" in (await next_msg(ws, "error"))["error"]
                await ws.send_bytes(b"\x00\x01")
                assert "binary" in (await next_msg(ws, "error"))["error"]
                await ws.send_str(json.dumps({"type": "cmd", "verb": 5}))
                assert "verb must be a string" in (await next_msg(ws, "error"))["error"]
                await ws.send_str(json.dumps({"type": "cmd", "id": 7, "verb": "self_destruct"}))
                r = await next_msg(ws, "reply")
                assert r["id"] == 7 and not r["ok"] and "unknown command 'self_destruct'" in r["error"]
                await until(lambda: stack["feed"].alive)
                await ws.send_str(
                    json.dumps({"type": "cmd", "id": 8, "verb": "set_mode", "args": {"mode": "x"}})
                )
                r = await next_msg(ws, "reply")  # went to the daemon's queryable: it validated and refused
                assert r["id"] == 8 and not r["ok"] and "mode" in r["error"] and "round_trip_s" in r
                # the connection survived all of it and still streams data
                d1 = await next_msg(ws, "data")
                d2 = await next_msg(ws, "data")
                assert d2["cycle"][0] > d1["cycle"][-1] or d2["reset"]
                assert sum(p["bad_messages"] for p in dash.stats()["pages"]) == 3
        finally:
            await server.close()

    asyncio.run(main())


def _raw_ws_that_never_reads(port: int) -> socket.socket:
    """A WebSocket handshake by hand, a tiny receive buffer, and then never a recv() again."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.settimeout(30)
    sock.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (f"GET /ws HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
         f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode()
    )  # fmt: skip
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)
    assert head.startswith(b"HTTP/1.1 101"), head
    return sock


def test_a_page_that_stops_reading_has_frames_dropped_and_counted_memory_bounded(
    stack: dict[str, Any],
) -> None:
    stack["prod"].speed = 4.0  # 8 kHz of rows: plenty of frames to fill a stuck socket

    async def main() -> None:
        dash = Dashboard(stack["feed"])
        server = await serve(dash)
        stuck = await asyncio.to_thread(_raw_ws_that_never_reads, server.port)  # not on this loop
        try:
            async with aiohttp.ClientSession() as s, s.ws_connect(server.make_url("/ws")) as ws:
                await until(lambda: len(dash.pages) == 2)
                got = 0
                deadline = time.monotonic() + 60
                stuck_page = None
                while time.monotonic() < deadline:
                    m = json.loads((await ws.receive(timeout=30)).data)
                    got += m["type"] == "data"
                    pages = sorted(dash.pages, key=lambda p: p.dropped)
                    stuck_page = pages[-1]
                    if stuck_page.dropped >= 50 and got >= 20:
                        break
                assert stuck_page is not None and stuck_page.dropped >= 50, dash.stats()
                healthy = pages[0]
                assert healthy.dropped == 0 and got >= 20  # the reading page is not held back
                # bounded: the stuck page's queue is capped, its socket buffer is aiohttp's 64 KiB limit
                assert stuck_page.queue.qsize() <= stuck_page.queue.maxsize == 32
                transport = stuck_page.ws._req.transport  # type: ignore[union-attr]
                assert transport is None or transport.get_write_buffer_size() < 1 << 20
                before = stuck_page.dropped
                await asyncio.sleep(1.0)
                assert stuck_page.dropped > before and stuck_page.queue.qsize() <= 32
                assert {"sent", "dropped", "queued"} <= set(dash.stats()["pages"][0])
        finally:
            stuck.close()
            await server.close()

    asyncio.run(main())


def test_twenty_pages_each_get_every_frame_contiguous_none_dropped(
    stack: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> None:
    """20 pages (WebSocket clients, as 20 tabs) read at once, 150 data frames each: every page gets
    contiguous decimated cycles (every delta after its snapshot, no gap), none is dropped or disconnected, and
    each push is serialised once for all pages (one string object offered to every queue)."""
    n_pages, n_frames = 20, 150
    offered: list[int] = []
    per_push: list[int] = []  # distinct strings offered per broadcast to the connected pages
    real_offer = Page.offer
    monkeypatch.setattr(
        Page, "offer", lambda page, text: (offered.append(id(text)), real_offer(page, text))[1]
    )

    async def main() -> None:
        dash = Dashboard(stack["feed"])
        real_broadcast = dash._broadcast

        def broadcast(msg: dict[str, Any]) -> None:
            start = len(offered)
            real_broadcast(msg)
            if len(offered) - start == n_pages:
                per_push.append(len(set(offered[start:])))

        dash._broadcast = broadcast  # type: ignore[method-assign]
        server = await serve(dash)
        finished = asyncio.Event()
        done = [False] * n_pages

        async def page(s: aiohttp.ClientSession, i: int) -> list[int]:
            cycles: list[int] = []
            async with s.ws_connect(server.make_url("/ws")) as ws:
                frames = 0
                while not finished.is_set():  # keeps reading until every page has its frames
                    try:
                        msg = await ws.receive(timeout=0.5)
                    except TimeoutError:
                        continue
                    assert msg.type == aiohttp.WSMsgType.TEXT, msg  # not closed by the server
                    m = json.loads(msg.data)
                    if m["type"] != "data" or done[i]:
                        continue
                    frames += 1
                    cycles = m["cycle"] if m["reset"] else cycles + m["cycle"]
                    done[i] = frames >= n_frames
            return cycles

        try:
            async with aiohttp.ClientSession() as s:
                tasks = [asyncio.create_task(page(s, i)) for i in range(n_pages)]
                await until(lambda: all(done) or any(t.done() for t in tasks), timeout_s=120)
                stats = dash.stats()
                finished.set()
                got = await asyncio.gather(*tasks)
        finally:
            await server.close()
        assert len(stats["pages"]) == n_pages, stats
        assert all(p["dropped"] == 0 for p in stats["pages"]), stats
        for cycles in got:  # decimated rows (every 10th cycle at 2 kHz), none missing
            step = cycles[1] - cycles[0]
            assert len(cycles) > n_frames and cycles == list(range(cycles[0], cycles[-1] + 1, step))
        assert max(c[0] for c in got) < min(c[-1] for c in got)  # the same stream, overlapping
        assert len(per_push) >= n_frames and set(per_push) == {1}  # serialised once per push

    asyncio.run(main())


def test_an_access_token_is_required_when_one_is_set(stack: dict[str, Any]) -> None:
    async def main() -> None:
        dash = Dashboard(stack["feed"], access=Access(token="s3cret-token", private=True))
        server = await serve(dash)
        try:  # unsafe=True: keep cookies of an IP-address host, as browsers do
            async with aiohttp.ClientSession(cookie_jar=aiohttp.CookieJar(unsafe=True)) as s:
                for path in ("/", "/ws", "/stats", "/static/app.js"):
                    async with s.get(server.make_url(path)) as r:
                        assert r.status == 401, path
                async with s.get(server.make_url("/?token=wrong")) as r:
                    assert r.status == 401
                async with s.get(server.make_url("/?token=s3cret-token")) as r:  # -> 303 "/" + cookie
                    assert r.status == 200 and "anklebot-hil dashboard" in await r.text()
                    assert [h.status for h in r.history] == [303] and r.url.path == "/" and not r.url.query
                async with s.get(server.make_url("/static/vendor/uPlot.iife.min.js")) as r:
                    assert r.status == 200  # the cookie set above carries the token
                async with s.ws_connect(server.make_url("/ws")) as ws:
                    assert (await next_msg(ws, "hello"))["device_id"] == DEVICE
        finally:
            await server.close()

    asyncio.run(main())


def test_a_non_loopback_listen_needs_the_explicit_flag() -> None:
    with pytest.raises(DashboardError, match="not a loopback address; pass --allow-remote"):
        run_dashboard(connect=None, device_id=DEVICE, listen="0.0.0.0:8080")
    with pytest.raises(ValueError, match="expected HOST:PORT"):
        run_dashboard(connect=None, device_id=DEVICE, listen="8080")


#: foxglove-sdk >= 0.2x negotiates ``foxglove.sdk.v1`` (the renamed ``foxglove.websocket.v1``) and
#: refuses a client offering only the old name; the messages are the same protocol.
FOXGLOVE_PROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")


# -- Foxglove ----------------------------------------------------------------------------------------
def test_foxglove_channels_and_schemas_match_the_mcap_and_messages_arrive(
    stack: dict[str, Any], tmp_path: Path
) -> None:
    pytest.importorskip("foxglove", reason="foxglove-sdk not installed (pip install anklebot-hil[foxglove])")
    from mcap.reader import make_reader

    from anklebot_hil.app.dashboard.foxglove_bridge import FoxgloveBridge
    from anklebot_hil.io.mcap_log import McapLogger

    meta = {"friction_feedforward": "on", "gravity_feedforward": "on"}
    logger = McapLogger(stack["ring"], tmp_path, DEVICE, meta, layout="json").start()  # per-cycle schemas
    time.sleep(0.5)
    path = logger.close()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    mcap = {
        ch.topic: (summary.schemas[ch.schema_id].name, json.loads(summary.schemas[ch.schema_id].data))
        for ch in summary.channels.values()
    }
    bridge = FoxgloveBridge("127.0.0.1", free_loopback_port(), every=10)

    async def main() -> None:
        dash = Dashboard(stack["feed"], bridges=[bridge])
        server = await serve(dash)
        try:
            async with (
                aiohttp.ClientSession() as s,
                s.ws_connect(
                    f"ws://127.0.0.1:{bridge.port}/", protocols=FOXGLOVE_PROTOCOLS, compress=0
                ) as ws,
            ):
                assert ws.protocol in FOXGLOVE_PROTOCOLS
                channels: dict[int, dict] = {}
                while len(channels) < len(bridge.channels):
                    m = json.loads((await ws.receive(timeout=30)).data)
                    if m["op"] == "advertise":
                        channels.update({c["id"]: c for c in m["channels"]})
                by_topic = {c["topic"]: c for c in channels.values()}
                assert set(by_topic) == {"/state", "/estimates", "/commands", "/timing", "/truth", "/safety"}
                for topic, c in by_topic.items():
                    assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema"
                    assert (c["schemaName"], json.loads(c["schema"])) == mcap[topic], topic
                subs = {i + 1: by_topic[t]["id"] for i, t in enumerate(("/estimates", "/state"))}
                await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": sid, "channelId": cid} for sid, cid in subs.items()]}))  # fmt: skip
                seen: dict[int, list[dict]] = {1: [], 2: []}
                while min(len(v) for v in seen.values()) < 5:
                    msg = await ws.receive(timeout=30)
                    if msg.type != aiohttp.WSMsgType.BINARY or msg.data[0] != 0x01:
                        continue
                    sid, log_ns = struct.unpack_from("<IQ", msg.data, 1)
                    row = json.loads(msg.data[13:])
                    assert log_ns == round(row["t_s"] * 1e9)
                    seen[sid].append(row)
                est_fields = set(mcap["/estimates"][1]["properties"])
                for row in seen[1]:
                    assert set(row) == est_fields and row["cycle"] % 10 == 0
                    assert row["est_gmo_int_nm"] == pytest.approx(
                        2 * np.sin(3 * row["cycle"] * DT) + 0.1 * np.cos(row["cycle"] * DT)
                    )
                assert all(set(r) == set(mcap["/state"][1]["properties"]) for r in seen[2])
        finally:
            await server.close()

    try:
        asyncio.run(main())
    finally:
        bridge.close()
    _ = N_FIELDS
