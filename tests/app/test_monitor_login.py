"""``anklebot-hil monitor`` logs in to the default (authenticated) daemon and says why when it cannot.

A real daemon session (tests/io/test_security_zenoh.py's :class:`SecureDaemon`: the shipped usrpwd + access
control config on a free loopback port, credentials created on its first start) and the monitor CLI in
its own process. Wall-clock waits are generous timeouts for something that comes, never bounds.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import orjson
import pytest
from helpers.faultlib import DEVICE
from helpers.zenoh_rig import SecureDaemon

from anklebot_hil.io.streaming.session import free_loopback_port

CLI = str(Path(sys.executable).with_name("anklebot-hil"))


def monitor(creds: Path, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [CLI, "monitor", "--device-id", DEVICE, "--plain", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=os.environ | {"ANKLEBOT_HIL_CREDENTIALS_DIR": str(creds)},
    )


@contextlib.contextmanager
def streaming(d: SecureDaemon) -> Iterator[None]:
    """Step the lockstep loop in a thread and hand its records to the I/O process's ring (the Zenoh
    publisher's source), as the daemon's loop does in the service."""
    stop = threading.Event()
    src = d.rig.ring.reader()
    src.read()  # from now on

    def run() -> None:
        while not stop.is_set():
            d.rig.step(10)
            for row in src.read():
                d.io.ring.slot()[:] = row
                d.io.ring.commit()
            time.sleep(0.005)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join(10)


def first_state_line(proc: subprocess.Popen, timeout_s: float = 120.0) -> str:
    """The first plain line with the daemon alive and a finite θ (the monitor prints one per second)."""
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    seen = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline().decode()
        if not line:
            break
        seen.append(line)
        if "alive=True" in line and "cycle=None" not in line and "theta=nan" not in line:
            return line
    proc.kill()
    _, err = proc.communicate(timeout=10)
    pytest.fail(f"no state line; stdout {seen[-5:]}, stderr {err.decode()[-2000:]}")


@pytest.mark.parametrize("role_args", [(), ("--operator",)], ids=["observer-default", "operator"])
def test_monitor_logs_in_and_prints_state(tmp_path: Path, role_args: tuple[str, ...]) -> None:
    d = SecureDaemon(tmp_path)
    try:
        with streaming(d):
            proc = monitor(d.creds, "--connect", d.endpoint, *role_args)
            try:
                line = first_state_line(proc)
            finally:
                proc.send_signal(signal.SIGINT)
                _, err = proc.communicate(timeout=60)
    finally:
        d.close()
    assert proc.returncode == 0, err.decode()[-2000:]
    fields = dict(kv.split("=", 1) for kv in line.split() if "=" in kv)
    assert int(fields["cycle"]) > 2000  # the rig ran 2000 cycles before the monitor started
    assert abs(float(fields["theta"])) < 1.0 and abs(float(fields["ref"])) < 1.0  # real angles (rad)
    assert fields["state"] != "0msg/s"  # state batches arriving
    assert "cannot log in" not in err.decode() and "no daemon" not in err.decode()


def test_wrong_password_says_cannot_log_in(tmp_path: Path) -> None:
    d = SecureDaemon(tmp_path)
    bad = tmp_path / "bad-creds"
    shutil.copytree(d.creds, bad)
    obs = bad / "observer.json"
    obs.write_bytes(orjson.dumps({"user": "observer", "password": "not-the-password"}))
    obs.chmod(0o640)
    try:
        proc = monitor(bad, "--connect", d.endpoint, "--duration", "60")
        out, err = proc.communicate(timeout=120)
    finally:
        d.close()
    msg = err.decode()
    assert proc.returncode == 1, (out, msg)
    assert f"cannot log in at {d.endpoint}" in msg and "as observer" in msg, msg
    assert "no daemon" not in msg + out.decode()
    assert "Traceback" not in msg and len(msg.strip().splitlines()) == 1, msg


def test_nothing_listening_says_no_daemon(tmp_path: Path) -> None:
    from anklebot_hil.io.security.credentials import init_credentials

    creds = init_credentials(tmp_path / "creds")
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    proc = monitor(creds, "--connect", endpoint, "--duration", "1")
    out, err = proc.communicate(timeout=120)
    msg = err.decode()
    assert proc.returncode == 1, (out, msg)
    assert f"no daemon at {endpoint}" in msg and "cannot log in" not in msg, msg
    assert "Traceback" not in msg
