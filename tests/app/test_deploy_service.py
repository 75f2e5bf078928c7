"""``anklebot-hil run`` under a fake systemd: READY after the handshake, STATUS, WATCHDOG, SIGTERM.

python-can's ``virtual`` bus is in-process only, so a small harness (written to tmp, run in a
subprocess) starts the emulated firmware in a thread on a virtual channel and then runs the real CLI
entry point ``anklebot-hil run --config FILE`` in the same process. Test-only hooks live in the
harness, never in the product: the firmware starts late (so READY=1 must wait for it), markers
``X-HARNESS=...`` are sent to the same notify socket (same receiver queue, so their order relative to
the daemon's messages is the real order), and ``Daemon.cycle`` sleeps once to stall the loop.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from helpers.fakesystemd import FakeSystemd

from anklebot_hil.io.mcap_recover import read_session_info

REPO = Path(__file__).resolve().parents[2]
PROFILE = REPO / "device_profiles" / "anklebot.toml"

RATE_HZ = 500.0
WATCHDOG_USEC = 200_000  # pings every 100 ms
FW_DELAY_S = 1.0  # firmware powers on this long after the daemon starts waiting for it
STALL_AFTER = int(1.5 * RATE_HZ)  # cycles before the one stalled cycle
STALL_S = 2.0

HARNESS = textwrap.dedent(
    '''
    """Test harness: firmware thread + ``anklebot-hil run`` on one in-process virtual bus."""
    import os
    import socket
    import sys
    import threading
    import time


    def main(cfg_path, channel, fw_delay, stall_after, stall_s, profile, rate_hz):
        import can

        from anklebot_hil.loop import daemon as daemon_mod
        from anklebot_hil.app.cli import app
        from anklebot_hil.device.profile import load_profile
        from firmware_sim.firmware import Firmware

        addr = os.environ["NOTIFY_SOCKET"]
        mark_sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)

        def mark(what):
            mark_sock.sendto(f"X-HARNESS={what}".encode(), addr)

        # --- the loop stalls once, on purpose (test-only patch) ---
        orig_cycle = daemon_mod.Daemon.cycle
        stalled = []

        def cycle(self, t, lateness=0.0):
            orig_cycle(self, t, lateness)
            if not stalled and self.cycle_no >= stall_after:
                stalled.append(1)
                mark("stall-begin")
                time.sleep(stall_s)
                mark("stall-end")

        daemon_mod.Daemon.cycle = cycle

        orig_wait = daemon_mod.Daemon.wait_for_firmware

        def wait_for_firmware(self, *a, **kw):
            if not th.is_alive() and not stop.is_set():  # the daemon now waits: power the firmware on
                mark("daemon-waiting")
                th.start()
            ok = orig_wait(self, *a, **kw)
            mark(f"handshake-{'ok' if ok else 'failed'}")
            return ok

        daemon_mod.Daemon.wait_for_firmware = wait_for_firmware

        # --- the firmware, late, in a thread on the same virtual channel ---
        stop = threading.Event()

        def firmware():
            time.sleep(fw_delay)
            bus = can.Bus(interface="virtual", channel=channel)
            sim = can.Bus(interface="virtual", channel=channel + "-sim")
            fw = Firmware(load_profile(profile), 1, bus, sim, rate_hz=rate_hz)
            mark("firmware-started")
            try:
                fw.run_realtime(stop)
            finally:
                bus.shutdown()
                sim.shutdown()

        th = threading.Thread(target=firmware, name="firmware", daemon=True)
        code = 1
        try:
            app(["run", "--config", cfg_path], prog_name="anklebot-hil")
        except SystemExit as exc:  # typer exits with run_service's code
            code = exc.code if isinstance(exc.code, int) else 1
        stop.set()
        if th.is_alive():
            th.join(5)
        mark(f"exit-{code}")
        return code


    if __name__ == "__main__":  # the MCAP logger is a spawned process: guard the main module
        a = sys.argv[1:]
        sys.exit(main(a[0], a[1], float(a[2]), int(a[3]), float(a[4]), a[5], float(a[6])))
    '''
)


@pytest.fixture
def service_run(tmp_path: Path):
    """Start the harness; yields (process, fake systemd, log dir, stderr path)."""
    fake = FakeSystemd()
    channel = f"svc-test-{os.getpid()}"
    log_dir = tmp_path / "logs"
    cfg = tmp_path / "daemon.toml"
    cfg.write_text(
        textwrap.dedent(
            f"""
            device_id = "svctest"
            profile = "{PROFILE}"
            [bus]
            interface = "virtual"
            channel = "{channel}"
            [sim_bus]
            enabled = true
            interface = "virtual"
            channel = "{channel}-sim"
            [loop]
            rate_hz = {RATE_HZ}
            clock = "realtime"
            realtime_scheduling = false
            [experiment]
            number = 1
            user = 1
            autostart = true
            [zenoh]
            enabled = false
            [log]
            enabled = true
            dir = "{log_dir}"
            """
        )
    )
    harness = tmp_path / "harness.py"
    harness.write_text(HARNESS)
    env = {k: v for k, v in os.environ.items() if k not in ("WATCHDOG_PID", "JOURNAL_STREAM")}
    env.update(NOTIFY_SOCKET=fake.address, WATCHDOG_USEC=str(WATCHDOG_USEC), PYTHONUNBUFFERED="1")
    err = tmp_path / "harness.err"
    args = [str(cfg), channel, str(FW_DELAY_S), str(STALL_AFTER), str(STALL_S), str(PROFILE), str(RATE_HZ)]
    with open(err, "wb") as fh:
        proc = subprocess.Popen(
            [sys.executable, str(harness), *args], cwd=tmp_path, env=env, stdout=fh, stderr=subprocess.STDOUT
        )
    try:
        yield proc, fake, log_dir, err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        fake.close()


def _pings(fake: FakeSystemd, t0: float, t1: float) -> list[float]:
    return [t for t, m in fake.messages if "WATCHDOG=1" in m.split("\n") and t0 <= t <= t1]


def test_service_notify_watchdog_stall_and_sigterm(service_run) -> None:
    proc, fake, log_dir, err = service_run

    def log_tail() -> str:
        return err.read_text()[-3000:]

    try:
        # --- READY=1 only after the firmware handshake ---
        t_ready = fake.wait_for("READY=1", timeout=60)
        order = ("EXTEND_TIMEOUT_USEC=120000000", "X-HARNESS=daemon-waiting", "X-HARNESS=firmware-started")
        order += ("X-HARNESS=handshake-ok", "READY=1")
        idx = [fake.index(x) for x in order]
        assert idx == sorted(idx), [m for _, m in fake.messages]  # asked for time, waited, then READY
        i_ready = idx[-1]
        assert t_ready - fake.messages[idx[1]][0] >= FW_DELAY_S  # not READY while the firmware was off
        ready_msg = fake.messages[i_ready][1]
        assert any(line.startswith("STATUS=exp 1 user 1 ") for line in ready_msg.split("\n")), ready_msg
        assert not any("WATCHDOG=1" in m for _, m in fake.messages[:i_ready])

        # --- periodic pings while the loop runs ---
        t_stall = fake.wait_for("X-HARNESS=stall-begin", timeout=30)
        healthy = _pings(fake, t_ready, t_stall)
        # pings go out every 100 ms (WatchdogSec/2) on an idle host; the test asserts the protocol, not
        # the host's scheduling: at least two pings while the loop ran
        # (cadence: tests/app/test_deploy_notify.py)
        assert len(healthy) >= 2, (len(healthy), t_stall - t_ready)
        gaps = [b - a for a, b in zip(healthy, healthy[1:], strict=False)]
        span = t_stall - t_ready
        print(f"watchdog pings while healthy: {len(healthy)} in {span:.2f} s, max gap {max(gaps):.3f} s")
        statuses = [m for _, m in fake.messages if m.startswith("STATUS=")]
        # a loaded host may start the loop late after READY: that is reported too (never silent)
        running = [m for m in statuses if "loop stalled: cycle 0 " not in m]
        assert running and all("loop p99 late" in m for m in running), statuses

        # --- a stalled loop stops the pings ---
        t_resume = fake.wait_for("X-HARNESS=stall-end", timeout=STALL_S + 10)
        assert t_resume - t_stall >= STALL_S - 0.05
        # LoopHealth max_age 0.25 s + one check period: after ~0.35 s no ping may go out (1.0 s here:
        # a ping decided just before the stall may leave late on a loaded host)
        during = _pings(fake, t_stall + 1.0, t_resume)
        assert during == [], f"watchdog pinged during a {STALL_S} s stall: {[t - t_stall for t in during]}"
        unhealthy = [
            m for t, m in fake.messages if t_stall <= t and m.startswith("STATUS=UNHEALTHY: loop stalled")
        ]
        assert unhealthy, [m for _, m in fake.messages]

        # ... and resume once it runs again
        deadline = time.monotonic() + 15.0
        while len(_pings(fake, t_resume, time.monotonic())) < 3 and time.monotonic() < deadline:
            time.sleep(0.1)
        after = _pings(fake, t_resume, time.monotonic())
        assert len(after) >= 3, (after, log_tail())
        assert proc.poll() is None, log_tail()

        # --- SIGTERM: ramp, STOPPING=1, complete MCAP, exit 0 ---
        n_before = len(fake.messages)
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(30)
    except BaseException:
        print(log_tail())
        raise
    assert code == 0, log_tail()
    late = [m for _, m in fake.messages[n_before:]]
    stopping = [m for m in late if "STOPPING=1" in m.split("\n")]
    assert stopping and "STATUS=ramping torque to zero" in stopping[0], late
    assert "X-HARNESS=exit-0" in late
    assert "stopping (SIGTERM)" in err.read_text()
    files = sorted(log_dir.rglob("*.mcap"))
    assert len(files) == 1, files
    info = read_session_info(files[0])
    assert info.complete, info.error
    assert info.error is None
    assert sum(len(v) for v in info.topics.values()) > 0
