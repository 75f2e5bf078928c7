"""The I/O process's child: the MCAP logger, the Zenoh publisher and the command gate (io/io_process.py).

:class:`IOChild` is built in the spawned process from one picklable :class:`ChildConfig` (what to run:
the shared blocks' names, the log and Zenoh settings, the observers registered in the parent) and
the :class:`ChildLinks` (the queues, event and shared word it shares with the parent, each typed with
what crosses it). :meth:`IOChild.run` starts everything, reports ``("started", mcap path)``, waits
for the stop event (or the parent's death) and reports ``("closed", stats)``.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.queues import Queue
from multiprocessing.synchronize import Event
from typing import TYPE_CHECKING, Any, Protocol

from anklebot_hil.io.heap import TRIM_PERIOD_S, fix_mmap_threshold, trim_heap
from anklebot_hil.io.shm import SharedCanLog, SharedClaimTable, SharedRecordRing
from anklebot_hil.process.signals import ignore_stop_signals

if TYPE_CHECKING:
    import zenoh

    from anklebot_hil.commands.gate import CommandGate
    from anklebot_hil.core.record import RingReader
    from anklebot_hil.io.mcap_log import McapLogger
    from anklebot_hil.io.streaming.command_server import CommandServer
    from anklebot_hil.io.streaming.publisher import Publisher

#: A gate command on its way to the loop: (k, verb, payload, apply_by).
CommandItem = tuple[int, str, bytes, float]
#: The child's reports: ("started", mcap path or None), then ("closed", stats).
Report = tuple[str, Any]


class SharedWord(Protocol):
    """A shared ``int`` (``multiprocessing.Value("i", lock=False)``): one writer, no lock."""

    value: int


@dataclass(frozen=True)
class ChildConfig:
    """What the child runs: ``log`` {dir, device_id, metadata, layout?} and ``zen`` {device_id, config,
    batch_s, credentials_dir?, command_*?, startup_grace_s?}, either None; the shared blocks by name."""

    ring_name: str
    ring_capacity: int
    can_name: str = ""
    can_capacity: int = 0
    log: dict | None = None
    zen: dict | None = None
    flag_names: dict[int, str] = field(default_factory=dict)
    observers: list | None = None  # the parent's observer catalog, exported (same record layout)
    claims_name: str = ""
    claims_slots: int = 0


@dataclass(frozen=True)
class ChildLinks:
    """What the parent and the child share besides the rings (each queue ends with a None)."""

    stop: Event
    replies: Queue[Report]
    audit: Queue[tuple | None]  # the loop's /operator entries (t_s, verb, args, reply)
    status: Queue[dict | None]  # the daemon's status snapshots
    cmd: Queue[CommandItem | None]
    cmd_stop: Queue[CommandItem | None]  # stop-class verbs: their own queue and relay
    cmd_reply: Queue[tuple[int, dict] | None]  # the loop's reply to gate command k
    log_health: SharedWord  # 1 once the logger cannot write (the loop raises LOG_WRITE_FAILED)


class AuditSink:
    """Stands in for ``CommandInbox`` for the logger in the child: only its ``audit`` deques are read
    (``audit``: the loop's /operator entries; ``command_audit``: the command gate's records)."""

    def __init__(self) -> None:
        self.audit: deque = deque()
        self.command_audit: deque = deque(maxlen=1 << 16)


def _pump(q: Queue[Any], handle: Any, name: str) -> threading.Thread:
    """A daemon thread calling ``handle(item)`` for each item of ``q`` until a None."""

    def run() -> None:
        while (item := q.get()) is not None:
            handle(item)

    th = threading.Thread(target=run, name=name, daemon=True)
    th.start()
    return th


class IOChild:
    """The child's services, started by :meth:`run` in the order their consumers need them."""

    def __init__(self, config: ChildConfig, links: ChildLinks) -> None:
        self.config = config
        self.links = links
        self.ring = SharedRecordRing.attach(config.ring_name, config.ring_capacity)
        self.can: SharedCanLog | None = None
        self.claims = (
            SharedClaimTable(config.claims_slots, name=config.claims_name) if config.claims_name else None
        )
        self.status: dict = {"starting": True}
        self.readers: list[RingReader] = []
        self.sink: AuditSink | None = None
        self.logger: McapLogger | None = None
        self.publisher: Publisher | None = None
        self.session: zenoh.Session | None = None
        self.gate: CommandGate | None = None
        self.cmd_server: CommandServer | None = None
        self.gate_stop = threading.Event()
        self._zcfg: Any = None

    # -- start-up ----------------------------------------------------------------------------------
    def _open_zenoh(self, zen: dict) -> None:
        import zenoh

        from anklebot_hil.io.security.credentials import secure_daemon_config
        from anklebot_hil.io.streaming.session import as_config

        self._zcfg = secure_daemon_config(as_config(zen["config"]), zen.get("credentials_dir"))
        self.session = zenoh.open(self._zcfg)

    def _start_logger(self, log: dict) -> None:
        from anklebot_hil.io.mcap_log import McapLogger

        self.sink = sink = AuditSink()
        self.can = SharedCanLog(self.config.can_capacity, name=self.config.can_name)
        logger = McapLogger(
            self.ring,
            log["dir"],
            log["device_id"],
            log["metadata"],
            can=self.can,
            inbox=sink,
            flag_names=self.config.flag_names,
            layout=log.get("layout", "columns"),
        )
        logger.reader.tail = 0  # rows written before we attached are logged too
        health = self.links.log_health

        def on_write_failed(_why: str) -> None:  # the loop raises LOG_WRITE_FAILED from this word
            health.value = 1

        logger.on_write_failed = on_write_failed
        logger.start()
        self.logger = logger
        self.readers.append(logger.reader)
        _pump(self.links.audit, sink.audit.append, "io-audit")

    def _take_status(self, item: dict) -> None:
        self.status.clear()
        self.status.update(item)

    def _start_streaming(self, zen: dict) -> None:
        from anklebot_hil.commands.gate import CommandGate, journal
        from anklebot_hil.io.security.credentials import command_users
        from anklebot_hil.io.streaming.command_server import CommandServer
        from anklebot_hil.io.streaming.keys import Keys
        from anklebot_hil.io.streaming.publisher import Publisher

        links = self.links

        def forward(k: int, verb: str, payload: bytes, apply_by: float, urgent: bool) -> None:
            (links.cmd_stop if urgent else links.cmd).put((k, verb, payload, apply_by))

        sink = self.sink
        self.gate = gate = CommandGate(
            forward,
            audit=journal(sink.command_audit if sink is not None else None),
            budget_s=zen.get("command_timeout_s", 1.0),
            rate_per_s=zen.get("command_rate_per_s", 20.0),
            burst=zen.get("command_burst", 20.0),
            claims=self.claims,
            window=zen.get("command_window", 2),
        )
        _pump(links.cmd_reply, lambda item: gate.deliver(*item), "io-replies")
        status = self.status
        assert self.session is not None  # opened first by run()
        publisher = Publisher(
            self.ring,
            zen["device_id"],
            session=self.session,
            status=lambda: {**status, "command_gate": gate.stats()},
            latched=lambda: status.get("latched"),
            batch_period_s=zen["batch_s"],
            flag_names=self.config.flag_names,
        )
        publisher.reader.tail = 0
        publisher.start()
        self.publisher = publisher
        self.readers.append(publisher.reader)
        self.cmd_server = CommandServer(
            self.session, Keys(zen["device_id"]), gate, users=command_users(self._zcfg)
        )
        gate.run_expiry(self.gate_stop)

    # -- the process ---------------------------------------------------------------------------------
    def run(self) -> None:
        """Start, report ``started``, serve until stopped (or orphaned), finish, report ``closed``."""
        cfg, links = self.config, self.links
        parent = os.getppid()
        t_listen = time.monotonic()
        if cfg.zen is not None:  # listen first: dashboards connect while the logger and the daemon start
            self._open_zenoh(cfg.zen)
            t_listen = time.monotonic()
        if cfg.log is not None:
            self._start_logger(cfg.log)
        status_pump = _pump(links.status, self._take_status, "io-status")
        if cfg.zen is not None:
            self._start_streaming(cfg.zen)
        # subscribers that were waiting for the listener need a moment to connect and declare their
        # interest before the first batch, or they miss it (Zenoh keeps no history for them)
        grace = (cfg.zen or {}).get("startup_grace_s", 0.0)
        time.sleep(max(0.0, grace - (time.monotonic() - t_listen)))
        links.replies.put(("started", str(self.logger.path) if self.logger is not None else None))
        next_trim = time.monotonic() + TRIM_PERIOD_S
        ring, readers = self.ring, self.readers
        while not links.stop.wait(0.02):
            ring.consumer_tail = min(r.tail for r in readers) if readers else ring.head  # back-pressure
            if time.monotonic() >= next_trim:  # free heap pages back to the kernel (io/heap.py)
                trim_heap()
                next_trim = time.monotonic() + TRIM_PERIOD_S
            if os.getppid() != parent:  # parent died (SIGKILL): finish what is in shared memory
                break
        links.replies.put(("closed", self._close(status_pump)))

    def _close(self, status_pump: threading.Thread) -> dict:
        out: dict = {}
        self.gate_stop.set()
        if self.cmd_server is not None and self.gate is not None:
            self.cmd_server.close()
            out["command_gate"] = self.gate.stats()
        if self.publisher is not None:
            self.publisher.close()
            out["zenoh"] = self.publisher.stats()
            if self.session is not None:
                with contextlib.suppress(Exception):
                    self.session.close()
        if self.logger is not None:
            # every counter the daemon keeps, as of its last status snapshot (issue #13: nothing silent)
            status_pump.join(1.0)  # the parent's last snapshot first (IOProcess.close)
            self.logger.final_status = dict(self.status)
            out["mcap"] = str(self.logger.close())
            out["mcap_stats"] = self.logger.stats()
        if self.claims is not None:
            self.claims.close()
        # unmap the attached blocks before the interpreter's teardown does it in SharedMemory.__del__,
        # which cannot close a mapping while the ring's views of it exist (a BufferError printed at exit)
        with contextlib.suppress(BufferError):
            self.ring.close()
            if self.can is not None:
                self.can.close()
        return out


def run_child(config: ChildConfig, links: ChildLinks) -> None:
    """The spawned process's target."""
    if config.observers is not None:  # the parent's observer catalog: the same record layout and bounds
        from anklebot_hil.observers.catalog import Catalog, use

        use(Catalog.from_export(config.observers))
    # SIGTERM/SIGINT to the process group (systemd, Ctrl-C, `timeout`) reach us too: ignored, the
    # parent stops us in order through ``stop`` once its loop has ramped down. Never set a
    # multiprocessing primitive from a signal handler (issue #16: it deadlocked on the Event's lock).
    ignore_stop_signals()
    fix_mmap_threshold()  # the logger's chunk buffers go back to the kernel (io/heap.py)
    IOChild(config, links).run()
