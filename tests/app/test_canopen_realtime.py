"""The realtime demo on the CANopen profile (issue #37, "everything runs on it"): the emulated CiA 402
drive and force sensor in a thread beside the loop on python-can's virtual bus, started on the wall
clock (NMT, SDO, NMT start), ticking on the daemon's SYNC. Wall-clock runs: what is asserted is what
a loaded host cannot change (start-up completes, one emulator tick and one RPDO per daemon SYNC), not
timing or the absence of flags (a stalled loop latches stops, as with the dbc emulator)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import orjson

from anklebot_hil.app.session import run_emulated
from anklebot_hil.device.profile import load_profile

ROOT = Path(__file__).resolve().parents[2]
CANOPEN = ROOT / "device_profiles" / "anklebot_canopen.toml"
CLI = str(Path(sys.executable).with_name("anklebot-hil"))


def test_realtime_session_starts_the_nodes_and_ticks_them_on_every_sync() -> None:
    res = run_emulated(load_profile(CANOPEN), duration_s=1.0, realtime=True)
    fw = res.summary["firmware"]
    assert res.summary["cycles"] == 2000
    assert fw["nmt"] == {"drive": 5, "force": 5}  # both OPERATIONAL: the wall-clock start-up completed
    assert fw["counters"]["drive_nmt_reset_comm"] == 1 and fw["counters"]["force_autozero"] == 1
    assert fw["syncs"] >= 2000 and fw["counters"]["drive_rx_rpdo"] >= 2000  # one per daemon cycle


def test_cli_demo_realtime_runs_on_the_canopen_profile(tmp_path: Path) -> None:
    cmd = [CLI, "demo", "--realtime", "--profile", str(CANOPEN), "--duration", "1", "--no-log", "--json"]
    res = subprocess.run([*cmd, "-o", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert "Traceback" not in res.stderr and "lockstep only" not in res.stderr, res.stderr
    summary = orjson.loads(res.stdout)
    assert summary["cycles"] == 2000 and summary["clock"] == "realtime", summary["clock"]
    assert summary["firmware"]["nmt"] == {"drive": 5, "force": 5}
