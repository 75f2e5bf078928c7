"""Rate per topic the Foxglove bridge delivers to an outside Foxglove WebSocket client.

Starts, as separate processes on free loopback ports, ``anklebot-hil demo --realtime --zenoh`` (a
loopback Zenoh config without access control, no MCAP log) and ``anklebot-hil dashboard --foxglove``
connected to it; then this process is the outside client: a plain WebSocket (aiohttp) speaking the
Foxglove protocol (subprotocol ``foxglove.sdk.v1`` / ``foxglove.websocket.v1``: ``advertise``,
``subscribe``, binary message-data frames ``0x01 | subscription u32 | log time u64 | JSON``),
subscribed to every channel. ``--warmup`` s after the first message arrives it counts each topic's
messages for ``--seconds`` s and prints, per topic, messages per wall second and per second of daemon
time (the span of the log times received), which share of the every-n-th cycles in that span arrived
(``/state``), and the dashboard's own count of batches / cycles lost on Zenoh. Also the load average.
Run:
``python benchmarks/foxglove_rate.py [--seconds 20] [--every 10] [--rt-priority 10]``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import re
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import aiohttp

from anklebot_hil.io.streaming.session import free_loopback_port, write_loopback_config, write_peer_config

CLI = str(Path(sys.executable).with_name("anklebot-hil"))
PROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
DEVICE = "anklebot01"


async def measure(url: str, warmup_s: float, seconds: float, every: int) -> dict[str, dict[str, float]]:
    async with (
        aiohttp.ClientSession() as s,
        s.ws_connect(url, protocols=PROTOCOLS, compress=0, max_msg_size=0) as ws,
    ):
        channels: dict[int, str] = {}
        deadline = time.monotonic() + 60
        while len(channels) < 6 and time.monotonic() < deadline:
            msg = await ws.receive(timeout=60)
            if msg.type == aiohttp.WSMsgType.TEXT:
                m = json.loads(msg.data)
                if m.get("op") == "advertise":
                    channels.update({c["id"]: c["topic"] for c in m["channels"]})
        subs = {i + 1: cid for i, cid in enumerate(channels)}
        await ws.send_str(
            json.dumps(
                {"op": "subscribe", "subscriptions": [{"id": k, "channelId": c} for k, c in subs.items()]}
            )
        )
        counts = {channels[c]: 0 for c in subs.values()}
        first_ns: dict[str, int] = {}
        last_ns: dict[str, int] = {}
        cycles: list[int] = []  # of /state: which decimated cycles arrived
        while True:  # the demo's start-up (observer set, emulator) takes a while on a loaded host
            msg = await ws.receive(timeout=300)
            if msg.type == aiohttp.WSMsgType.BINARY and msg.data[0] == 0x01:
                break
        t_start = time.monotonic() + warmup_s
        t_end = t_start + seconds
        while (now := time.monotonic()) < t_end:
            try:
                msg = await ws.receive(timeout=max(0.05, t_end - now))
            except TimeoutError:
                break
            if msg.type != aiohttp.WSMsgType.BINARY or msg.data[0] != 0x01 or time.monotonic() < t_start:
                continue
            sid, log_ns = struct.unpack_from("<IQ", msg.data, 1)
            topic = channels[subs[sid]]
            counts[topic] += 1
            first_ns.setdefault(topic, log_ns)
            last_ns[topic] = log_ns
            if topic == "/state":
                cycles.append(json.loads(msg.data[13:])["cycle"])
        wall = time.monotonic() - t_start
    out = {}
    for topic, n in counts.items():
        span = (last_ns[topic] - first_ns[topic]) / 1e9 if n > 1 else float("nan")
        out[topic] = {"messages": n, "per_wall_s": n / wall, "daemon_s": span, "per_daemon_s": (n - 1) / span}
    if len(cycles) > 1:  # /state: the decimated cycles between the first and the last received
        out["/state"]["cycles_fraction"] = len(set(cycles)) / ((max(cycles) - min(cycles)) // every + 1)
    return out


async def dashboard_stream(url: str) -> dict:
    """The dashboard's own counters of the Zenoh stream (a panel from its page WebSocket): cycles and
    batches lost between the daemon and the dashboard, rows the daemon's publisher dropped."""
    async with aiohttp.ClientSession() as s, s.ws_connect(url.replace("http", "ws", 1) + "ws") as ws:
        while True:
            m = json.loads((await ws.receive(timeout=60)).data)
            if m["type"] == "panel":
                return m["stream"]["state"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="counting window (wall s)")
    ap.add_argument("--warmup", type=float, default=5.0, help="wall s after subscribing, not counted")
    ap.add_argument("--every", type=int, default=10, help="dashboard --foxglove-every")
    ap.add_argument("--rate", type=float, default=2000.0, help="loop rate (Hz)")
    ap.add_argument("--rt-priority", type=int, help="demo --rt-priority (SCHED_FIFO; root/CAP_SYS_NICE)")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="foxrate-"))
    port, fox_port = free_loopback_port(), free_loopback_port()
    cfg = write_loopback_config(tmp / "zenoh.json5", port)
    peer = write_peer_config(tmp / "dash.json5", f"tcp/127.0.0.1:{port}")
    demo = [CLI, "demo", "--realtime", "--zenoh", "--zenoh-config", str(cfg), "--no-log", "--json"]
    demo += ["--duration", str(a.warmup + a.seconds + 600), "--rate", str(a.rate), "-o", str(tmp / "out")]
    if a.rt_priority is not None:
        demo += ["--rt-priority", str(a.rt_priority)]
    dash = [CLI, "dashboard", "--zenoh-config", str(peer), "--device-id", DEVICE, "--listen", "127.0.0.1:0"]
    dash += ["--foxglove", "--foxglove-port", str(fox_port), "--foxglove-every", str(a.every)]
    load0 = os.getloadavg()
    procs = [subprocess.Popen(demo, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)]
    try:
        procs.append(subprocess.Popen(dash, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        out = procs[1].stdout
        assert out is not None
        url = page = None
        for _ in range(5):  # "foxglove: ws://HOST:PORT" and "dashboard: http://..." (stdout)
            line = out.readline()
            if m := re.search(r"foxglove: (ws://\S+)", line):
                url = m.group(1)
            if m := re.search(r"(http://127\.0\.0\.1:\d+/)", line):
                page = m.group(1)
            if url and page:
                break
        if url is None or page is None:
            sys.exit(f"the dashboard printed no foxglove URL: {procs[1].stderr.read()[-2000:]}")  # type: ignore[union-attr]
        res = asyncio.run(measure(url, a.warmup, a.seconds, a.every))
        stream = asyncio.run(dashboard_stream(page))
    finally:
        for p in reversed(procs):
            p.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.communicate(timeout=30)
    load1 = os.getloadavg()
    expected = a.rate / a.every
    print(f"loop {a.rate:g} Hz, --foxglove-every {a.every}: {expected:g} Hz per topic expected")
    print(f"rt priority: {a.rt_priority}; load average before {load0[0]:.2f}, after {load1[0]:.2f} "
          f"({os.cpu_count()} CPUs)")  # fmt: skip
    print(f"{'topic':<12}{'messages':>10}{'Hz (wall)':>12}{'Hz (daemon t)':>15}{'daemon s / wall s':>20}")
    for topic, r in sorted(res.items()):
        print(
            f"{topic:<12}{r['messages']:>10}{r['per_wall_s']:>12.1f}{r['per_daemon_s']:>15.1f}"
            f"{r['daemon_s'] / a.seconds:>20.2f}"
        )
    print(f"dashboard's Zenoh stream (whole run): {stream['messages']} batches, lost batches "
          f"{stream['lost_batches']}, lost cycles {stream['lost_cycles']}, publisher dropped "
          f"{stream['publisher_dropped']}")  # fmt: skip
    frac = res.get("/state", {}).get("cycles_fraction")
    if frac is not None:
        print(f"/state: {100 * frac:.1f} % of the every-{a.every}th cycles in the received span arrived")


if __name__ == "__main__":
    main()
