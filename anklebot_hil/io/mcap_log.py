"""Session logging to MCAP: a thread that drains its own :class:`RingReader` (off the hot loop).

One file per session, ``<logdir>/<device_id>_<YYYYmmddTHHMMSSZ>.mcap`` (UTC at start). Channels
(layout ``"columns"``, the default; :mod:`anklebot_hil.io.mcap_columns`):

- ``/records``: every column of ``RECORD_FIELDS``, a block of up to ``ROWS_PER_SLICE`` cycles per
  message, lossless binary columns (read back with :func:`anklebot_hil.io.mcap_recover.load_records`);
- ``/can/rx``, ``/can/tx``: raw frames queued by the loop (io/ports.py), one binary block per drain;
- ``/preview``: every ``preview_every``-th cycle (default 100: 20 Hz at 2 kHz) as one JSON message
  with a ``jsonschema`` schema (θ, θ_ref, τ_lc, τ_cmd, every estimate, true τ_a, mode, flags): the
  one per-cycle topic Foxglove can decode and plot in a columnar log; the readers use ``/records``;
- ``/safety``: one JSON message per change of (flags, severity, the device's last EMCY), with the EMCY's
  error code and node (``emcy``) while one stands (the record's ``emcy_code``/``emcy_node`` columns);
- ``/operator``: operator commands the loop applied or refused (from :attr:`CommandInbox.audit`);
- ``/command_audit``: every command the daemon's gate saw, with identity and outcome (commands/gate.py;
  not ``/commands``, which is the per-cycle torque command).

Log time = publish time = the cycle's controller time ``t_s`` in ns (simulated time in lockstep).
One metadata record ``session`` (:mod:`anklebot_hil.io.mcap_session`).

Crash safety: chunks are compressed (zstd when ``zstandard`` is installed, else lz4) and the current
chunk is closed and written every ``flush_period_s`` (default 0.5 s wall clock), so a SIGKILL loses
at most about that plus one drain period. :meth:`McapLogger.close` (call it on SIGTERM/SIGINT)
writes the summary and indexes. A killed file is read with :mod:`anklebot_hil.io.mcap_recover`.

Layout ``"json"`` (the format of logs written before the columnar one, kept to write such logs for
tests and ``benchmarks/log_size.py``): one ``json`` message per cycle on ``/state``, ``/estimates``,
``/commands``, ``/timing``, ``/truth`` (cycles with ground truth) and one per CAN frame.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections.abc import Callable, Mapping
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from mcap.writer import Writer

from anklebot_hil.core.record import COL, RecordRing, record_fields
from anklebot_hil.io.atomic import os_error_text
from anklebot_hil.io.mcap_columns import ENCODING, RECORDS_TOPIC, SCHEMA_ENCODING, encode_can, encode_rows
from anklebot_hil.io.mcap_columns import schema_data as columns_schema
from anklebot_hil.io.mcap_session import (
    REQUIRED_METADATA,
    metadata_value,
    pick_compression,
    pkg_version,
    session_filename,
)
from anklebot_hil.io.mcap_session import build_session_metadata as build_session_metadata  # re-exported
from anklebot_hil.io.mcap_session import profile_of_log as profile_of_log  # re-exported
from anklebot_hil.io.mcap_writer_patch import (
    AddMessage,
    PackedChunkIndexes,
    fast_add_message,
    pack_chunk_indexes,
)
from anklebot_hil.io.ports import AuditSource, FrameSource
from anklebot_hil.io.streaming.fields import (
    PREVIEW_TOPIC,
    TRUTH_FIELDS,
    columns_json,
    flag_names_of,
    mcap_row_topics,
    message_builder,
    preview_fields,
    severity_name,
)
from anklebot_hil.io.streaming.schema import build_schemas
from anklebot_hil.loop.param_log import IN_FORCE

ROWS_PER_SLICE = 200  # rows written topic by topic: a torn file's topics differ by < this many cycles
log = logging.getLogger(__name__)

CAN_TOPICS = {"rx": "/can/rx", "tx": "/can/tx"}
_C_CYCLE, _C_T, _C_FLAGS, _C_SEV = COL["cycle"], COL["t_s"], COL["flags"], COL["severity"]
_C_EMCY = [COL["emcy_code"], COL["emcy_node"]]
_TRUTH_IDX = [COL[f] for f in TRUTH_FIELDS]


def _ns(t_s: float) -> int:
    return int(round(t_s * 1e9)) if t_s == t_s and t_s >= 0 else 0


class McapLogger:
    """The logging thread. ``start()`` opens the file; ``close()`` finishes it (summary + index)."""

    def __init__(
        self,
        ring: RecordRing,
        logdir: str | Path,
        device_id: str,
        metadata: Mapping[str, str],
        *,
        can: FrameSource | None = None,
        inbox: AuditSource | None = None,
        compression: str = "auto",
        chunk_size: int | None = None,
        flush_period_s: float = 0.5,
        poll_period_s: float = 0.02,
        flag_names: Mapping[int, str] | None = None,
        fsync: bool = False,
        start_time: datetime | None = None,
        layout: str = "columns",
        preview_every: int = 100,
    ) -> None:
        if layout not in ("columns", "json"):
            raise ValueError(f"layout must be 'columns' or 'json', got {layout!r}")
        if preview_every < 0:
            raise ValueError(f"preview_every must be >= 0 (0: no /preview), got {preview_every}")
        self.layout = layout
        # the JSON layout's /state etc. are per-cycle JSON already: a preview only in the columnar one
        self.preview_every = preview_every if layout == "columns" else 0
        missing = [k for k in REQUIRED_METADATA if k not in metadata]
        if missing:
            raise ValueError(f"session metadata lacks {missing} (use build_session_metadata)")
        if flush_period_s <= 0 or poll_period_s <= 0:
            raise ValueError("flush_period_s and poll_period_s must be > 0")
        self.reader = ring.reader()
        self.device_id = device_id
        self.logdir = Path(logdir)
        self.metadata = {k: metadata_value(v) for k, v in metadata.items()}
        self.metadata.setdefault("device_id", device_id)
        self.can = can
        self.inbox = inbox
        self.compression = pick_compression(compression)
        # columnar rows are ~300 B: 128 KiB is ~0.2 s of cycles per chunk (a truncated file keeps all
        # but its last chunk); the JSON layout's ~1.6 kB per cycle kept the 512 KiB of older logs
        self.chunk_size = chunk_size or (128 * 1024 if layout == "columns" else 512 * 1024)
        self.flush_period_s = flush_period_s
        self.poll_period_s = poll_period_s
        self.flag_names = dict(flag_names) if flag_names else None
        self.fsync = fsync
        self._start_time = start_time
        self.path: Path | None = None
        self._fh: Any = None  # the open .mcap file (binary), None until start()
        self._writer: Writer | None = None
        self._add_message: AddMessage | None = None
        self._index: PackedChunkIndexes | None = None
        self._ch: dict[str, int] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # serialises drain() between the thread and close()
        self._last_flush = 0.0
        self._last_log_ns = 0
        self._last_safety: tuple[int, int, int] | None = None
        self._observers_md = False
        self.counts: dict[str, int] = {}
        self.rows = 0
        self.rows_flushed = 0
        self.flushes = 0
        self.errors = 0
        self.last_error: str | None = None
        self.write_failed: str | None = None  # disk full / I/O error: the log stopped (issue #16)
        self.on_write_failed: Callable[[str], None] | None = None  # told once, from the logger thread
        self.rows_not_logged = 0  # unflushed when the log stopped, plus every row read from the ring after
        self.closed = False
        self.final_status: dict = {}  # set by the I/O process before close: written as metadata

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> McapLogger:
        if self._writer is not None:
            return self
        self.logdir.mkdir(parents=True, exist_ok=True)
        name = session_filename(self.device_id, self._start_time)
        path = self.logdir / name
        i = 1
        while path.exists():
            path = self.logdir / f"{name[:-5]}_{i}.mcap"
            i += 1
        self.path = path
        self._fh = open(path, "wb")  # noqa: SIM115 - closed in close()
        w = Writer(self._fh, chunk_size=self.chunk_size, compression=self.compression)
        # ~150 B per chunk, spilled to a hidden temporary file in the log dir, not ~1 kB in RAM
        self._index = pack_chunk_indexes(w, spill_dir=self.logdir)  # (io/mcap_writer_patch.py)
        w.start(profile="", library=f"anklebot-hil/{pkg_version('anklebot-hil')}")
        self._add_message = fast_add_message(w)  # same bytes, ~1/3 the cost (io/mcap_writer_patch.py)
        schemas = build_schemas()

        def channel(topic: str, schema_file: str) -> None:
            sid = w.register_schema(
                name=f"anklebot_hil.{schema_file.removesuffix('.json')}",
                encoding="jsonschema",
                data=orjson.dumps(schemas[schema_file]),
            )
            self._ch[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self.counts[topic] = 0

        def columns_channel(topic: str, kind: str, fields: tuple[str, ...]) -> None:
            sid = w.register_schema(
                name=f"anklebot_hil.{kind}", encoding=SCHEMA_ENCODING, data=columns_schema(fields, kind)
            )
            self._ch[topic] = w.register_channel(topic=topic, message_encoding=ENCODING, schema_id=sid)
            self.counts[topic] = 0

        self._topics = mcap_row_topics()  # the record layout at open (the catalog in force)
        self._builders = {topic: message_builder(fields) for topic, fields in self._topics.items()}
        if self.layout == "json":
            for topic in self._topics:
                channel(topic, f"mcap_{topic.strip('/')}.json")
        else:
            columns_channel(RECORDS_TOPIC, "records", record_fields())
        if self.preview_every:
            channel(PREVIEW_TOPIC, "mcap_preview.json")
            self._preview_fields = preview_fields()
            self._builders[PREVIEW_TOPIC] = message_builder(self._preview_fields)
        channel("/safety", "safety.json")
        for topic in CAN_TOPICS.values():
            if self.layout == "json":
                channel(topic, "mcap_can.json")
            else:
                columns_channel(topic, "can", ("t_s", "id", "dlc", "data"))
        channel("/operator", "mcap_operator.json")
        channel("/command_audit", "mcap_command_audit.json")  # every log has the layout of a live one
        w.add_metadata("session", self.metadata)
        self._writer = w
        self._flush()
        self._thread = threading.Thread(target=self._run, name="mcap-logger", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout_s: float = 5.0) -> Path | None:
        """Drain what is left, write summary and indexes, close the file. Idempotent."""
        if self.closed:
            return self.path
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        with self._lock:
            if self._writer is not None and self.write_failed is None:
                try:
                    self._drain_locked()
                    if self.final_status:  # the daemon's counters at the end (metadata "final_status")
                        data = {"status": orjson.dumps(self.final_status, default=str).decode()}
                        self._writer.add_metadata("final_status", data)
                    self._writer.finish()
                    self._fh.flush()
                    if self.fsync:
                        os.fsync(self._fh.fileno())
                except OSError as exc:
                    self._write_failed(exc)
                except Exception as exc:
                    self._error(exc)
            if self.write_failed is not None:  # what the thread had not read yet is not logged either
                self.rows_not_logged += len(self.reader.read())
            if self._fh is not None:
                with contextlib.suppress(OSError):  # what was flushed stays (recoverable)
                    self._fh.close()
            if self._index is not None:
                self._index.close()
            self._writer = None
            self._add_message = None
            self.closed = True
        return self.path

    def __enter__(self) -> McapLogger:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stats(self) -> dict:
        return {
            "path": str(self.path) if self.path else None,
            "rows": self.rows,
            "dropped": self.reader.dropped,
            "can_dropped": self.can.dropped if self.can is not None else 0,
            "messages": dict(self.counts),
            "flushes": self.flushes,
            "errors": self.errors,
            "last_error": self.last_error,
            "write_failed": self.write_failed,
            "rows_not_logged": self.rows_not_logged,
        }

    # -- thread --------------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.wait(self.poll_period_s):
            with self._lock:
                if self._writer is None:
                    return
                if self.write_failed is not None:  # keep the ring moving; nothing more is written
                    self.rows_not_logged += len(self.reader.read())
                    continue
                try:
                    self._drain_locked()
                    if time.monotonic() - self._last_flush >= self.flush_period_s:
                        self._flush()
                except OSError as exc:
                    self._write_failed(exc)
                except Exception as exc:
                    self._error(exc)

    def _write_failed(self, exc: OSError) -> None:
        """Disk full, file too large, I/O error: stop logging (once, one warning), keep what is on disk."""
        self.errors += 1
        self.write_failed = os_error_text(exc)
        # rows handed to the writer since its last flush are not known to be on disk (an upper bound:
        # a chunk the writer closed on its own may be there; ``recover`` reports what is)
        self.rows_not_logged += self.rows - self.rows_flushed
        name = self.write_failed.partition(":")[0]
        self.last_error = self.write_failed
        log.warning("mcap logger: cannot write %s (%s): logging stopped, the loop goes on", self.path, name)
        if self.on_write_failed is not None:
            self.on_write_failed(self.write_failed)

    def _error(self, exc: Exception) -> None:
        self.errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        log.exception("mcap logger")

    def _flush(self) -> None:
        assert self._writer is not None
        self._writer.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())
        self._last_flush = time.monotonic()
        self.flushes += 1
        self.rows_flushed = self.rows  # on disk in closed chunks: survives a SIGKILL

    def drain(self) -> int:
        """Write everything new now (normally done by the thread). Returns rows written."""
        with self._lock:
            return self._drain_locked()

    def _drain_locked(self) -> int:
        rows = self.reader.read()
        n = len(rows)
        if n:
            self.rows += n
            self._write_rows(rows)
        if self.can is not None and len(self.can):
            self._write_can(self.can.drain())
        if self.inbox is not None and self.inbox.audit:
            self._write_operator()
        if getattr(self.inbox, "command_audit", None):
            self._write_command_audit()
        return n

    def _add(self, topic: str, log_ns: int, data: bytes, seq: int = 0) -> None:
        assert self._add_message is not None
        self._add_message(self._ch[topic], log_ns, data, log_ns, seq & 0xFFFFFFFF)
        self.counts[topic] += 1

    def _write_rows(self, rows: np.ndarray) -> None:
        t = rows[:, _C_T]
        t = np.where(np.isfinite(t) & (t >= 0), t, 0.0)
        all_ns = np.rint(t * 1e9).astype(np.int64)
        cycles = np.nan_to_num(rows[:, _C_CYCLE]).astype(np.int64)
        if self.layout == "columns":
            self._write_blocks(rows, all_ns, cycles)
            if self.preview_every:
                self._write_preview(rows, all_ns, cycles)
        else:
            self._write_json_rows(rows, all_ns, cycles)
        self._write_safety(rows, cycles, t)
        self._last_log_ns = int(all_ns[-1])

    def _write_blocks(self, rows: np.ndarray, all_ns: np.ndarray, cycles: np.ndarray) -> None:
        """One ``/records`` message per slice: log time and sequence of its first cycle."""
        cid = self._ch[RECORDS_TOPIC]
        add = self._add_message
        assert add is not None
        for start in range(0, len(rows), ROWS_PER_SLICE):
            lt = int(all_ns[start])
            add(
                cid,
                lt,
                encode_rows(rows[start : start + ROWS_PER_SLICE]),
                lt,
                int(cycles[start]) & 0xFFFFFFFF,
            )
            self.counts[RECORDS_TOPIC] += 1
            time.sleep(0)

    def _write_preview(self, rows: np.ndarray, all_ns: np.ndarray, cycles: np.ndarray) -> None:
        """``/preview``: the rows whose cycle is a multiple of ``preview_every``, one JSON message each."""
        pick = np.flatnonzero(cycles % self.preview_every == 0)
        if not len(pick):
            return
        cid, build, add = self._ch[PREVIEW_TOPIC], self._builders[PREVIEW_TOPIC], self._add_message
        assert add is not None
        sub = rows[pick]
        for lt, c, vals in zip(
            all_ns[pick].tolist(),
            cycles[pick].tolist(),
            zip(*columns_json(sub, self._preview_fields), strict=True),
            strict=True,
        ):
            add(cid, lt, orjson.dumps(build(*vals)), lt, c & 0xFFFFFFFF)
        self.counts[PREVIEW_TOPIC] += len(pick)

    def _write_json_rows(self, rows: np.ndarray, all_ns: np.ndarray, cycles: np.ndarray) -> None:
        """Legacy layout: one JSON message per cycle and row topic."""
        truth_rows = np.isfinite(rows[:, _TRUTH_IDX]).any(axis=1)
        for start in range(0, len(rows), ROWS_PER_SLICE):  # slices: the loop thread gets the GIL between
            sl = slice(start, start + ROWS_PER_SLICE)
            for topic, fields in self._topics.items():
                sub, ns, cyc = rows[sl], all_ns[sl], cycles[sl]
                if topic == "/truth":
                    m = truth_rows[sl]
                    if not m.any():
                        continue
                    sub, ns, cyc = sub[m], ns[m], cyc[m]
                cid = self._ch[topic]
                add = self._add_message
                build = self._builders[topic]
                assert add is not None
                for lt, c, vals in zip(
                    ns.tolist(), cyc.tolist(), zip(*columns_json(sub, fields), strict=True), strict=True
                ):
                    add(cid, lt, orjson.dumps(build(*vals)), lt, c & 0xFFFFFFFF)
                self.counts[topic] += len(sub)
            time.sleep(0)

    def _write_safety(self, rows: np.ndarray, cycles: np.ndarray, t: np.ndarray) -> None:
        flags = np.nan_to_num(rows[:, _C_FLAGS]).astype(np.int64)
        sev = np.nan_to_num(rows[:, _C_SEV]).astype(np.int64)
        emcy = np.nan_to_num(rows[:, _C_EMCY]).astype(np.int64)  # (code, node): 0 = none
        key = emcy[:, 0] * 256 + emcy[:, 1]
        changed = np.empty(len(rows), dtype=bool)
        last = self._last_safety
        changed[0] = last is None or (int(flags[0]), int(sev[0]), int(key[0])) != last
        changed[1:] = (flags[1:] != flags[:-1]) | (sev[1:] != sev[:-1]) | (key[1:] != key[:-1])
        for i in np.flatnonzero(changed).tolist():
            f, s = int(flags[i]), int(sev[i])
            t_s = float(t[i])
            msg: dict[str, Any] = {
                "device_id": self.device_id,
                "seq": self.counts["/safety"],
                "reason": "change",
                "cycle": int(cycles[i]),
                "t_s": t_s,
                "flags": f,
                "active": flag_names_of(f, self.flag_names),
                "severity": s,
                "severity_name": severity_name(s),
                "latched": None,
            }
            if code := int(emcy[i, 0]):
                msg["emcy"] = {"code": code, "code_hex": f"0x{code:04X}", "node": int(emcy[i, 1])}
            self._add("/safety", _ns(t_s), orjson.dumps(msg), msg["seq"])
        self._last_safety = (int(flags[-1]), int(sev[-1]), int(key[-1]))

    def _write_can(self, frames: list[tuple[str, float, int, bytes]]) -> None:
        if self.layout == "json":
            self._write_can_json(frames)
            return
        for direction, topic in CAN_TOPICS.items():
            block = [(t, arb_id, data) for d, t, arb_id, data in frames if d == direction]
            if block:
                self._add(topic, _ns(block[0][0]), encode_can(block), self.counts[topic])

    def _write_can_json(self, frames: list[tuple[str, float, int, bytes]]) -> None:
        for direction, t, arb_id, data in frames:
            topic = CAN_TOPICS.get(direction)
            if topic is None:
                continue
            msg = {
                "t_s": t,
                "id": arb_id,
                "id_hex": f"0x{arb_id:X}",
                "dlc": len(data),
                "data_hex": data.hex(),
            }
            self._add(topic, _ns(t), orjson.dumps(msg), self.counts[topic])

    def _write_operator(self) -> None:
        assert self.inbox is not None
        audit = self.inbox.audit
        while audit:
            t_s, verb, args, rep = audit.popleft()
            ns = _ns(t_s) if t_s is not None else self._last_log_ns
            msg = {"t_s": t_s, "verb": verb, "args": args, "reply": rep}
            self._add("/operator", ns, orjson.dumps(msg, default=str), self.counts["/operator"])
            if verb == IN_FORCE and not self._observers_md:  # the observers' describe() (loop/param_log.py)
                assert self._writer is not None  # _add above wrote to it
                self._observers_md = True
                obs_md = {"cycle": str(args.get("cycle")), "observers": metadata_value(args.get("observers"))}
                self._writer.add_metadata("observers", obs_md)

    def _write_command_audit(self) -> None:
        """The command gate's records (commands/gate.py), stamped with the last logged cycle's time."""
        assert self.inbox is not None
        audit = self.inbox.command_audit
        while audit:
            rec = audit.popleft()
            data = orjson.dumps(rec, default=str)
            self._add("/command_audit", self._last_log_ns, data, self.counts["/command_audit"])
