"""Everything that leaves the loop: MCAP log and Zenoh streaming/commands, in one I/O process.

Built before the daemon (it provides the ring, the CAN log and the command inbox the daemon writes
to), attached to the daemon once it exists (status snapshots and command relay), closed at the end.
Without a log and without Zenoh it is just an in-process ring (tests, the study).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

from anklebot_hil.commands.inbox import CommandInbox
from anklebot_hil.core.record import RecordRing
from anklebot_hil.observers.catalog import Catalog
from anklebot_hil.safety import MASK_NAMES


class Outputs:
    def __init__(
        self,
        *,
        device_id: str,
        log_dir: Path | None = None,
        metadata: dict[str, str] | None = None,
        zenoh_config: Path | str | None = None,
        zenoh: bool = False,
        batch_ms: float = 10.0,
        ring_capacity: int = 1 << 16,
        startup_grace_s: float = 1.5,
        log_layout: str = "columns",
        catalog: Catalog | None = None,
    ) -> None:
        """``log_layout``: the MCAP layout (``"columns"``; ``"json"``: the older per-cycle layout);
        ``catalog``: the daemon's observer catalog (default: the one in force)."""
        self.device_id = device_id
        self.inbox: CommandInbox | None = CommandInbox() if zenoh else None
        self.io = None
        self._stop = threading.Event()
        self._forwarder: threading.Thread | None = None
        self._status_of: Callable[[], dict] | None = None
        self._daemon = None  # set between a deferred attach() and finish_attach()
        if log_dir is not None or zenoh:
            from anklebot_hil.io.io_process import IOProcess

            self.io = IOProcess(
                log={"dir": log_dir, "device_id": device_id, "metadata": metadata or {}, "layout": log_layout}
                if log_dir
                else None,
                zenoh={
                    "device_id": device_id,
                    "config": zenoh_config,
                    "batch_s": batch_ms / 1000.0,
                    "startup_grace_s": startup_grace_s,
                }
                if zenoh
                else None,
                flag_names=MASK_NAMES,
                ring_capacity=ring_capacity,
                catalog=catalog,
            )
            self.io.start()  # the child imports and opens Zenoh while the daemon is being built
            self.ring: RecordRing = self.io.ring
            self.can = self.io.can
        else:
            self.ring = RecordRing(ring_capacity)
            self.can = None

    def attach(self, daemon, wait: bool = True) -> None:  # noqa: ANN001 - anklebot_hil.loop.daemon.Daemon
        """Wait for the I/O process; relay commands to the daemon's inbox and send status snapshots.

        ``wait=False`` (lockstep without Zenoh: no command can arrive, and lockstep waits for the
        logger anyway) lets the loop start while the child is still importing; rows wait in the shared
        ring and the child logs them from the first. :meth:`finish_attach` completes it (each block;
        it blocks once the ring is a quarter full, and at close)."""
        if self.io is None:
            return
        self._daemon = daemon
        if wait or self.inbox is not None or self.io.started():
            self.finish_attach(block=True)

    def finish_attach(self, block: bool) -> None:
        """Complete a deferred :meth:`attach` (``block``: wait for the child; else only if it is up)."""
        daemon = self._daemon
        if daemon is None or self.io is None or not (block or self.io.started()):
            return
        self._daemon = None
        self.io.wait_started()
        daemon.log_health = self.io.log_health  # LOG_WRITE_FAILED, status "log"
        self._status_of = daemon.status  # the final snapshot goes into the MCAP at close
        if self.inbox is not None:
            self.io.serve(self.inbox, daemon.status)
            self._forwarder = threading.Thread(target=self._forward_audit, name="audit-forward", daemon=True)
            self._forwarder.start()

    def _forward_audit(self) -> None:
        assert self.inbox is not None and self.io is not None
        audit = self.inbox.audit
        while not self._stop.wait(0.05):
            while audit:
                self.io.operator(audit.popleft())

    def readers_behind(self) -> int:
        """Rows the slowest consumer still has to read (for lockstep back-pressure)."""
        return self.ring.head - self.ring.consumer_tail if self.io is not None else 0  # type: ignore[attr-defined]

    def wait_caught_up(self, max_behind: int, timeout_s: float = 10.0) -> None:
        """Lockstep runs faster than real time: let the consumers keep up instead of dropping rows."""
        self.finish_attach(block=self.readers_behind() > self.ring.capacity // 4)
        deadline = time.monotonic() + timeout_s
        while self.readers_behind() > max_behind and time.monotonic() < deadline:
            time.sleep(0.001)

    def close(self) -> dict:
        """Finish the log, stop streaming; returns {"mcap": path, "mcap_stats": ..., "zenoh": stats}."""
        try:
            self.finish_attach(block=True)
        except RuntimeError as exc:  # the child never came up (wait_started has closed it): say why
            return {"error": str(exc)}
        self._stop.set()
        if self._forwarder is not None:
            self._forwarder.join(1.0)
            assert self.inbox is not None and self.io is not None
            while self.inbox.audit:
                self.io.operator(self.inbox.audit.popleft())
        final: dict | None = None
        if self._status_of is not None:
            try:
                final = self._status_of()
            except Exception as exc:  # noqa: BLE001 - a status failure must not lose the log
                final = {"error": f"status() failed at close: {exc!r}"}
        out = self.io.close(final_status=final) if self.io is not None else {}
        failed = out.get("mcap_stats", {}).get("write_failed")
        if failed and "error" not in out:  # disk full / I/O error: the run went on, the log did not
            n = out["mcap_stats"].get("rows_not_logged", 0)
            out["error"] = (
                f"log {out.get('mcap')} stopped early ({failed}); {n} cycles not logged; "
                f"finish it with `anklebot-hil recover {out.get('mcap')}`"
            )
        return out
