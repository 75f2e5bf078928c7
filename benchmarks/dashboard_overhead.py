"""Cost of ``anklebot-hil dashboard`` + open pages for the realtime loop: A/B in one invocation.

    python benchmarks/dashboard_overhead.py [--seconds 10] [--reps 2] [--pages 3] [--ws-pages]
        [--rt-priority 10]

Both modes run ``run_emulated(realtime=True)`` with the usual outputs (MCAP logger process + Zenoh
publisher on a free loopback port):

  none - nothing else;
  dash - plus ``anklebot-hil dashboard`` in its own process connected to it, and ``--pages`` pages
         open on it: headless Chromium tabs (Debian's /usr/bin/chromium via Playwright), or plain
         WebSocket clients with ``--ws-pages`` (or when Chromium is missing).

The modes alternate so slow drifts of a shared host hit both. Prints the loop lateness percentiles
per run and pooled, the p99 ratio dash/none pooled and per back-to-back pair (acceptance: pooled
<= 1.10), the dashboard's CPU time, the host's load average at start and end, and the time of a
10^6-iteration ``s += i`` loop measured in the same run (the "loop unit").
Not a test: figures to compare.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import re
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from loopunit import loop_unit as loop_unit_s  # noqa: E402
from streaming_overhead import pct  # noqa: E402

from anklebot_hil.app.session import run_emulated  # noqa: E402
from anklebot_hil.core.record import COL  # noqa: E402
from anklebot_hil.device.profile import load_profile  # noqa: E402
from anklebot_hil.io.outputs import Outputs  # noqa: E402
from anklebot_hil.io.streaming.session import (  # noqa: E402
    free_loopback_port,
    write_loopback_config,
    write_peer_config,
)

CLI = str(Path(sys.executable).with_name("anklebot-hil"))
CHROMIUM = "/usr/bin/chromium"
DEVICE = "anklebot01"


class Pages:
    """``n`` pages on the dashboard, in a thread: Chromium tabs or plain WebSocket readers."""

    def __init__(self, url: str, n: int, browser: bool) -> None:
        self.url, self.n, self.browser = url, n, browser
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.messages = 0
        self.thread = threading.Thread(target=self._run_browser if browser else self._run_ws, daemon=True)
        self.thread.start()
        if not self.ready.wait(120):
            raise RuntimeError("pages did not connect")

    def _run_browser(self) -> None:
        from playwright.sync_api import sync_playwright

        args = ["--no-sandbox", "--disable-gpu", "--disable-background-networking"]
        args += ["--disable-component-update", "--disable-sync", "--no-first-run"]
        with sync_playwright() as pw:
            b = pw.chromium.launch(executable_path=CHROMIUM, args=args)
            tabs = [b.new_page(viewport={"width": 1500, "height": 1100}) for _ in range(self.n)]
            for t in tabs:
                t.goto(self.url)
            for t in tabs:
                t.wait_for_function("window.dash && window.dash.messages > 0", timeout=60_000)
            self.ready.set()
            self.stop.wait()
            self.messages = sum(t.evaluate("dash.messages") for t in tabs)
            b.close()

    def _run_ws(self) -> None:
        import aiohttp

        async def one(session: aiohttp.ClientSession) -> None:
            async with session.ws_connect(self.url.replace("http", "ws") + "ws") as ws:
                while not self.stop.is_set():
                    try:
                        await ws.receive(timeout=0.5)
                        self.messages += 1
                    except TimeoutError:
                        pass

        async def main() -> None:
            async with aiohttp.ClientSession() as s:
                tasks = [asyncio.create_task(one(s)) for _ in range(self.n)]
                self.ready.set()
                await asyncio.gather(*tasks)

        asyncio.run(main())

    def close(self) -> int:
        self.stop.set()
        self.thread.join(60)
        return self.messages


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / 100.0  # utime + stime in clock ticks (USER_HZ 100)


def run_once(dash: bool, a: argparse.Namespace, tmp: Path, k: int) -> dict:
    prof = load_profile()
    port = free_loopback_port()
    cfg = write_loopback_config(tmp / f"zenoh{k}.json5", port)
    outputs = Outputs(
        device_id=DEVICE,
        log_dir=tmp / f"log{k}",
        metadata={"friction_feedforward": "true", "gravity_feedforward": "true", "bench": "1"},
        zenoh=True,
        zenoh_config=cfg,
    )
    proc = pages = None
    extra: dict = {}
    if dash:
        proc = subprocess.Popen(
            [CLI, "dashboard", "--listen", "127.0.0.1:0", "--zenoh-config"]
            # read-only, on a daemon without access control: a peer without credentials
            + [str(write_peer_config(tmp / f"dash{k}.json5", f"tcp/127.0.0.1:{port}"))],
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
        m = re.search(r"(http://127\.0\.0\.1:\d+/)", proc.stdout.readline())
        if not m:
            raise RuntimeError("dashboard did not start")
        pages = Pages(m.group(1), a.pages, browser=not a.ws_pages and Path(CHROMIUM).exists())
        cpu0 = cpu_s(proc.pid)
    try:
        kw = {"realtime": True, "outputs": outputs, "rt_priority": a.rt_priority}
        res = run_emulated(prof, experiment=1, duration_s=a.seconds, **kw)
    finally:
        outputs.close()
        if proc is not None and pages is not None:
            extra["dashboard_cpu_s"] = cpu_s(proc.pid) - cpu0
            extra["page_messages"] = pages.close()
            proc.terminate()
            proc.wait(30)
    tm = res.summary["timing"]
    return {
        "mode": "dash" if dash else "none",
        "lateness_s": res.records[:, COL["lateness_s"]],
        "cycles": len(res.records),
        "overruns": tm["overruns"],
        **extra,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--reps", type=int, default=2, help="pairs of (none, dash) runs")
    ap.add_argument("--pages", type=int, default=3)
    ap.add_argument(
        "--ws-pages", action="store_true", help="plain WebSocket clients instead of Chromium tabs"
    )
    ap.add_argument(
        "--rt-priority",
        type=int,
        default=None,
        help="SCHED_FIFO priority of the loop, as deploy/anklebot-hil.service sets (10); needs root",
    )
    a = ap.parse_args()
    load0 = os.getloadavg()[0]
    unit = loop_unit_s()
    kind = "ws clients" if a.ws_pages or not Path(CHROMIUM).exists() else "Chromium tabs"
    print(
        f"{a.seconds:g} s per run, {a.reps} x (none, dash), {a.pages} {kind}, loop unit {unit * 1e3:.1f} ms,"
        f" loop {'SCHED_FIFO ' + str(a.rt_priority) if a.rt_priority is not None else 'SCHED_OTHER'}"
    )
    print(
        f"{'run':<10} {'p50_us':>8} {'p99_us':>8} {'p99.9_us':>9} {'max_us':>10} "
        f"{'cycles':>7} {'overruns':>8}"
    )
    runs = []
    with tempfile.TemporaryDirectory(prefix="anklebot-dash-bench-") as d:
        for k in range(2 * a.reps):
            r = run_once(k % 2 == 1, a, Path(d), k)
            runs.append(r)
            s = pct(r["lateness_s"])
            line = (
                f"{r['mode']}#{k // 2 + 1:<5} {s['p50_us']:>8.0f} {s['p99_us']:>8.0f} {s['p99_9_us']:>9.0f}"
            )
            line += f" {s['max_us']:>10.0f} {r['cycles']:>7d} {r['overruns']:>8d}"
            if r["mode"] == "dash":
                cpu = r["dashboard_cpu_s"]
                line += f"  dashboard cpu {cpu:.2f} s ({cpu / a.seconds * 100:.0f} % of one core,"
                line += f" {cpu / unit:.0f} loop units) page msgs {r['page_messages']}"
            print(line, flush=True)
    pooled = {
        m: pct(np.concatenate([r["lateness_s"] for r in runs if r["mode"] == m])) for m in ("none", "dash")
    }
    ratio = pooled["dash"]["p99_us"] / pooled["none"]["p99_us"]
    for m in ("none", "dash"):
        print(f"{m + ' (all)':<10} p50 {pooled[m]['p50_us']:.0f} us  p99 {pooled[m]['p99_us']:.0f} us")
    pairs = [  # each (none, dash) pair ran back to back: its ratio sees the least host drift
        pct(runs[i + 1]["lateness_s"])["p99_us"] / pct(runs[i]["lateness_s"])["p99_us"]
        for i in range(0, len(runs), 2)
    ]
    print("p99 ratio dash/none per pair: " + ", ".join(f"{r:.3f}" for r in pairs))
    print(f"p99 ratio dash/none: pooled {ratio:.3f} ({'PASS' if ratio <= 1.10 else 'FAIL'}, limit 1.10)")
    print(f"load average (1 min) at start / end: {load0:.2f} / {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
