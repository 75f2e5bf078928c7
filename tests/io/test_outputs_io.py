"""The I/O process end to end: status and commands over Zenoh reach the loop in another process."""

import threading
import time

import orjson
import zenoh

from anklebot_hil.app.session import virtual_buses
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.profile import load_profile
from anklebot_hil.io.outputs import Outputs
from anklebot_hil.io.streaming.keys import Keys
from anklebot_hil.io.streaming.session import client_config, free_loopback_port, write_loopback_config
from anklebot_hil.loop.daemon import Daemon
from firmware_sim.firmware import Firmware


def _get(session: zenoh.Session, key: str, payload: bytes | None = None) -> dict:
    for r in session.get(key, payload=payload, timeout=5.0):
        if r.ok is not None:
            return orjson.loads(r.ok.payload.to_bytes())
    raise AssertionError(f"no reply on {key}")


def test_status_and_commands_cross_the_process_boundary(tmp_path):
    port = free_loopback_port()
    cfg = write_loopback_config(tmp_path / "z.json5", port)
    prof = load_profile()
    out = Outputs(
        device_id="iotest",
        zenoh=True,
        zenoh_config=cfg,
        log_dir=tmp_path / "log",
        metadata={"friction_feedforward": "true", "gravity_feedforward": "true"},
    )
    d_bus, f_bus, _, _, _ = virtual_buses()
    fw = Firmware(prof, 1, f_bus)
    daemon = Daemon(
        prof, d_bus, duration_s=60.0, sim_link=fw, ring=out.ring, can_log=out.can, inbox=out.inbox
    )
    out.attach(daemon)
    stop = threading.Event()

    def loop() -> None:  # lockstep, paced a little so the test sees a live daemon
        k = 0
        while not stop.is_set():
            fw.tick()
            daemon.cycle(k * daemon.ts)
            k += 1
            if k % 200 == 0:
                time.sleep(0.01)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    keys = Keys("iotest")
    cli = zenoh.open(client_config(f"tcp/127.0.0.1:{port}"))
    try:
        time.sleep(1.0)  # a status snapshot every 0.5 s
        st = _get(cli, keys.status)
        assert st["experiment"] == 1 and st["user"] == 1 and st["rate_hz"] == 2000.0
        assert st["cycles"] > 0 and "loop_timing" in st
        ok = _get(cli, keys.cmd("set_mode"), orjson.dumps({"mode": "resistive"}))
        assert ok["ok"] is True, ok
        assert daemon.mode_override == Mode.RESISTIVE
        bad = _get(cli, keys.cmd("set_mode"), orjson.dumps({"mode": "sleepy"}))
        assert bad["ok"] is False and "mode" in bad["error"]
        assert daemon.mode_override == Mode.RESISTIVE  # a rejected command changes nothing
        unknown = _get(cli, keys.cmd("self_destruct"), b"{}")
        assert unknown["ok"] is False and "unknown" in unknown["error"]
        refused = _get(cli, keys.cmd("stop_experiment"), b"{}")
        assert refused["ok"] is True and not daemon.running
        again = _get(cli, keys.cmd("stop_experiment"), b"{}")
        assert again["ok"] is False and "no experiment running" in again["error"]
    finally:
        cli.close()
        stop.set()
        th.join(2)
        res = out.close()
        daemon.close()
        d_bus.shutdown()
        f_bus.shutdown()
    assert res["zenoh"]["rows"] > 0 and res["mcap"].endswith(".mcap")
    from anklebot_hil.io.mcap_recover import read_session

    ops = read_session(res["mcap"]).get("/operator", [])
    verbs = [m["verb"] for m in ops]
    assert (
        verbs.count("set_mode") == 1 and verbs.count("stop_experiment") == 2
    )  # applied or refused by the loop
