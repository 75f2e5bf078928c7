"""The README's dashboard screenshot, in one command: a healthy realtime session, no stop latched.

    python benchmarks/dashboard_screenshot.py --output docs/img/dashboard.png [--rate 500]

Starts ``anklebot-hil demo --realtime --zenoh`` (Experiment 1, user 1) on a free loopback port and
``anklebot-hil dashboard`` connected to it, opens the page in Debian's headless Chromium (Playwright,
``executable_path``), waits until the plots hold ``--window`` s of data, the motor is enabled and no
flag is latched or on at stop severity, then saves the page as a PNG (palette-quantised with PIL when
it is larger than ``--max-kb``) and stops every process it started.

The loop rate defaults to 500 Hz, not 2 kHz: on a small shared host (2 cores, other work running)
host stalls at 2 kHz trip the loop-overrun / stale-frame watchdogs, and the stop they latch is a real
reading of that host, not what a session on the lab PC looks like. If a stop latches anyway the demo
is restarted (``--attempts``), never reset behind the operator's back. Not a test: it makes a figure.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from anklebot_hil.io.streaming.session import (  # noqa: E402
    free_loopback_port,
    write_loopback_config,
    write_peer_config,
)

CLI = str(Path(sys.executable).with_name("anklebot-hil"))
CHROMIUM = "/usr/bin/chromium"
CHROME_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking"]
CHROME_ARGS += ["--disable-component-update", "--disable-sync", "--no-first-run"]

#: Page state the screenshot waits for (evaluated in the page; ``window.dash`` is the page's state).
HEALTH_JS = """(() => {
  const d = window.dash, p = d && d.lastPanel, t = d && d.cols.t_s;
  if (!p || !t || t.length < 2) return {ready: false, why: "no data yet"};
  const span = t[t.length - 1] - t[0];
  const latched = p.flags.filter((f) => f.state === "latched").map((f) => f.name);
  const stopOn = p.flags.filter((f) => f.state === "on" && f.severity >= 3).map((f) => f.name);
  const on = p.flags.filter((f) => f.state === "on").map((f) => f.name);
  return {span: span, t: t[t.length - 1], motor: p.motor_enabled, alive: p.alive, latched: latched,
          stop_on: stopOn, on: on, mode: p.mode, p99_us: (p.timing || {}).lateness_p99_us};
})()"""


def stop(proc: subprocess.Popen) -> None:
    """SIGTERM (the demo ramps torque to zero and closes its outputs), then SIGKILL if it hangs."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def start(tmp: Path, a: argparse.Namespace, k: int) -> tuple[list[subprocess.Popen], str]:
    port = free_loopback_port()
    cfg = write_loopback_config(tmp / f"zenoh{k}.json5", port)
    demo = subprocess.Popen(
        [CLI, "demo", "--realtime", "--zenoh", "--zenoh-config", str(cfg), "--rate", str(a.rate)]
        + ["-e", str(a.experiment), "-u", str(a.user), "--duration", "900", "--no-log", "-o", str(tmp)]
        + (["--rt-priority", str(a.rt_priority)] if a.rt_priority else []),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    dash = subprocess.Popen(
        [CLI, "dashboard", "--operator", "--listen", "127.0.0.1:0", "--zenoh-config"]
        # the operator's page (its URL carries the token), on a daemon without access control: a
        # peer without credentials
        + [str(write_peer_config(tmp / f"dash{k}.json5", f"tcp/127.0.0.1:{port}"))],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    procs: list[subprocess.Popen] = [demo, dash]
    assert dash.stdout is not None
    m = re.search(r"(http://127\.0\.0\.1:\d+/\S*)", dash.stdout.readline())  # ?token=...
    if not m:
        for p in procs:
            stop(p)
        raise RuntimeError("the dashboard printed no URL")
    return procs, m.group(1)


def wait_healthy(page: Any, a: argparse.Namespace) -> dict | None:
    """The page's health once it holds ``a.window`` s of data; None if a stop latched first."""
    deadline = time.monotonic() + a.timeout
    h: dict = {}
    while time.monotonic() < deadline:
        h = page.evaluate(HEALTH_JS)
        if h.get("latched") or h.get("stop_on"):
            print(f"  stop at t={h['t']:.1f} s: latched {h['latched']} on {h['stop_on']}", flush=True)
            return None
        if h.get("span", 0) >= a.window - 0.05 and h.get("motor") is True and h.get("alive"):
            return h
        time.sleep(0.25)
    raise TimeoutError(f"page not ready after {a.timeout:.0f} s: {h}")


def save_png(png: bytes, out: Path, max_kb: float) -> None:
    from PIL import Image

    if len(png) > max_kb * 1024:  # a UI of flat colours: a 256-colour palette is visually lossless
        img = Image.open(io.BytesIO(png)).convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
        buf = io.BytesIO()
        img.save(buf, format="PNG", optimize=True)
        png = buf.getvalue()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(png)


def attempt(browser: Any, tmp: Path, a: argparse.Namespace, k: int) -> bool:
    """One demo + dashboard; True once the screenshot is saved, False if a stop latched first."""
    procs, url = start(tmp, a, k)
    try:
        page = browser.new_page(viewport={"width": a.width, "height": a.height})
        page.goto(url)
        newest_t = "dash.cols.t_s && dash.cols.t_s[dash.cols.t_s.length - 1]"
        # past the start-up transient (emulator and loop warming up), with a full window behind it
        ready = f"window.dash && {newest_t} > {a.settle}"
        page.wait_for_function(ready, timeout=a.timeout * 1e3, polling=250)
        h = wait_healthy(page, a)
        if h is None:
            page.close()
            return False
        time.sleep(0.3)  # one more repaint
        save_png(page.screenshot(full_page=True), a.output, a.max_kb)
        print(f"saved {a.output} ({a.output.stat().st_size / 1024:.0f} kB) at daemon t={h['t']:.1f} s,")
        print(f"  mode {h['mode']}, motor enabled, lateness p99 {h['p99_us']:.0f} us")
        print(f"  flags on (none latched): {', '.join(h['on']) or 'none'}")
        return True
    finally:
        for p in reversed(procs):
            stop(p)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--output", type=Path, default=ROOT / "docs" / "img" / "dashboard.png")
    ap.add_argument("--rate", type=float, default=500.0, help="demo loop rate (Hz)")
    ap.add_argument(
        "--rt-priority", type=int, default=10, help="SCHED_FIFO priority of loop and emulator (0: none)"
    )
    ap.add_argument("--experiment", type=int, default=1)
    ap.add_argument("--user", type=int, default=1)
    ap.add_argument("--window", type=float, default=10.0, help="seconds of plotted data to wait for")
    ap.add_argument("--settle", type=float, default=15.0, help="daemon seconds before the screenshot")
    ap.add_argument("--width", type=int, default=1400)
    ap.add_argument("--height", type=int, default=1000)
    ap.add_argument("--attempts", type=int, default=3, help="demo restarts if a stop latches")
    ap.add_argument("--timeout", type=float, default=300.0, help="per attempt (s, wall)")
    ap.add_argument("--max-kb", type=float, default=300.0)
    a = ap.parse_args()
    if not Path(CHROMIUM).exists():
        sys.exit(f"{CHROMIUM} missing: run bash .ci/install_browser.sh")
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="anklebot-shot-") as d, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROME_ARGS)
        try:
            for k in range(a.attempts):
                if attempt(browser, Path(d), a, k):
                    return
            sys.exit(f"a stop latched in each of {a.attempts} attempts: no healthy screenshot")
        finally:
            with contextlib.suppress(Exception):
                browser.close()


if __name__ == "__main__":
    main()
