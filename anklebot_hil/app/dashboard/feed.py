"""The dashboard's Zenoh side: subscribers, the ``alive`` token, a ``status`` poller, ``cmd/<verb>``.

Zenoh callbacks only append raw payloads to a deque (they never decode or block Zenoh's threads);
the web server drains it on its own tick. The session is a *peer* that listens nowhere and connects
to the daemon's endpoint: peers keep retrying a lost connect endpoint, so the dashboard picks the
daemon up again after a restart. ``--zenoh-config FILE`` replaces that config entirely (e.g. one
carrying operator credentials); ``--connect`` then overrides its connect endpoints only if given.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import orjson
import zenoh

from anklebot_hil.io.security.credentials import OBSERVER_USER, load_credential
from anklebot_hil.io.streaming.keys import Keys
from anklebot_hil.io.streaming.session import load_config

#: Verbs the page may send (the daemon validates the payloads and answers ok/error itself).
VERBS = ("start_experiment", "stop_experiment", "set_mode", "reset_faults", "enable_motor", "disable_motor")


def dashboard_config(
    connect: str | None, config_file: Path | None = None, role: str | None = OBSERVER_USER
) -> zenoh.Config:
    """Peer, listens nowhere, scouting off, connects to ``connect`` (or the file's own settings, used
    as is); ``role``: log in with that role's credential (``anklebot-hil credentials init``), None: none."""
    if config_file is not None:
        return load_config(config_file, connect=[connect] if connect else None)
    cfg: dict[str, Any] = {
        "mode": "peer",
        "listen": {"endpoints": []},
        "connect": {"endpoints": [connect or "tcp/127.0.0.1:7447"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }
    if role is not None:  # the default daemon config admits authenticated sessions only (docs/security.md)
        cfg["transport"] = {"auth": {"usrpwd": load_credential(role)}}
    return zenoh.Config.from_json5(orjson.dumps(cfg).decode())


class ZenohFeed:
    """Subscribes to one daemon; :meth:`drain` hands the queued ``(kind, payload)`` pairs over."""

    def __init__(
        self,
        config: zenoh.Config,
        device_id: str,
        *,
        status_period_s: float = 0.2,
        max_queued: int = 20000,
        on_event: Callable[[], None] | None = None,
    ) -> None:
        self.keys = Keys(device_id)
        self._config = config
        self.status_period_s = status_period_s
        self.queue: deque[tuple[str, bytes]] = deque(maxlen=max_queued)  # bounded: oldest dropped
        self.received = 0
        self.alive = False
        self.alive_changes = 0
        self.status: dict[str, Any] | None = None
        self.status_errors = 0
        self._on_event = on_event or (lambda: None)
        self._stop = threading.Event()
        self._session: zenoh.Session | None = None
        self._subs: list[Any] = []
        self._poller: threading.Thread | None = None

    def start(self) -> ZenohFeed:
        s = self._session = zenoh.open(self._config)
        k = self.keys
        for kind in ("state", "estimates", "safety"):
            self._subs.append(s.declare_subscriber(getattr(k, kind), self._on_sample(kind)))
        self._subs.append(s.liveliness().declare_subscriber(k.alive, self._on_alive, history=True))
        self._poller = threading.Thread(target=self._poll_status, name="dash-status", daemon=True)
        self._poller.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._poller is not None:
            self._poller.join(3.0)
        for sub in self._subs:
            with contextlib.suppress(zenoh.ZError):
                sub.undeclare()
        self._subs.clear()
        if self._session is not None:
            with contextlib.suppress(zenoh.ZError):
                self._session.close()
            self._session = None

    def _on_sample(self, kind: str) -> Callable[[zenoh.Sample], None]:
        def cb(sample: zenoh.Sample) -> None:
            self.queue.append((kind, sample.payload.to_bytes()))
            self.received += 1

        return cb

    def set_listener(self, on_event: Callable[[], None]) -> None:
        """Called (from a Zenoh thread) when the daemon's liveliness changes."""
        self._on_event = on_event

    def _on_alive(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        if alive != self.alive:
            self.alive = alive
            self.alive_changes += 1
            if not alive:
                self.status = None
            self._on_event()

    def drain(self) -> list[tuple[str, bytes]]:
        out = []
        q = self.queue
        while q:
            out.append(q.popleft())
        return out

    def _get(self, key: str, payload: bytes | None, timeout_s: float) -> dict[str, Any]:
        if self._session is None:
            return {"ok": False, "error": "dashboard not connected"}
        try:
            replies = list(self._session.get(key, payload=payload, timeout=timeout_s))
        except zenoh.ZError as exc:
            return {"ok": False, "error": f"zenoh: {exc}"}
        if not replies:
            return {"ok": False, "error": "no reply (daemon offline?)"}
        r = replies[0]
        if r.ok is not None:
            data = r.ok.payload.to_bytes()
        elif r.err is not None:
            data = r.err.payload.to_bytes()
        else:
            return {"ok": False, "error": "empty reply"}
        try:
            out = orjson.loads(data)
        except orjson.JSONDecodeError:
            return {"ok": False, "error": data.decode(errors="replace")[:500]}
        if r.ok is None and isinstance(out, dict):
            out.setdefault("ok", False)
        return out if isinstance(out, dict) else {"ok": False, "error": f"unexpected reply {out!r}"[:500]}

    def _poll_status(self) -> None:
        while not self._stop.wait(self.status_period_s):
            if not self.alive:
                continue
            st = self._get(self.keys.status, None, 1.0)
            if "device_id" in st:
                self.status = st
            else:
                self.status_errors += 1

    def command(self, verb: str, args: dict[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
        """Blocking ``cmd/<verb>`` query (run it in a worker thread); the daemon's reply as a dict."""
        if verb not in VERBS:
            return {"ok": False, "error": f"unknown command {verb!r} (have {', '.join(VERBS)})"}
        if not self.alive:
            return {"ok": False, "error": "daemon offline: command not sent"}
        t0 = time.monotonic()
        out = self._get(self.keys.cmd(verb), orjson.dumps(args), timeout_s)
        out.setdefault("round_trip_s", round(time.monotonic() - t0, 4))
        return out
