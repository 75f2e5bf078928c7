"""The dashboard in a real headless Chromium, fed by a realtime demo over real Zenoh on loopback.

One session (module fixture): ``anklebot-hil demo --realtime --zenoh`` on a free port with an E-stop
injected in the emulator at ``FAULT_T``, ``anklebot-hil dashboard`` connected to it, a Zenoh
subscriber in the test, Debian's Chromium driven by Playwright. The tests run in order on it:
the plot advances, the page's estimates equal the subscriber's for the same cycle, the E-stop turns
FW_ESTOP red and latched within 1 s of daemon time, several tabs all get data, "Reset faults" asks for
confirmation and shows the daemon's reply, killing the daemon shows the offline banner and disables
the controls, and a daemon started again on the same endpoint brings the page back by itself.

The rig's dashboard runs with ``--operator`` and its page is opened with the tokened URL it prints (the
controls); a second dashboard runs without it (read-only), and a page without the token on the
operator dashboard is read-only too. The daemon's Zenoh config has no access control here (the roles'
Zenoh logins are tested in tests/app/test_dashboard_auth.py and tests/io/test_security_zenoh.py): the
dashboards get a peer config without credentials (``--zenoh-config``).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import orjson
import pytest
import zenoh

from anklebot_hil.io.streaming import Keys, client_config
from anklebot_hil.io.streaming.session import free_loopback_port, write_loopback_config, write_peer_config
from anklebot_hil.observers import bank
from anklebot_hil.safety.flags import MASK

CHROMIUM = "/usr/bin/chromium"
pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason=f"{CHROMIUM} missing: run .ci/install_browser.sh (apt chromium)"
)
CHROME_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
CLI = str(Path(sys.executable).with_name("anklebot-hil"))
DEVICE = "anklebot01"
FAULT_T = 40.0  # emulator time of the E-stop: late enough for a slow start on a busy machine (at 20 s the
# page was once ready after the fault, under two CPU hogs beside CI's other test worker)
ESTOP_MASK = MASK["FW_ESTOP"]
WAIT_MS = 180_000  # the page's default timeout


class Sub:
    """Zenoh subscriber of the test: estimates and state rows by cycle."""

    def __init__(self, endpoint: str) -> None:
        deadline = time.monotonic() + 120
        while True:  # a client cannot open before the daemon listens
            try:
                self.session = zenoh.open(client_config(endpoint))
                break
            except zenoh.ZError:
                assert time.monotonic() < deadline, "daemon never listened"
                time.sleep(0.1)
        keys = Keys(DEVICE)
        self.est: dict[int, dict[str, Any]] = {}
        self.state: dict[int, dict[str, Any]] = {}
        self.estop_t: float | None = None  # daemon time of the first row with FW_ESTOP set
        self._lock = threading.Lock()
        self.subs = [
            self.session.declare_subscriber(keys.estimates, self._cb(self.est)),
            self.session.declare_subscriber(keys.state, self._cb(self.state)),
        ]

    def _cb(self, store: dict[int, dict[str, Any]]):  # noqa: ANN202
        def cb(sample: zenoh.Sample) -> None:
            m = orjson.loads(sample.payload.to_bytes())
            cols = {k: v for k, v in m.items() if isinstance(v, list)}
            with self._lock:
                for i in range(m["count"]):
                    store[m["seq_first"] + i] = {k: v[i] for k, v in cols.items()}
                    if self.estop_t is None and "flags" in cols and int(cols["flags"][i]) & ESTOP_MASK:
                        self.estop_t = cols["t_s"][i]
                while len(store) > 200_000:
                    store.pop(next(iter(store)))

        return cb

    def row(self, kind: str, cycle: int, wait_s: float = 10.0) -> dict[str, Any] | None:
        """The row of ``cycle`` as this subscriber received it, waiting up to ``wait_s`` for it: the page
        may show a sample before this process's callback has stored the same one (a loaded host)."""
        deadline = time.monotonic() + wait_s
        while True:
            with self._lock:
                got = (self.est if kind == "est" else self.state).get(cycle)
            if got is not None or time.monotonic() >= deadline:
                return got
            time.sleep(0.02)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def start_demo(cfg: Path, out: Path, duration: float, faults: list[str]) -> subprocess.Popen:
    args = [CLI, "demo", "--realtime", "--zenoh", "--zenoh-config", str(cfg), "--duration", str(duration)]
    args += ["-o", str(out), "--json", "--no-log"]
    for f in faults:
        args += ["--fault", f]
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def start_dashboard(peer_cfg: Path, *extra: str) -> tuple[subprocess.Popen, str]:
    """``anklebot-hil dashboard`` on a free port; its process and the URL it prints (token and all)."""
    dash = subprocess.Popen(
        [
            CLI,
            "dashboard",
            "--zenoh-config",
            str(peer_cfg),
            "--device-id",
            DEVICE,
            "--listen",
            "127.0.0.1:0",
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert dash.stdout is not None and dash.stderr is not None
    line = dash.stdout.readline()  # "dashboard: http://127.0.0.1:PORT/[?token=...]"
    m = re.search(r"(http://127\.0\.0\.1:\d+/(\?token=\S+)?)", line)
    assert m, f"no URL from the dashboard: {line!r} {dash.stderr.read()[-2000:] if dash.poll() else ''}"
    return dash, m.group(1)


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    with contextlib.suppress(Exception):
        proc.communicate(timeout=20)


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    from playwright.sync_api import sync_playwright

    tmp = tmp_path_factory.mktemp("dash")
    port = free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = write_loopback_config(tmp / "zenoh.json5", port)
    peer_cfg = write_peer_config(tmp / "dash.json5", endpoint)
    demo = start_demo(cfg, tmp / "out", 600.0, [f"estop@{FAULT_T}+0.5"])
    rig: dict[str, Any] = {"tmp": tmp, "cfg": cfg, "demo": demo, "procs": [demo]}
    try:
        dash, op_url = start_dashboard(peer_cfg, "--operator")
        rig["procs"].append(dash)
        assert "?token=" in op_url, op_url
        rig["url"], rig["op_url"] = op_url.split("?")[0], op_url  # without / with the token
        ro, rig["ro_url"] = start_dashboard(peer_cfg)  # without --operator: read-only
        rig["procs"].append(ro)
        assert "?token=" not in rig["ro_url"]
        rig["sub"] = Sub(endpoint)
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROME_ARGS)
            page = browser.new_page(viewport={"width": 1500, "height": 1180})
            # every wait below is for something that comes; a loaded host only makes it come later (CI
            # under two CPU hogs once took over 30 s for a full-page screenshot). Never wall-timed.
            page.set_default_timeout(WAIT_MS)
            page.goto(rig["op_url"])  # the operator's page: the token becomes a cookie, the URL clean
            page.wait_for_function("window.dash && window.dash.cycle.length > 20")
            assert page.url == rig["url"] and page.evaluate("dash.controls") is True
            rig.update(browser=browser, page=page)
            yield rig
            browser.close()
    finally:
        if "sub" in rig:
            rig["sub"].close()
        for p in rig["procs"]:
            stop(p)


def page_t(page: Any) -> float:
    return page.evaluate("dash.cols.t_s ? dash.cols.t_s[dash.cols.t_s.length - 1] : -1")


def test_theta_plot_data_advances_and_matches_the_stream(rig: dict[str, Any]) -> None:
    page, sub = rig["page"], rig["sub"]
    read = (
        "(() => { const d = dash.plots.theta.u.data; const n = d[0].length; return"
        " {n: n, t: d[0][n - 1], theta: d[1][n - 1], cycle: dash.cycle[dash.cycle.length - 1]}; })()"
    )
    a = page.evaluate(read)
    n_t = "dash.plots.theta.u.data[0].length"
    last_t = f"dash.plots.theta.u.data[0][{n_t} - 1]"
    # 0.5 s of daemon time is 100 points at the page's 200 Hz, fewer when the realtime loop skips
    # deadlines on a loaded host (28 once under two CPU hogs): wait for both, in whatever time it takes
    page.wait_for_function(f"{last_t} > {a['t']} + 0.5 && {n_t} > 50")
    b = page.evaluate(read)
    assert b["n"] > 50 and b["t"] > a["t"] + 0.5
    # the θ the page plots is the daemon's θ of that cycle, as a plain Zenoh subscriber receives it
    # (read from the page's window in one evaluation: the plot redraws on its own frame clock)
    last = page.evaluate("dash.latest()")
    row = sub.row("state", last["cycle"])
    assert row is not None and row["theta_rad"] == last["theta_rad"] and row["t_s"] == last["t_s"]


def test_estimates_equal_the_subscribers_for_the_same_cycle(rig: dict[str, Any]) -> None:
    page, sub = rig["page"], rig["sub"]
    latest = page.evaluate("dash.latest()")
    est_cols = [c for c in latest if c.startswith("est_")]
    assert len(est_cols) == len(bank.columns())  # read from the stream's field names: every observer
    row = sub.row("est", latest["cycle"])
    assert row is not None, latest["cycle"]
    for c in est_cols:
        assert latest[c] == row[c], (c, latest[c], row[c])
    assert latest["tau_lc_nm"] == sub.row("state", latest["cycle"])["tau_lc_nm"]
    # the page labels them and computes an NRMSE for each
    text = page.inner_text("#nrmse")
    for label in ("GMO (int)", "KF (int)", "KF-M (int)", "GMO (act)", "KF (act)", "KF-M (act)"):
        assert label in text
    assert re.search(r"\b\d\.\d{3}\b", text) and "%" not in text, text  # fractions, as the reports
    # the header names the experiment the rows carry, and every loop-timing field is filled
    assert page.inner_text("#experiment").startswith("1 sine"), page.inner_text("#experiment")
    timing = dict(line.split("\t", 1) for line in page.inner_text("#timing").splitlines())
    for field in ("lateness p99", "lateness max", "overruns", "stalls > 10 periods"):
        assert timing[field] != "—", timing


def test_estop_turns_its_flag_red_and_latched_within_1_s(rig: dict[str, Any]) -> None:
    page, sub = rig["page"], rig["sub"]
    assert sub.estop_t is None, "page ready too late to see the fault appear"
    row = page.locator("#flag-FW_ESTOP")
    assert row.get_attribute("data-state") == "clear"
    deadline = time.monotonic() + 20 * FAULT_T  # the emulator runs far slower than realtime when overloaded
    while row.get_attribute("data-state") != "latched":
        assert time.monotonic() < deadline, "FW_ESTOP never latched on the page"
        time.sleep(0.02)
    shown = page.evaluate("dash.flagShown.FW_ESTOP")  # recorded by the page as it repaints the row
    assert shown["state"] == "latched"
    t_seen = shown["page_t"]  # the newest daemon time the page held when the row turned red
    # the emulator's clock lags the daemon's on an overloaded host: time the flag from its first row
    t_fault = sub.estop_t
    # (the page holds every 10th cycle, and the safety stream can overtake a state batch on a loaded
    # host, so its newest row may sit before the transition: red early is fine, late by 1 s is not)
    assert t_fault is not None and -1.0 <= t_seen - t_fault < 1.0, (t_fault, t_seen)
    bg = row.locator("td").first.evaluate("e => getComputedStyle(e).backgroundColor")
    assert bg == "rgb(208, 2, 27)", bg  # --stop red
    assert page.locator("#banner-latched").is_visible()
    assert "FW_ESTOP" in page.inner_text("#banner-latched")
    time.sleep(0.5)
    page.screenshot(path=str(rig["tmp"] / "dashboard.png"), full_page=True)
    shot = os.environ.get("ANKLEBOT_DASHBOARD_SCREENSHOT")
    if shot:
        shutil.copy(rig["tmp"] / "dashboard.png", shot)


def test_several_tabs_all_get_data(rig: dict[str, Any]) -> None:
    browser = rig["browser"]
    ctx = browser.new_context(viewport={"width": 900, "height": 700})
    try:
        # 4 more renderers: 20 real tabs on a shared 2-core CI host took minutes (load average ~40)
        ctx.set_default_timeout(WAIT_MS)  # generous, never wall-timed
        tabs = [ctx.new_page() for _ in range(4)]
        for t in tabs:
            t.goto(rig["url"], wait_until="commit")
        for t in tabs:
            t.wait_for_function("window.dash && window.dash.cycle.length > 5", polling=200)
        first = [t.evaluate("dash.cycle[dash.cycle.length - 1]") for t in tabs]
        for t, c in zip(tabs, first, strict=True):
            t.wait_for_function(f"dash.cycle[dash.cycle.length - 1] > {c}", polling=200)
        assert all(t.evaluate("dash.estimators.length") == len(bank.columns()) for t in tabs)
        assert rig["page"].evaluate("dash.alive")
    finally:
        ctx.close()


def test_pages_without_the_token_are_read_only_and_the_operator_page_has_the_controls(
    rig: dict[str, Any],
) -> None:
    page = rig["page"]  # opened with the tokened URL
    assert page.inner_text("#pill-role") == "view: operator"
    assert page.locator("#controls").is_visible() and page.locator("#readonly").is_hidden()
    ctx = rig["browser"].new_context(viewport={"width": 1500, "height": 1180})  # no cookie here
    try:
        ctx.set_default_timeout(WAIT_MS)  # generous, never wall-timed
        for url, why, n_controls in (
            (rig["url"], "open the operator URL", 1),  # the operator dashboard, without the token
            (rig["ro_url"], "without --operator", 0),  # a dashboard started without --operator
        ):
            p = ctx.new_page()
            p.goto(url)
            p.wait_for_function("window.dash && window.dash.cycle.length > 20 && dash.readOnly")  # live data
            assert p.locator("#readonly").is_visible() and why in p.inner_text("#readonly"), url
            assert p.inner_text("#pill-role") == "view: read-only"
            assert (
                p.locator("#btn-enable").count() == n_controls and not p.locator("#btn-enable").is_visible()
            )
            # a command sent by hand on the page's own socket (devtools) is answered with the reason
            p.evaluate("dash.ws.send(JSON.stringify({type: 'cmd', id: 99, verb: 'enable_motor', args: {}}))")
            p.wait_for_function("dash.lastReply && dash.lastReply.id === 99")
            r = p.evaluate("dash.lastReply")
            assert r["ok"] is False and why in r["error"], r
        p.screenshot(path=str(rig["tmp"] / "readonly.png"), full_page=True)
        shot = os.environ.get("ANKLEBOT_DASHBOARD_SCREENSHOT_RO")
        if shot:
            shutil.copy(rig["tmp"] / "readonly.png", shot)
    finally:
        ctx.close()


@pytest.mark.stress
def test_twenty_tabs_all_get_data(rig: dict[str, Any]) -> None:
    """The issue's 20 tabs, real renderers (19 here + the rig's page): every one gets data and keeps
    advancing, the server counts 20 pages, and the first page stays live. Needs a quiet host (20
    Chromium renderers on 2 cores): ``pytest -m stress tests/app/test_dashboard_browser.py``."""
    import json
    import urllib.request

    browser = rig["browser"]
    ctx = browser.new_context(viewport={"width": 900, "height": 700})
    try:
        ctx.set_default_timeout(300_000)  # never wall-timed: a loaded host only makes it slower
        t0 = time.monotonic()
        tabs = [ctx.new_page() for _ in range(19)]
        for t in tabs:
            t.goto(rig["url"], wait_until="commit")
        for t in tabs:
            t.wait_for_function("window.dash && window.dash.cycle.length > 5", polling=250)
        t_all = time.monotonic() - t0
        first = [t.evaluate("dash.cycle[dash.cycle.length - 1]") for t in tabs]
        for t, c in zip(tabs, first, strict=True):
            t.wait_for_function(f"dash.cycle[dash.cycle.length - 1] > {c}", polling=250)
        with urllib.request.urlopen(rig["url"] + "stats", timeout=30) as r:
            stats = json.load(r)
        pages = stats["pages"]
        assert len(pages) >= 20, len(pages)
        assert all(p["sent"] > 0 for p in pages)
        assert all(p["queued"] <= 32 for p in pages)  # Page.queue is bounded: slow pages drop, counted
        assert rig["page"].evaluate("dash.alive")
        print(
            f"20 tabs: all showing data {t_all:.1f} s after opening; per page sent "
            f"{min(p['sent'] for p in pages)}-{max(p['sent'] for p in pages)}, dropped "
            f"{sum(p['dropped'] for p in pages)} in all"
        )
    finally:
        ctx.close()


def test_reset_faults_asks_for_confirmation_and_shows_the_reply(rig: dict[str, Any]) -> None:
    page, sub = rig["page"], rig["sub"]
    # not only after the E-stop test (pytest -k, xdist --dist load): wait for it here
    deadline = time.monotonic() + 20 * FAULT_T
    while sub.estop_t is None:
        assert time.monotonic() < deadline, "FW_ESTOP never appeared in the stream"
        time.sleep(0.05)
    t_clear = sub.estop_t + 1.0  # the E-stop lasts 0.5 s
    page.wait_for_function(f"dash.cols.t_s[dash.cols.t_s.length - 1] > {t_clear}")
    page.click("#btn-reset")
    assert page.locator("#confirm").is_visible()  # nothing sent before the operator confirms
    assert page.evaluate("dash.lastReply") is None
    page.click("#confirm-cancel")
    time.sleep(0.3)
    assert page.evaluate("dash.lastReply") is None
    page.click("#btn-reset")
    page.click("#confirm-ok")
    page.wait_for_function("dash.lastReply !== null")
    reply = page.evaluate("dash.lastReply")
    assert reply["verb"] == "reset_faults" and "round_trip_s" in reply  # went to the daemon and back
    text = page.inner_text("#reply")
    if reply["ok"]:
        assert text.startswith("reset_faults: ok") and "reset" in reply["result"]["message"]
        page.wait_for_function("document.getElementById('flag-FW_ESTOP').dataset.state !== 'latched'")
    else:  # e.g. a cause persisting on an overloaded host: the daemon says why
        assert text.startswith("reset_faults: error") and reply["error"] in text


def test_killing_the_daemon_shows_offline_and_disables_controls_then_recovers(rig: dict[str, Any]) -> None:
    page = rig["page"]
    assert page.locator("#banner-offline").is_hidden()
    assert not page.locator("#btn-disable").is_disabled()
    rig["demo"].kill()
    page.wait_for_selector("#banner-offline", state="visible")
    for sel in ("#btn-start", "#btn-stop", "#btn-mode", "#btn-enable", "#btn-reset", "#btn-disable"):
        assert page.locator(sel).is_disabled(), sel
    assert page.inner_text("#pill-daemon") == "daemon: offline"
    # a daemon on the same endpoint again: the dashboard's peer session reconnects, the page follows
    demo2 = start_demo(rig["cfg"], rig["tmp"] / "out2", 60.0, [])
    rig["procs"].append(demo2)
    page.wait_for_selector("#banner-offline", state="hidden")
    assert not page.locator("#btn-reset").is_disabled()
    c = page.evaluate("dash.cycle[dash.cycle.length - 1]")
    page.wait_for_function(f"dash.cycle[dash.cycle.length - 1] != {c}")
