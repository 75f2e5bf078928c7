"""``anklebot-hil run`` (run_service) on the CANopen profile, the emulated devices in their own thread on
python-can's ``virtual`` bus (as .ci/vcan_check.sh runs them on vcan0): paced by the ``firmware`` clock on
the force sensor's TPDO; and a drive whose TPDO mapping differs from the EDS refused in one logged line
(the broken CANopen daemon of .ci/vcan_negative.sh). Generous timeouts, nothing timed tightly."""

from __future__ import annotations

import contextlib
import io
import json
import logging
import signal
import threading
import uuid
from collections.abc import Iterator

import can

from anklebot_hil.app.config import DaemonConfig
from anklebot_hil.app.service import EXIT_CONFIG, run_service
from anklebot_hil.device.profile import load_profile
from firmware_sim.canopen_devices import CanopenEmulator

CANOPEN = "device_profiles/anklebot_canopen.toml"


def _config(channel: str, **loop: object) -> DaemonConfig:
    return DaemonConfig.model_validate(
        {
            "device_id": "canopen-service",
            "profile": CANOPEN,
            "bus": {"interface": "virtual", "channel": channel},
            "sim_bus": {"enabled": False},
            "loop": {"rate_hz": 100.0, "realtime_scheduling": False, "lock_memory": False, **loop},
            "experiment": {"number": 1, "user": 1, "autostart": True},
            "zenoh": {"enabled": False},
            "log": {"enabled": False},
        }
    )


@contextlib.contextmanager
def _devices(emu: CanopenEmulator, f_bus: can.BusABC) -> Iterator[None]:
    """The emulator's own thread (one tick per SYNC, never free-running); the service's signal and log
    handlers undone afterwards."""
    stop = threading.Event()
    th = threading.Thread(target=emu.run, args=(stop,), kwargs={"sync_wait_s": 600.0})
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join(10.0)
        f_bus.shutdown()
        for s, h in handlers.items():
            signal.signal(s, h)
        for h in logging.getLogger().handlers[:]:  # run_service's stderr handler
            if isinstance(h, logging.StreamHandler) and not type(h).__name__.startswith("LogCapture"):
                logging.getLogger().removeHandler(h)


def test_run_on_the_firmware_clock_is_paced_by_the_force_sensor_tpdo() -> None:
    prof = load_profile(CANOPEN)
    ch = f"co-svc-{uuid.uuid4().hex[:8]}"
    f_bus = can.Bus(interface="virtual", channel=ch)
    emu = CanopenEmulator(prof, prof.can.canopen, 1, f_bus, seed=0, rate_hz=100.0)
    out = io.StringIO()
    with _devices(emu, f_bus), contextlib.redirect_stdout(out):
        code = run_service(
            _config(ch, clock="firmware", sync_timeout_ms=2000.0), prof, duration_s=2.0, as_json=True
        )
    s = json.loads(out.getvalue()[out.getvalue().find("{") :])
    assert code == 0
    # every cycle started on a TPDO the daemon's own SYNC brought: none waited out its timeout
    assert s["timing"]["sync_timeouts"] == 0
    assert s["safety"]["latched_now"] == []
    f = s["frames"]
    assert f["dropped"] == 0 and f["malformed"] == 0 and f["unknown_id"] == 0
    assert emu.drive.counters["rx_rpdo"] >= 200  # 2 s at 100 Hz


def test_run_refuses_a_drive_mapping_that_differs_in_one_line(caplog) -> None:
    prof = load_profile(CANOPEN)
    ch = f"co-svc-{uuid.uuid4().hex[:8]}"
    f_bus = can.Bus(interface="virtual", channel=ch)
    emu = CanopenEmulator(prof, prof.can.canopen, 1, f_bus, seed=0, rate_hz=100.0)
    # the drive's TPDO1 maps velocity actual 0x606C where the EDS has torque actual 0x6077
    emu.drive.od[0x1A00][3].default = 0x606C0020
    with _devices(emu, f_bus), caplog.at_level(logging.INFO):
        code = run_service(_config(ch), prof, duration_s=1.0)
    assert code == EXIT_CONFIG
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert errors == [
        "refusing to start: canopen start-up: node 1 PDO mapping 0x1A00 sub 3: expected 0x60770010 "
        "(EDS/profile), found 0x606C0020"
    ]
    assert not any(r.exc_info for r in caplog.records)
    assert emu.drive.nmt != 5  # never started: nothing moved
