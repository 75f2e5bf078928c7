"""``anklebot-hil run`` (run_service) against a CANopen drive whose TPDO mapping differs from the EDS: the
service refuses in one logged line naming node, object, expected and found, exit 2, no traceback (the
broken CANopen daemon of .ci/vcan_negative.sh). The emulator runs in its own thread on python-can's
``virtual`` bus; a generous timeout, nothing timed tightly."""

from __future__ import annotations

import logging
import signal
import threading
import uuid

import can

from anklebot_hil.app.config import DaemonConfig
from anklebot_hil.app.service import EXIT_CONFIG, run_service
from anklebot_hil.device.profile import load_profile
from firmware_sim.canopen_devices import CanopenEmulator

CANOPEN = "device_profiles/anklebot_canopen.toml"


def test_run_refuses_a_drive_mapping_that_differs_in_one_line(caplog) -> None:
    prof = load_profile(CANOPEN)
    ch = f"co-svc-{uuid.uuid4().hex[:8]}"
    f_bus = can.Bus(interface="virtual", channel=ch)
    emu = CanopenEmulator(prof, prof.can.canopen, 1, f_bus, seed=0, rate_hz=100.0)
    # the drive's TPDO1 maps velocity actual 0x606C where the EDS has torque actual 0x6077
    emu.drive.od[0x1A00][3].default = 0x606C0020
    cfg = DaemonConfig.model_validate(
        {
            "device_id": "refusal",
            "profile": CANOPEN,
            "bus": {"interface": "virtual", "channel": ch},
            "sim_bus": {"enabled": False},
            "loop": {"rate_hz": 100.0, "realtime_scheduling": False, "lock_memory": False},
            "zenoh": {"enabled": False},
            "log": {"enabled": False},
        }
    )
    stop = threading.Event()
    th = threading.Thread(target=emu.run, args=(stop,), kwargs={"sync_wait_s": 0.05, "idle_hz": 200.0})
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    th.start()
    try:
        with caplog.at_level(logging.INFO):
            code = run_service(cfg, prof, duration_s=1.0)
    finally:
        stop.set()
        th.join(10.0)
        f_bus.shutdown()
        for s, h in handlers.items():
            signal.signal(s, h)
        for h in logging.getLogger().handlers[:]:  # run_service's stderr handler
            if isinstance(h, logging.StreamHandler) and not type(h).__name__.startswith("LogCapture"):
                logging.getLogger().removeHandler(h)
    assert code == EXIT_CONFIG
    errors = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert errors == [
        "refusing to start: canopen start-up: node 1 PDO mapping 0x1A00 sub 3: expected 0x60770010 "
        "(EDS/profile), found 0x606C0020"
    ]
    assert not any(r.exc_info for r in caplog.records)
    assert emu.drive.nmt != 5  # never started: nothing moved
