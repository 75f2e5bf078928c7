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

The child (:class:`~anklebot_hil.io.io_child.IOChild`, built from one
:class:`~anklebot_hil.io.io_child.ChildConfig`) finishes the MCAP file (summary + index) and
undeclares its liveliness token when asked, on SIGTERM, or when its parent dies (even by SIGKILL:
rows already in shared memory are still written). Chunks are flushed at least every 0.5 s, so killing
both processes loses at most ~1 s.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import threading
import time
from collections.abc import Callable
from multiprocessing.queues import Queue
from pathlib import Path

from anklebot_hil.commands.inbox import CommandInbox
from anklebot_hil.io.io_child import ChildConfig, ChildLinks, CommandItem, SharedWord, run_child
from anklebot_hil.io.shm import SharedCanLog, SharedClaimTable, SharedRecordRing
from anklebot_hil.observers.catalog import Catalog, current, use
from anklebot_hil.process.signals import stop_signals_blocked

_CTX = mp.get_context("spawn")  # never fork a process that runs zenoh / python-can threads
#: Bound on the wait for the child to finish the MCAP file at shutdown (s); systemd's
#: TimeoutStopSec=10s covers the shutdown ramp (0.5 s) plus this.
CLOSE_TIMEOUT_S = 8.0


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
        catalog: Catalog | None = None,
    ) -> None:
        """``log``: {dir, device_id, metadata}; ``zenoh``: {device_id, config, batch_s}; either may be
        None. ``catalog``: the observer catalog of the daemon (default: the one in force), put in
        force here before the ring is sized and passed to the child as plain data."""
        if catalog is not None:
            use(catalog)
        self.ring = SharedRecordRing(ring_capacity)
        self.can = SharedCanLog(can_capacity) if log is not None else None
        # what the loop did with each gate command (commands/gate.py): the loop writes, the gate reads
        self.claims = SharedClaimTable() if zenoh is not None else None
        self.links = ChildLinks(
            stop=_CTX.Event(),
            replies=_CTX.Queue(),
            audit=_CTX.Queue(),
            status=_CTX.Queue(),
            cmd=_CTX.Queue(),
            cmd_stop=_CTX.Queue(),
            cmd_reply=_CTX.Queue(),
            # 1 once the child's logger cannot write (disk full / I/O error): a shared int, no lock
            # (one writer; the loop reads it every cycle for LOG_WRITE_FAILED)
            log_health=_CTX.Value("i", 0, lock=False),
        )
        self.log_health: SharedWord = self.links.log_health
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
        config = ChildConfig(
            ring_name=self.ring.name,
            ring_capacity=ring_capacity,
            can_name=self.can.name if self.can is not None else "",
            can_capacity=can_capacity,
            log=log,
            zen=zenoh,
            flag_names=dict(flag_names or {}),
            observers=current().export(),
            claims_name=self.claims.name if self.claims is not None else "",
            claims_slots=self.claims.slots if self.claims is not None else 0,
        )
        self.proc = _CTX.Process(
            target=run_child, args=(config, self.links), name="anklebot-io", daemon=False
        )

    def start(self) -> None:
        """Launch the child (its imports take a second or two); :meth:`wait_started` before the loop."""
        with stop_signals_blocked():  # the child inherits the mask until it ignores them itself
            self.proc.start()

    def wait_started(self, timeout_s: float = 60.0) -> Path | None:
        if self._started:
            return self.mcap_path
        try:
            _, path = self.links.replies.get(timeout=timeout_s)[:2]
        except Exception as exc:
            self.close(timeout_s=2.0)
            raise RuntimeError(f"I/O process did not start: {exc!r}") from exc
        self._started = True
        self.mcap_path = Path(path) if path else None
        return self.mcap_path

    def started(self) -> bool:
        """True once the child has reported that it is up (never blocks; :meth:`wait_started` then
        returns at once)."""
        if not self._started and not self.links.replies.empty():
            self.wait_started()
        return self._started

    def serve(self, inbox: CommandInbox, status: Callable[[], dict], status_period_s: float = 0.5) -> None:
        """Parent side: relay commands to ``inbox`` (the loop polls it) and send ``status()`` snapshots."""

        links = self.links

        def relay(q: Queue[CommandItem | None] = links.cmd) -> None:
            put = links.cmd_reply.put
            claims = self.claims
            while (item := q.get()) is not None:
                k, verb, payload, apply_by = item  # apply_by: the gate's deadline (commands/gate.py)

                def answer(rep: dict, k: int = k) -> None:
                    put((k, rep))

                now = inbox.submit_async(verb, payload, apply_by, answer, claims=claims, k=k)
                if now is not None:  # rejected or expired before it reached the loop
                    put((k, now))

        def relay_stop() -> None:
            relay(links.cmd_stop)

        def snapshots() -> None:
            while not self._quit.wait(status_period_s):
                with contextlib.suppress(Exception):  # a status failure must not stop the relay
                    self.links.status.put(status())

        for fn, name in ((relay, "io-commands"), (relay_stop, "io-stop-commands"), (snapshots, "io-status")):
            th = threading.Thread(target=fn, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        self.links.status.put(status())

    def operator(self, event: tuple) -> None:
        """Forward one command audit entry (t_s, verb, args, reply) to the MCAP /operator channel."""
        self.links.audit.put(event)

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S, final_status: dict | None = None) -> dict:
        """Ask the child to finish (publisher stats, MCAP file); wait at most ``timeout_s``; release
        shared memory. If the child does not report closing in time it is killed (it ignores SIGTERM)
        and ``result["error"]`` says so: the MCAP file is then unfinished but recoverable.
        ``final_status``: the daemon's last status (every counter), written into the MCAP metadata."""
        self._quit.set()
        if final_status is not None:
            self.links.status.put(final_status)
        self.links.status.put(None)  # the child's status pump ends after the last snapshot
        if self.proc.is_alive():
            self.links.stop.set()
            deadline = time.monotonic() + timeout_s
            try:
                msg = self.links.replies.get(timeout=timeout_s)
                if msg[0] == "started":
                    msg = self.links.replies.get(timeout=max(0.1, deadline - time.monotonic()))
                if msg[0] == "closed":
                    self.result = msg[1]
            except Exception:  # noqa: BLE001 - report below
                self.result = {
                    "error": f"I/O process did not report closing within {timeout_s:g} s; stopped without it"
                    + (f" (log {self.mcap_path} is unfinished: recover it)" if self.mcap_path else "")
                }
            lk = self.links
            for q in (lk.audit, lk.status, lk.cmd, lk.cmd_reply, lk.cmd_stop):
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
