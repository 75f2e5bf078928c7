"""Acceptance (short): a realtime demo streams every cycle to a separate subscriber while the monitor runs.

The full 60 s run is done by hand (docs/results.md, "Acceptance runs"); this is the same setup for ~5 s:
``anklebot-hil demo --realtime --zenoh`` on a free loopback port, ``examples/subscriber.py --validate``
and ``anklebot-hil monitor --plain`` in their own processes. The subscriber must see every cycle:
contiguous sequence numbers, no lost batch, rows == the demo's cycles, every message schema-valid.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from anklebot_hil.io.mcap_recover import read_session_info
from anklebot_hil.io.streaming.session import free_loopback_port, write_loopback_config

ROOT = Path(__file__).resolve().parents[2]
CLI = str(Path(sys.executable).with_name("anklebot-hil"))
SUBSCRIBER = ROOT / "examples" / "subscriber.py"
DEVICE = "anklebot01"
DURATION_S = 5.0


def wait_file(path: Path, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
        assert time.monotonic() < deadline, f"{path} not written"
        time.sleep(0.02)


def test_realtime_demo_subscriber_gets_every_cycle(tmp_path: Path) -> None:
    port = free_loopback_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = write_loopback_config(tmp_path / "zenoh.json5", port)
    ready = tmp_path / "sub.ready"
    procs: list[subprocess.Popen] = []
    try:
        sub = subprocess.Popen(
            [sys.executable, str(SUBSCRIBER), endpoint, "--device-id", DEVICE, "--validate"]
            + ["--ready-file", str(ready), "--connect-timeout", "90"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        procs.append(sub)
        mon = subprocess.Popen(
            [CLI, "monitor", "--connect", endpoint, "--device-id", DEVICE, "--plain", "--duration", "120"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=os.environ | {"PYTHONFAULTHANDLER": "1"},  # SIGABRT dumps its stacks (below)
            # as a background job of a script: SIGINT inherited ignored; the monitor must still stop
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
        )
        procs.append(mon)
        demo = subprocess.Popen(
            [CLI, "demo", "--realtime", "--zenoh", "--zenoh-config", str(cfg)]
            + ["--duration", str(DURATION_S), "-o", str(tmp_path / "out"), "--json"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        procs.append(demo)
        demo_out, demo_err = demo.communicate(timeout=180)
        assert demo.returncode == 0, demo_err.decode()[-3000:]
        assert ready.exists()
        sub_out, sub_err = sub.communicate(timeout=60)  # exits once the demo's alive token is gone
        mon.send_signal(signal.SIGINT)
        try:
            mon_out, _ = mon.communicate(timeout=60)
        except subprocess.TimeoutExpired:  # say where it hangs
            mon.send_signal(signal.SIGABRT)
            _, mon_err = mon.communicate(timeout=10)
            pytest.fail(f"monitor alive 60 s after SIGINT; its stacks:\n{mon_err.decode()[-5000:]}")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                with contextlib.suppress(Exception):
                    p.communicate(timeout=10)
    summary = json.loads(demo_out)
    cycles = summary["cycles"]
    res = json.loads(sub_out)
    print(f"demo cycles {cycles}, subscriber {json.dumps(res['keys']['state'])}")
    assert res["validated"] and res["alive_seen"] and res["alive_gone"]
    for key in ("state", "estimates"):
        k = res["keys"][key]
        assert k["invalid"] == 0 and k["bad_shape"] == 0 and k["undecodable"] == 0, k["first_error"]
        assert k["cycle_gaps"] == 0 and k["lost_batches"] == 0 and k["overlaps"] == 0, k
        assert k["first_cycle"] == 0 and k["last_cycle"] == cycles - 1
        assert k["rows"] == cycles and k["publisher_dropped_total"] == 0
    assert res["ok"], sub_err.decode()
    assert summary["zenoh"]["dropped"] == 0 and summary["zenoh"]["rows"] == cycles
    assert summary["zenoh"]["put_errors"] == 0
    # the monitor ran alongside, saw the daemon alive and counted no lost batch
    lines = [ln for ln in mon_out.decode().splitlines() if ln.startswith(f"[{DEVICE}] alive=")]
    assert any("alive=True" in ln for ln in lines), mon_out.decode()[-2000:]
    assert "lost_batches=0/0" in lines[-1] and "lost_cycles=0/0" in lines[-1], lines[-1]
    # and the session log holds the same cycles
    mcap = next((tmp_path / "out").glob("*.mcap"))
    info = read_session_info(mcap, topics={"/state"})
    assert info.complete
    assert [m["cycle"] for m in info.topics["/state"]] == list(range(cycles))
