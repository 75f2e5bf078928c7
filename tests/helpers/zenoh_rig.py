"""A lockstep daemon whose inbox is fed by a real I/O process over loopback Zenoh (security tests)."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import orjson
from mcap.reader import make_reader

from anklebot_hil.commands.inbox import CommandInbox
from anklebot_hil.io.io_process import IOProcess
from anklebot_hil.io.mcap_log import build_session_metadata
from anklebot_hil.io.streaming.session import free_loopback_port
from helpers.faultlib import DEVICE, PROFILE, Rig

ROOT = Path(__file__).resolve().parents[2]
PEER = Path(__file__).with_name("cmdpeer.py")  # run as a script by the tests
DEFAULT_CFG = ROOT / "config" / "zenoh-default.json5"


class SecureDaemon:
    """Lockstep rig whose inbox is fed by a real I/O process on a free loopback port."""

    def __init__(
        self,
        tmp_path: Path,
        *,
        config_text: str | None = None,
        zen: dict | None = None,
        inbox: CommandInbox | None = None,
    ) -> None:
        self.port = free_loopback_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.creds = tmp_path / "creds"
        cfg = tmp_path / "zenoh.json5"
        text = config_text or DEFAULT_CFG.read_text()
        cfg.write_text(text.replace("tcp/127.0.0.1:7447", self.endpoint))
        self.inbox = inbox or CommandInbox()
        self.rig = Rig(tmp_path / "rig", daemon_kwargs={"inbox": self.inbox})
        self.rig.step(2000)  # running, motor enabled, torque on the wire
        md = build_session_metadata(PROFILE, user=1, experiment=1, device_id=DEVICE)
        self.io = IOProcess(
            log={"dir": tmp_path / "io", "device_id": DEVICE, "metadata": md},
            zenoh={
                "device_id": DEVICE,
                "config": cfg,
                "batch_s": 0.05,
                "credentials_dir": str(self.creds),
                **(zen or {}),
            },
        )
        self.io.start()
        self.io.wait_started()
        self.io.serve(self.inbox, self.rig.daemon.status)
        self.result: dict = {}

    def spec(self, role: str, **kw: object) -> dict:
        return {"connect": self.endpoint, "device": DEVICE, "role": role, "creds": str(self.creds), **kw}

    @contextlib.contextmanager
    def stepping(self, per_step_sleep_s: float = 0.0005) -> Iterator[None]:
        """Step the lockstep loop in a thread (commands need a loop that polls the inbox)."""
        stop = threading.Event()

        def run() -> None:
            while not stop.is_set():
                self.rig.step(1)
                time.sleep(per_step_sleep_s)

        th = threading.Thread(target=run, daemon=True)
        th.start()
        try:
            yield
        finally:
            stop.set()
            th.join(10)

    def close(self) -> list[dict]:
        """Stop everything; the command audit records of the I/O process's MCAP file."""
        self.result = self.io.close()
        self.rig.close()
        with open(self.result["mcap"], "rb") as fh:
            return [
                orjson.loads(m.data)
                for _, ch, m in make_reader(fh).iter_messages()
                if ch.topic == "/command_audit"
            ]
