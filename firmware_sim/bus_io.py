"""Non-blocking bus access shared by the emulated devices: a failed send is counted, never raised."""

from __future__ import annotations

import can

BUS_ERRORS = (can.CanError, OSError, ValueError)


def send(bus: can.BusABC, msg: can.Message, counters: dict[str, int]) -> None:
    """Send ``msg`` without blocking; a bus error counts ``tx_error`` in ``counters``."""
    try:
        bus.send(msg, timeout=0.0)
    except BUS_ERRORS:
        counters["tx_error"] = counters.get("tx_error", 0) + 1


def discard_pending(bus: can.BusABC) -> int:
    """Receive and drop every frame queued on ``bus`` (up to a bus error); how many."""
    n = 0
    while True:
        try:
            m = bus.recv(timeout=0.0)
        except BUS_ERRORS:
            return n
        if m is None:
            return n
        n += 1
