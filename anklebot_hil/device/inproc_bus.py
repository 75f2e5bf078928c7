"""A zero-copy in-process CAN link: two python-can buses joined back to back (emulator <-> daemon).

python-can's ``virtual`` interface deep-copies every :class:`can.Message` per receiver and passes it
through a locked :class:`queue.Queue`: ~10 µs per frame on a slow host, 4-5 frames per 500 µs cycle.
:class:`InprocBus` hands the sender's ``Message`` object itself to the peer's :class:`collections.deque`
(``append``/``popleft`` are atomic under the GIL, so no lock). It is a :class:`can.BusABC`, so the same
``Daemon`` and ``Firmware`` code runs on it, on ``virtual`` and on ``socketcan``.

Contract (why zero-copy is safe here): a receiver must not modify a received message, and a sender
that reuses a ``Message`` object must not change it before the peer has read it. In lockstep the
clock orders the two sides (the firmware drains the bus every tick, before the daemon sends again);
the daemon rotates a small pool of preallocated messages (see ``DbcHardware._send``), so a peer may lag
a few frames. Unlike ``virtual``, ``timestamp``/``channel``/``is_rx`` of a message are not rewritten
(nothing in the loop reads them). A bounded receive queue turns a peer that stopped reading into a
``CanOperationError`` on send (counted by the daemon), not unbounded memory.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import can

from anklebot_hil.device.polled_bus import PolledBus

DEFAULT_RX_CAPACITY = 4096


class InprocBus(PolledBus):
    """One end of an in-process link; create both ends with :func:`inproc_pair`."""

    def __init__(
        self,
        channel: str = "inproc",
        can_filters: can.typechecking.CanFilters | None = None,
        rx_capacity: int = DEFAULT_RX_CAPACITY,
        **kwargs: Any,
    ) -> None:
        self.channel_info = f"inproc {channel}"
        self.channel = channel
        self.rx: deque[can.Message] = deque()
        self.rx_capacity = rx_capacity
        self._peer_rx: deque[can.Message] | None = None
        self._open = True
        self._filtering = False  # set by _apply_filters (python-can's set_filters hook)
        super().__init__(channel, can_filters=can_filters, **kwargs)

    def connect(self, peer: InprocBus) -> None:
        """Frames sent on this end are received by ``peer`` (and only by it)."""
        self._peer_rx = peer.rx
        self._peer_capacity = peer.rx_capacity

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        rx = self._peer_rx
        if not self._open or rx is None:
            raise can.CanOperationError(f"{self.channel_info}: bus closed or not connected")
        if len(rx) >= self._peer_capacity:
            raise can.CanOperationError(f"{self.channel_info}: peer receive queue full")
        rx.append(msg)

    def _pop(self) -> can.Message | None:
        rx = self.rx
        return rx.popleft() if rx else None

    def poll(self) -> can.Message | None:
        """The next frame passing the filters, or None, never waiting: ``recv(0)`` without python-can's
        per-call timestamp and log call (the loop's drain calls it several times a cycle)."""
        rx = self.rx
        if self._open and not self._filtering:
            return rx.popleft() if rx else None
        return self._recv_internal(0.0)[0]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """Non-blocking for ``timeout=0`` (the loop's case); otherwise polls until ``timeout``.
        Frames not passing the filters are consumed and dropped here (so ``recv(0)`` returns the
        first matching frame waiting, not None after the first non-matching one)."""
        rx = self.rx
        if self._open and not self._filtering:  # the hot path: one popleft, no lock, no copy
            if rx:
                return rx.popleft(), True
            if timeout == 0.0:  # the drain's last call: nothing waiting
                return None, True
        return self._wait_recv(timeout)

    def shutdown(self) -> None:
        self._open = False
        self.rx.clear()
        super().shutdown()


def inproc_pair(
    channel: str = "inproc", rx_capacity: int = DEFAULT_RX_CAPACITY
) -> tuple[InprocBus, InprocBus]:
    """Two connected ends ``(a, b)``: what ``a`` sends ``b`` receives, and back."""
    a = InprocBus(f"{channel}:a", rx_capacity=rx_capacity)
    b = InprocBus(f"{channel}:b", rx_capacity=rx_capacity)
    a.connect(b)
    b.connect(a)
    return a, b
