"""ServiceNotifier against a fake $NOTIFY_SOCKET: READY, STATUS, health-gated WATCHDOG pings."""

from __future__ import annotations

import logging
import threading
import time

import pytest
from helpers.fakesystemd import FakeSystemd

from anklebot_hil.app.service_notify import (
    JournalFormatter,
    LoopHealth,
    ServiceNotifier,
    syslog_priority,
    watchdog_interval_s,
)


@pytest.fixture(params=[False, True], ids=["path", "abstract"])
def systemd(request):
    fake = FakeSystemd(abstract=request.param)
    yield fake
    fake.close()


def _wait_for(pred, timeout: float = 3.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def test_ready_status_stopping(systemd):
    n = ServiceNotifier(env=systemd.env())
    assert n.enabled and n.watchdog_interval_s is None
    assert n.ready("mode passive, loop ok")
    assert n.status("mode resistive\nloop ok")
    assert n.stopping()
    assert _wait_for(lambda: len(systemd.messages) == 3)
    msgs = [m for _, m in systemd.messages]
    assert msgs[0] == "READY=1\nSTATUS=mode passive, loop ok"
    assert msgs[1] == "STATUS=mode resistive loop ok"  # STATUS is one line
    assert msgs[2].startswith("STOPPING=1\n")
    n.stop()


def test_noop_without_notify_socket():
    n = ServiceNotifier(lambda: (True, "ok"), env={})
    assert not n.enabled
    assert n.ready("x") is False and n.status("x") is False
    n.start()  # no thread without systemd
    n.stop()


def test_watchdog_pings_only_while_loop_advances(systemd):
    """Periodic WATCHDOG=1 at WatchdogSec/2 while the counter moves; none once it stalls."""
    counter = {"n": 0, "run": True}

    def loop() -> None:
        while counter["run"]:
            counter["n"] += 1
            time.sleep(0.002)

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    health = LoopHealth(lambda: counter["n"], max_age_s=0.1)
    # WATCHDOG_USEC 100 ms -> a ping every 50 ms
    n = ServiceNotifier(health, env=systemd.env(watchdog_usec=100_000), check_period_s=0.01)
    assert n.watchdog_interval_s == pytest.approx(0.05)
    n.ready("up")
    n.start()
    try:
        assert _wait_for(lambda: len(systemd.pings()) >= 6)
        first = systemd.pings()
        gaps = [b - a for a, b in zip(first, first[1:], strict=False)]
        assert max(gaps) < 1.0, gaps  # periodic, about every 50 ms (slack: a loaded host)
        counter["run"] = False  # the loop stalls: the counter stops advancing
        t.join()
        stalled_at = time.monotonic()
        time.sleep(1.0)
        # allow pings decided before the stall was visible (max_age 0.1 s) that leave late on a busy host
        late = [p for p in systemd.pings() if p > stalled_at + 0.5]
        assert late == [], f"watchdog kept pinging a stalled loop: {len(late)} pings"
        assert n.withheld >= 5
        assert any(m.startswith("STATUS=UNHEALTHY: loop stalled") for _, m in systemd.messages)
    finally:
        n.stop()


def test_fatal_fault_withholds_pings(systemd):
    fault: dict[str, str | None] = {"why": None}
    tick = {"n": 0}

    def cycles() -> int:
        tick["n"] += 1  # always advancing
        return tick["n"]

    n = ServiceNotifier(
        LoopHealth(cycles, 0.05, fatal=lambda: fault["why"]),
        env=systemd.env(watchdog_usec=60_000),
        check_period_s=0.01,
    )
    n.start()
    try:
        assert _wait_for(lambda: len(systemd.pings()) >= 3)
        fault["why"] = "firmware handshake lost"
        t0 = time.monotonic()
        time.sleep(0.3)
        assert [p for p in systemd.pings() if p > t0 + 0.08] == []
        assert any("fatal: firmware handshake lost" in m for _, m in systemd.messages)
    finally:
        n.stop()


def test_health_exception_is_unhealthy(systemd):
    def boom() -> tuple[bool, str]:
        raise RuntimeError("broken")

    n = ServiceNotifier(boom, env=systemd.env(watchdog_usec=40_000), check_period_s=0.01)
    n.start()
    time.sleep(0.2)
    n.stop()
    assert systemd.pings() == [] and n.withheld >= 2


def test_watchdog_interval_parsing():
    assert watchdog_interval_s({"WATCHDOG_USEC": "1000000"}) == 0.5
    assert watchdog_interval_s({}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"}) is None  # not ours
    assert watchdog_interval_s({"WATCHDOG_USEC": "junk"}) is None


def test_loop_health_with_fake_clock():
    now = {"t": 0.0}
    value = {"n": 0}
    h = LoopHealth(lambda: value["n"], max_age_s=0.1, clock=lambda: now["t"])
    assert h()[0]
    now["t"] = 0.05
    value["n"] = 1
    assert h()[0]
    now["t"] = 0.2  # 150 ms without a new cycle
    ok, msg = h()
    assert not ok and "stalled" in msg and "150 ms" in msg


def test_journal_formatter_prefixes_every_line():
    levels = (logging.DEBUG, logging.INFO, logging.WARNING, logging.ERROR, logging.CRITICAL)
    assert [syslog_priority(x) for x in levels] == [7, 6, 4, 3, 2]
    rec = logging.LogRecord("anklebot", logging.ERROR, __file__, 1, "bus lost\ndetail", None, None)
    assert JournalFormatter().format(rec) == "<3>anklebot: bus lost\n<3>detail"
