"""Shared by the dashboard tests: a real Zenoh publisher on a free loopback port fed by a producer
thread at 2 kHz, the dashboard's feed connected to it, and small aiohttp helpers."""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np
from aiohttp.test_utils import TestServer

from anklebot_hil.app.dashboard.feed import ZenohFeed, dashboard_config
from anklebot_hil.app.dashboard.server import Dashboard
from anklebot_hil.commands.inbox import CommandInbox
from anklebot_hil.core.record import COL, RecordRing
from anklebot_hil.io.streaming import Publisher, load_config
from anklebot_hil.io.streaming.session import free_loopback_port, write_loopback_config

DT = 5e-4
DEVICE = "bench1"


def fill(ring: RecordRing, k: int, flags: int = 0) -> None:
    row = ring.slot()
    row[:] = 0.0
    row[COL["cycle"]] = k
    row[COL["t_s"]] = k * DT
    row[COL["theta_rad"]] = np.sin(k * DT)
    row[COL["tau_lc_nm"]] = 2 * np.sin(3 * k * DT)
    for j, f in enumerate(c for c in COL if c.startswith("est_")):
        row[COL[f]] = 2 * np.sin(3 * k * DT) + 0.1 * (j + 1) * np.cos(k * DT)
    row[COL["true_tau_a_nm"]] = np.cos(k * DT)
    row[COL["flags"]] = flags
    row[COL["severity"]] = 3 if flags else 0
    ring.commit()


class Producer(threading.Thread):
    """Writes cycles at ``speed`` x 2 kHz until stopped (the loop's side of the ring)."""

    def __init__(self, ring: RecordRing, speed: float = 1.0, flags_at: Any = lambda k: 0) -> None:
        super().__init__(daemon=True)
        self.ring, self.speed, self.flags_at = ring, speed, flags_at
        self.k = 0
        self.stop = threading.Event()

    def run(self) -> None:
        t0 = time.monotonic()
        while not self.stop.is_set():
            for _ in range(20):
                fill(self.ring, self.k, self.flags_at(self.k))
                self.k += 1
            delay = t0 + self.k * DT / self.speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)


@contextlib.contextmanager
def open_stack(tmp_path: Path, inbox: CommandInbox | None = None) -> Iterator[dict[str, Any]]:
    """Publisher (with ``inbox`` as its command sink) + feed + producer; torn down on exit."""
    port = free_loopback_port()
    ring = RecordRing(1 << 15)
    # default: nobody applies commands here, the daemon side times out
    inbox = inbox if inbox is not None else CommandInbox(timeout_s=0.3)
    pub = Publisher(
        ring,
        DEVICE,
        # plain loopback, no access control: the default config's ACL admits authenticated operators only
        config=load_config(write_loopback_config(tmp_path / "zenoh.json5", port)),
        status=lambda: {"mode": "passive", "t_s": 0.0, "safety": {"latched": []}, "latched": False},
        inbox=inbox,
    ).start()
    feed = ZenohFeed(dashboard_config(f"tcp/127.0.0.1:{port}", role=None), DEVICE).start()
    prod = Producer(ring)
    prod.start()
    try:
        yield {"pub": pub, "feed": feed, "prod": prod, "ring": ring, "inbox": inbox}
    finally:
        prod.stop.set()
        prod.join(2)
        feed.close()
        pub.close()


async def serve(dash: Dashboard) -> TestServer:
    server = TestServer(dash.app(), host="127.0.0.1", port=free_loopback_port())
    await server.start_server()
    return server


async def until(pred: Any, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, "condition never met"
        await asyncio.sleep(0.02)


async def next_msg(ws: aiohttp.ClientWebSocketResponse, kind: str, timeout_s: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        msg = await ws.receive(timeout=max(0.1, deadline - time.monotonic()))
        assert msg.type == aiohttp.WSMsgType.TEXT, msg
        m = json.loads(msg.data)
        if m["type"] == kind:
            return m
