"""What the in-process buses (:mod:`.inproc_bus`, :mod:`.shm_bus`) share: software filtering and the
sleep-polling wait of ``_recv_internal`` over a non-blocking :meth:`PolledBus._pop`."""

from __future__ import annotations

import time

import can

#: how often a waiting ``recv`` looks for a frame again (s)
POLL_S = 0.0002


class PolledBus(can.BusABC):
    """A :class:`can.BusABC` whose frames come from a non-blocking :meth:`_pop`, filtered in software.

    Subclasses set ``_open`` and ``_filtering`` (False) before ``super().__init__`` and keep their own
    fast path in ``_recv_internal``; :meth:`_wait_recv` is the rest of it."""

    _open: bool
    _filtering: bool

    def _pop(self) -> can.Message | None:
        """The next frame received, or None when none is waiting (never blocks)."""
        raise NotImplementedError

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        """``set_filters``' hook: the filters are matched in software, in :meth:`_wait_recv`."""
        self._filtering = bool(filters)

    def _wait_recv(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """The next frame passing the filters (the others are consumed and dropped) or None;
        ``timeout=0`` never waits, a longer one (None: for ever) sleep-polls every :data:`POLL_S`."""
        if not self._open:
            raise can.CanOperationError(f"{self.channel_info}: bus closed")
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            while (msg := self._pop()) is not None:
                if not self._filtering or self._matches_filters(msg):
                    return msg, True
            if deadline is not None and time.monotonic() >= deadline:
                return None, True
            time.sleep(POLL_S)
