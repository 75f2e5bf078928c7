"""The daemon's I/O in its own process: MCAP logger and Zenoh publisher, fed through shared memory.

The loop only stores rows (:class:`~anklebot_hil.io.shm.SharedRecordRing`) and raw frames
(:class:`~anklebot_hil.io.shm.SharedCanLog`). Serialising ~10 MCAP messages and two JSON batches per cycle
happens on the other core, under another GIL: measured with threads in the daemon process
(``benchmarks/streaming_overhead.py``), a publisher thread holding the GIL while preempted by other
processes stalled the loop (priority inversion; the GIL has no priority inheritance).

What crosses the process boundary besides the rings:
- status: the parent sends a snapshot twice a second; the ``status`` queryable serves the latest;
- commands: the :class:`~anklebot_hil.commands.gate.CommandGate` in the child validates, rate-limits
  and audits them and gives each a deadline; valid ones go (stop-class verbs on their own queue) to the
  parent's :class:`~anklebot_hil.commands.inbox.CommandInbox`, which the loop polls and which never
  applies a command after its deadline; the loop's reply comes back (a rejected command changes nothing);
- the command claim table (:class:`~anklebot_hil.io.shm.SharedClaimTable`, created here with the
  command queues): the loop marks each gate command claimed / applied / refused / dropped in it, so
  the gate's reply agrees with what the loop did even when the loop's reply is late;
- operator audit entries for the MCAP ``/operator`` channel.

The child finishes the MCAP file (summary + index) and undeclares its liveliness token when asked,
on SIGTERM, or when its parent dies (even by SIGKILL: rows already in shared memory are still
written). Chunks are flushed at least every 0.5 s, so killing both processes loses at most ~1 s.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

from anklebot_hil.commands.inbox import CommandInbox
from anklebot_hil.io.heap import TRIM_PERIOD_S, fix_mmap_threshold, trim_heap
from anklebot_hil.io.shm import SharedCanLog, SharedClaimTable, SharedRecordRing
from anklebot_hil.loop.signals import ignore_stop_signals, stop_signals_blocked

_CTX = mp.get_context("spawn")  # never fork a process that runs zenoh / python-can threads
#: Bound on the wait for the child to finish the MCAP file at shutdown (s); systemd's
#: TimeoutStopSec=10s covers the shutdown ramp (0.5 s) plus this.
CLOSE_TIMEOUT_S = 8.0


def _registered_observers() -> list:
    from anklebot_hil.observers import bank

    return bank.export()


class _AuditSink:
    """Stands in for ``CommandInbox`` for the logger in the child: only its ``audit`` deques are read
    (``audit``: the loop's /operator entries; ``command_audit``: the command gate's records)."""

    def __init__(self) -> None:
        self.audit: deque = deque()
        self.command_audit: deque = deque(maxlen=1 << 16)


def _child(
    ring_name: str,
    ring_cap: int,
    can_name: str,
    can_cap: int,
    log: dict | None,
    zen: dict | None,
    flag_names: dict[int, str],
    stop: Any,
    replies: Any,
    audit_q: Any,
    status_q: Any,
    cmd_q: Any,
    cmd_reply_q: Any,
    observers: list | None = None,
    cmd_stop_q: Any = None,
    log_health: Any = None,
    claims_name: str = "",
    claims_slots: int = 0,
) -> None:
    if observers:  # observers registered in the parent: the same record layout, names and bounds
        from anklebot_hil.observers import bank

        bank.adopt(observers)
    # SIGTERM/SIGINT to the process group (systemd, Ctrl-C, `timeout`) reach us too: ignored, the
    # parent stops us in order through ``stop`` once its loop has ramped down. Never set a
    # multiprocessing primitive from a signal handler (issue #16: it deadlocked on the Event's lock).
    ignore_stop_signals()
    fix_mmap_threshold()  # the logger's 512 KiB chunk buffers go back to the kernel (io/heap.py)
    parent = os.getppid()
    ring = SharedRecordRing.attach(ring_name, ring_cap)
    logger = publisher = session = None
    t_listen = time.monotonic()
    if zen is not None:  # listen first: dashboards connect while the logger and the daemon start up
        import zenoh

        from anklebot_hil.io.security.credentials import command_users, secure_daemon_config
        from anklebot_hil.io.streaming.session import as_config

        zcfg = secure_daemon_config(as_config(zen["config"]), zen.get("credentials_dir"))
        session = zenoh.open(zcfg)
        t_listen = time.monotonic()
    readers = []
    sink = None
    if log is not None:
        from anklebot_hil.io.mcap_log import McapLogger

        sink = _AuditSink()
        can = SharedCanLog(can_cap, name=can_name)
        logger = McapLogger(
            ring,
            log["dir"],
            log["device_id"],
            log["metadata"],
            can=can,
            inbox=sink,
            flag_names=flag_names,
            layout=log.get("layout", "columns"),
        )
        logger.reader.tail = 0  # rows written before we attached are logged too
        if log_health is not None:  # the loop raises LOG_WRITE_FAILED from this shared word

            def on_write_failed(_why: str) -> None:
                log_health.value = 1

            logger.on_write_failed = on_write_failed
        logger.start()
        readers.append(logger.reader)

        def pump_audit() -> None:
            while (item := audit_q.get()) is not None:
                sink.audit.append(item)

        threading.Thread(target=pump_audit, daemon=True).start()
    status: dict = {"starting": True}

    def pump_status() -> None:  # the loop's status snapshots: the Zenoh status queryable, the MCAP
        while (item := status_q.get()) is not None:
            status.clear()
            status.update(item)

    status_pump = threading.Thread(target=pump_status, daemon=True)
    status_pump.start()
    gate_stop = threading.Event()
    cmd_server = None
    claims = SharedClaimTable(claims_slots, name=claims_name) if claims_name else None
    if zen is not None:
        from anklebot_hil.commands.gate import CommandGate, journal
        from anklebot_hil.io.streaming.command_server import CommandServer
        from anklebot_hil.io.streaming.keys import Keys
        from anklebot_hil.io.streaming.publisher import Publisher

        def forward(k: int, verb: str, payload: bytes, apply_by: float, urgent: bool) -> None:
            (cmd_stop_q if urgent and cmd_stop_q is not None else cmd_q).put((k, verb, payload, apply_by))

        audit_sink = sink
        gate = CommandGate(
            forward,
            audit=journal(audit_sink.command_audit if audit_sink is not None else None),
            budget_s=zen.get("command_timeout_s", 1.0),
            rate_per_s=zen.get("command_rate_per_s", 20.0),
            burst=zen.get("command_burst", 20.0),
            claims=claims,
            window=zen.get("command_window", 2),
        )

        def pump_replies() -> None:
            while (item := cmd_reply_q.get()) is not None:
                gate.deliver(*item)

        threading.Thread(target=pump_replies, daemon=True).start()
        publisher = Publisher(
            ring,
            zen["device_id"],
            session=session,
            status=lambda: {**status, "command_gate": gate.stats()},
            latched=lambda: status.get("latched"),
            batch_period_s=zen["batch_s"],
            flag_names=flag_names,
        )
        publisher.reader.tail = 0
        publisher.start()
        readers.append(publisher.reader)
        assert session is not None  # opened above with the publisher
        cmd_server = CommandServer(session, Keys(zen["device_id"]), gate, users=command_users(zcfg))
        gate.run_expiry(gate_stop)
    # subscribers that were waiting for the listener need a moment to connect and declare their
    # interest before the first batch, or they miss it (Zenoh keeps no history for them)
    time.sleep(max(0.0, (zen or {}).get("startup_grace_s", 0.0) - (time.monotonic() - t_listen)))
    replies.put(("started", str(logger.path) if logger is not None else None))
    next_trim = time.monotonic() + TRIM_PERIOD_S
    while not stop.wait(0.02):
        ring.consumer_tail = min(r.tail for r in readers) if readers else ring.head  # back-pressure
        if time.monotonic() >= next_trim:  # free heap pages back to the kernel (io/heap.py)
            trim_heap()
            next_trim = time.monotonic() + TRIM_PERIOD_S
        if os.getppid() != parent:  # parent died (SIGKILL): finish what is in shared memory
            break
    out: dict = {}
    gate_stop.set()
    if cmd_server is not None:
        cmd_server.close()
        out["command_gate"] = gate.stats()
    if publisher is not None:
        publisher.close()
        out["zenoh"] = publisher.stats()
        with contextlib.suppress(Exception):
            assert session is not None  # opened with the publisher
            session.close()
    if logger is not None:
        # every counter the daemon keeps, as of its last status snapshot (issue #13: nothing silent)
        status_pump.join(1.0)  # the parent's last snapshot first (IOProcess.close)
        logger.final_status = dict(status)
        out["mcap"] = str(logger.close())
        out["mcap_stats"] = logger.stats()
    if claims is not None:
        claims.close()
    # unmap the attached blocks before the interpreter's teardown does it in SharedMemory.__del__,
    # which cannot close a mapping while the ring's views of it exist (a BufferError printed at exit)
    with contextlib.suppress(BufferError):
        ring.close()
        if log is not None:
            can.close()
    replies.put(("closed", out))


class IOProcess:
    """Owns the shared rings and the child. The loop writes :attr:`ring` and :attr:`can`."""

    def __init__(
        self,
        *,
        log: dict | None = None,
        zenoh: dict | None = None,
        flag_names: dict[int, str] | None = None,
        ring_capacity: int = 1 << 16,
        can_capacity: int = 1 << 18,
    ) -> None:
        """``log``: {dir, device_id, metadata}; ``zenoh``: {device_id, config, batch_s}; either may be
        None."""
        self.ring = SharedRecordRing(ring_capacity)
        self.can = SharedCanLog(can_capacity) if log is not None else None
        self._stop = _CTX.Event()
        self._replies = _CTX.Queue()
        self._audit = _CTX.Queue()
        self._status = _CTX.Queue()
        self._cmd = _CTX.Queue()
        self._cmd_reply = _CTX.Queue()
        self._cmd_stop = _CTX.Queue()  # stop-class commands: their own queue and relay thread
        # what the loop did with each gate command (commands/gate.py): the loop writes, the gate reads
        self.claims = SharedClaimTable() if zenoh is not None else None
        # 1 once the child's logger cannot write (disk full / I/O error): a shared int, no lock (one
        # writer; the loop reads it every cycle for LOG_WRITE_FAILED)
        self.log_health: Any = _CTX.Value("i", 0, lock=False)
        self.mcap_path: Path | None = None
        self.result: dict = {}
        self._started = False
        self._threads: list[threading.Thread] = []
        self._quit = threading.Event()
        if log is not None:
            Path(log["dir"]).mkdir(parents=True, exist_ok=True)
            log = {**log, "dir": str(log["dir"])}
        if zenoh is not None:
            zenoh = {**zenoh, "config": str(zenoh["config"]) if zenoh.get("config") else None}
        self.proc = _CTX.Process(
            target=_child,
            args=(
                self.ring.name,
                ring_capacity,
                self.can.name if self.can is not None else "",
                can_capacity,
                log,
                zenoh,
                dict(flag_names or {}),
                self._stop,
                self._replies,
                self._audit,
                self._status,
                self._cmd,
                self._cmd_reply,
                _registered_observers(),
                self._cmd_stop,
                self.log_health,
                self.claims.name if self.claims is not None else "",
                self.claims.slots if self.claims is not None else 0,
            ),
            name="anklebot-io",
            daemon=False,
        )

    def start(self) -> None:
        """Launch the child (its imports take a second or two); :meth:`wait_started` before the loop."""
        with stop_signals_blocked():  # the child inherits the mask until it ignores them itself
            self.proc.start()

    def wait_started(self, timeout_s: float = 60.0) -> Path | None:
        if self._started:
            return self.mcap_path
        try:
            _, path = self._replies.get(timeout=timeout_s)[:2]
        except Exception as exc:
            self.close(timeout_s=2.0)
            raise RuntimeError(f"I/O process did not start: {exc!r}") from exc
        self._started = True
        self.mcap_path = Path(path) if path else None
        return self.mcap_path

    def started(self) -> bool:
        """True once the child has reported that it is up (never blocks; :meth:`wait_started` then
        returns at once)."""
        if not self._started and not self._replies.empty():
            self.wait_started()
        return self._started

    def serve(self, inbox: CommandInbox, status: Any, status_period_s: float = 0.5) -> None:
        """Parent side: relay commands to ``inbox`` (the loop polls it) and send ``status()`` snapshots."""

        def relay(q: Any = self._cmd) -> None:
            put = self._cmd_reply.put
            claims = self.claims
            while (item := q.get()) is not None:
                k, verb, payload, apply_by = item  # apply_by: the gate's deadline (commands/gate.py)

                def answer(rep: dict, k: Any = k) -> None:
                    put((k, rep))

                now = inbox.submit_async(verb, payload, apply_by, answer, claims=claims, k=k)
                if now is not None:  # rejected or expired before it reached the loop
                    put((k, now))

        def relay_stop() -> None:
            relay(self._cmd_stop)

        def snapshots() -> None:
            while not self._quit.wait(status_period_s):
                with contextlib.suppress(Exception):  # a status failure must not stop the relay
                    self._status.put(status())

        for fn, name in ((relay, "io-commands"), (relay_stop, "io-stop-commands"), (snapshots, "io-status")):
            th = threading.Thread(target=fn, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        self._status.put(status())

    def operator(self, event: tuple) -> None:
        """Forward one command audit entry (t_s, verb, args, reply) to the MCAP /operator channel."""
        self._audit.put(event)

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S, final_status: dict | None = None) -> dict:
        """Ask the child to finish (publisher stats, MCAP file); wait at most ``timeout_s``; release
        shared memory. If the child does not report closing in time it is killed (it ignores SIGTERM)
        and ``result["error"]`` says so: the MCAP file is then unfinished but recoverable.
        ``final_status``: the daemon's last status (every counter), written into the MCAP metadata."""
        self._quit.set()
        if final_status is not None:
            self._status.put(final_status)
        self._status.put(None)  # the child's status pump ends after the last snapshot
        if self.proc.is_alive():
            self._stop.set()
            deadline = time.monotonic() + timeout_s
            try:
                msg = self._replies.get(timeout=timeout_s)
                if msg[0] == "started":
                    msg = self._replies.get(timeout=max(0.1, deadline - time.monotonic()))
                if msg[0] == "closed":
                    self.result = msg[1]
            except Exception:  # noqa: BLE001 - report below
                self.result = {
                    "error": f"I/O process did not report closing within {timeout_s:g} s; stopped without it"
                    + (f" (log {self.mcap_path} is unfinished: recover it)" if self.mcap_path else "")
                }
            for q in (self._audit, self._status, self._cmd, self._cmd_reply, self._cmd_stop):
                q.put(None)
            self.proc.join(max(0.5, deadline - time.monotonic()))
            if self.proc.is_alive():
                self.proc.kill()  # SIGTERM is ignored by the child
                self.proc.join(2.0)
        self.ring.close()
        if self.can is not None:
            self.can.close()
        if self.claims is not None:
            self.claims.close()  # a late mark (a command still in the inbox) then goes nowhere
        return self.result
