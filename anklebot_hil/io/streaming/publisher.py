"""The Zenoh publisher: a thread that drains its own :class:`RingReader` and publishes batches.

Off the hot path entirely: the loop only commits ring rows. Every ``batch_period_s`` (wall clock)
the thread copies the new rows and publishes, under ``anklebot/<device_id>/``:

- ``state`` and ``estimates``: column batches (JSON, orjson), at most ``max_batch_rows`` rows, always
  contiguous in cycle numbers (``cycle of row i = seq_first + i``); per key ``batch_seq`` += 1.
  A subscriber has lost nothing iff ``seq_first == previous seq_first + previous count`` and
  ``batch_seq == previous + 1``. Rows the publisher itself lost (ring overrun) are counted in
  ``dropped_total`` and show up as a cycle gap.
- ``safety``: on every change of (flags, severity) seen in the rows, and at ``1 / safety_period_s``.
- ``status`` (queryable), ``cmd/<verb>`` (queryable, via :class:`CommandInbox`), ``alive`` (liveliness).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import zenoh

from anklebot_hil.core.record import COL, RecordRing
from anklebot_hil.io.ports import CommandSink
from anklebot_hil.io.streaming.fields import (
    columns_json,
    estimates_batch_fields,
    flag_names_of,
    severity_name,
    state_batch_fields,
)
from anklebot_hil.io.streaming.keys import Keys
from anklebot_hil.io.streaming.queryables import QueryServer, command_handler, status_handler
from anklebot_hil.io.streaming.session import as_config

log = logging.getLogger(__name__)

_C_CYCLE, _C_T, _C_FLAGS, _C_SEV = COL["cycle"], COL["t_s"], COL["flags"], COL["severity"]


def latched_from_status(status: Mapping[str, Any]) -> bool | None:
    """``status["latched"]`` or ``status["safety"]["latched"]`` if the daemon reports it, else None."""
    if "latched" in status:
        return bool(status["latched"])
    safety = status.get("safety")
    if isinstance(safety, Mapping) and "latched" in safety:
        return bool(safety["latched"])
    return None


class Publisher:
    """Zenoh publisher thread for one device.

    Args:
        ring: the loop's ring (a private :class:`RingReader` is taken at construction).
        device_id: key chunk under ``anklebot/``.
        config: JSON5 config file path, a ``zenoh.Config``, or None for config/zenoh-default.json5.
        session: an open session to use instead (not closed by :meth:`close`).
        status: the daemon's thread-safe ``status() -> dict`` (served on ``status``).
        inbox: where ``cmd/<verb>`` queries go (no command queryable when None).
        flag_names: safety bit value -> name (``{1: "soft_limit", 2: ...}``); unnamed bits -> ``bit<k>``.
        latched: ``() -> bool | None``; default: taken from ``status()`` when it reports it.
    """

    def __init__(
        self,
        ring: RecordRing,
        device_id: str,
        *,
        config: str | Path | zenoh.Config | None = None,
        session: zenoh.Session | None = None,
        status: Callable[[], dict] | None = None,
        inbox: CommandSink | None = None,
        batch_period_s: float = 0.010,
        max_batch_rows: int = 400,
        safety_period_s: float = 0.1,
        max_safety_changes_per_drain: int = 64,
        flag_names: Mapping[int, str] | None = None,
        latched: Callable[[], bool | None] | None = None,
    ) -> None:
        if batch_period_s <= 0 or max_batch_rows < 1 or safety_period_s <= 0:
            raise ValueError("batch_period_s, safety_period_s must be > 0 and max_batch_rows >= 1")
        self.keys = Keys(device_id)
        self.reader = ring.reader()
        self._config = config
        self._session = session
        self._own_session = session is None
        self.status_fn = status
        self.inbox = inbox
        self.batch_period_s = batch_period_s
        self.max_batch_rows = max_batch_rows
        self.safety_period_s = safety_period_s
        self.max_safety_changes = max(2, max_safety_changes_per_drain)
        self.flag_names = dict(flag_names) if flag_names else None
        if latched is None and status is not None:
            self._latched: Callable[[], bool | None] = lambda: latched_from_status(status())
        else:
            self._latched = latched or (lambda: None)
        self._stop = threading.Event()
        self._state_fields = state_batch_fields()  # the record layout now (the catalog in force)
        self._est_fields = estimates_batch_fields()
        self._thread: threading.Thread | None = None
        self._servers: list[QueryServer] = []
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._token: zenoh.LivelinessToken | None = None
        # counters (written by the publisher thread only)
        self.rows = 0
        self.batches = {"state": 0, "estimates": 0}
        self.safety_messages = 0
        self.safety_suppressed = 0
        self.put_errors = 0
        self.publish_cpu_s = 0.0
        self.last_cycle: int | None = None
        self._last_safety: tuple[int, float, int, int] | None = None  # cycle, t, flags, severity
        self._last_safety_pub = 0.0
        self._t_start = time.monotonic()

    # -- lifecycle ---------------------------------------------------------------------------------
    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("publisher not started")
        return self._session

    def start(self) -> Publisher:
        if self._thread is not None:
            return self
        if self._session is None:
            self._session = zenoh.open(as_config(self._config))
        s = self._session
        k = self.keys
        enc = zenoh.Encoding.APPLICATION_JSON
        self._pubs = {
            "state": s.declare_publisher(k.state, encoding=enc),
            "estimates": s.declare_publisher(k.estimates, encoding=enc),
            "safety": s.declare_publisher(k.safety, encoding=enc),
        }
        self._servers.append(
            QueryServer(s, k.status, status_handler(k, self.status_fn, self.stats), "zenoh-status")
        )
        if self.inbox is not None:
            self._servers.append(QueryServer(s, k.cmd_any, command_handler(k, self.inbox), "zenoh-cmd"))
        self._token = s.liveliness().declare_token(k.alive)
        self._t_start = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="zenoh-publisher", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout_s: float = 2.0) -> None:
        """Publish what is left, undeclare everything, close the session if we opened it."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        for srv in self._servers:
            srv.close()
        self._servers.clear()
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for pub in self._pubs.values():
            pub.undeclare()
        self._pubs.clear()
        if self._own_session and self._session is not None:
            try:
                self._session.close()
            except zenoh.ZError as exc:  # e.g. close timeout with a stuck peer: not fatal at shutdown
                log.warning("zenoh session close: %s", exc)
            self._session = None

    def __enter__(self) -> Publisher:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stats(self) -> dict:
        """Counters (thread-safe enough: ints written by one thread)."""
        return {
            "uptime_s": time.monotonic() - self._t_start,
            "rows": self.rows,
            "dropped": self.reader.dropped,
            "batches": dict(self.batches),
            "safety_messages": self.safety_messages,
            "safety_suppressed": self.safety_suppressed,
            "put_errors": self.put_errors,
            "publish_cpu_s": self.publish_cpu_s,
            "last_cycle": self.last_cycle,
            "commands": dict(self.inbox.counters) if self.inbox is not None else None,
        }

    # -- publisher thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += self.batch_period_s
            try:
                self.drain()
            except Exception:  # never die silently; keep publishing
                log.exception("publisher drain failed")
            delay = next_t - time.monotonic()
            if delay < 0:
                next_t = time.monotonic()
            else:
                self._stop.wait(delay)
        self.drain()

    def drain(self) -> int:
        """Read new rows and publish them (publisher thread; public for tests). Returns rows read."""
        t0 = time.perf_counter()
        rows = self.reader.read()
        n = len(rows)
        if n:
            self.rows += n
            for c in (_C_CYCLE, _C_T):  # torn / uninitialised rows must never crash the thread
                if not np.isfinite(rows[:, c]).all():
                    rows[:, c] = np.nan_to_num(rows[:, c], nan=0.0, posinf=0.0, neginf=0.0)
            cycles = rows[:, _C_CYCLE]
            self.last_cycle = int(cycles[-1])
            breaks = np.flatnonzero(np.diff(cycles) != 1.0) + 1
            for seg in np.split(rows, breaks) if len(breaks) else (rows,):
                for i in range(0, len(seg), self.max_batch_rows):
                    piece = seg[i : i + self.max_batch_rows]
                    self._put_batch("state", piece, self._state_fields)
                    self._put_batch("estimates", piece, self._est_fields)
                    time.sleep(0)  # let the loop thread take the GIL between batches
            self._safety_changes(rows)
        if self._last_safety is not None and time.monotonic() - self._last_safety_pub >= self.safety_period_s:
            self._put_safety(*self._last_safety, reason="periodic")
        self.publish_cpu_s += time.perf_counter() - t0
        return n

    def _put(self, key: str, payload: bytes) -> None:
        try:
            self._pubs[key].put(payload)
        except zenoh.ZError:
            self.put_errors += 1

    def _put_batch(self, key: str, piece: np.ndarray, fields: tuple[str, ...]) -> None:
        msg: dict[str, Any] = {
            "device_id": self.keys.device_id,
            "batch_seq": self.batches[key],
            "seq_first": int(piece[0, _C_CYCLE]),
            "count": len(piece),
            "dropped_total": self.reader.dropped,
        }
        msg.update(zip(fields, columns_json(piece, fields), strict=True))
        self._put(key, orjson.dumps(msg))
        self.batches[key] += 1

    def _safety_changes(self, rows: np.ndarray) -> None:
        flags = np.nan_to_num(rows[:, _C_FLAGS]).astype(np.int64)
        sev = np.nan_to_num(rows[:, _C_SEV]).astype(np.int64)
        changed = np.empty(len(rows), dtype=bool)
        last = self._last_safety
        changed[0] = last is None or flags[0] != last[2] or sev[0] != last[3]
        changed[1:] = (flags[1:] != flags[:-1]) | (sev[1:] != sev[:-1])
        idx = np.flatnonzero(changed)
        if len(idx) > self.max_safety_changes:  # chattering flags: keep the first ones and the last
            self.safety_suppressed += len(idx) - self.max_safety_changes
            idx = np.concatenate((idx[: self.max_safety_changes - 1], idx[-1:]))
        for i in idx:
            self._put_safety(
                int(rows[i, _C_CYCLE]), float(rows[i, _C_T]), int(flags[i]), int(sev[i]), "change"
            )
        self._last_safety = (int(rows[-1, _C_CYCLE]), float(rows[-1, _C_T]), int(flags[-1]), int(sev[-1]))

    def _put_safety(self, cycle: int, t_s: float, flags: int, sev: int, reason: str) -> None:
        self._put("safety", orjson.dumps(self.safety_message(cycle, t_s, flags, sev, reason)))
        self.safety_messages += 1
        self._last_safety_pub = time.monotonic()

    def safety_message(self, cycle: int, t_s: float, flags: int, sev: int, reason: str) -> dict:
        try:
            latched = self._latched()
        except Exception:
            latched = None
        return {
            "device_id": self.keys.device_id,
            "seq": self.safety_messages,
            "reason": reason,
            "cycle": cycle,
            "t_s": t_s,
            "flags": flags,
            "active": flag_names_of(flags, self.flag_names),
            "severity": sev,
            "severity_name": severity_name(sev),
            "latched": latched,
        }
