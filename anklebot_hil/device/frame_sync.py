"""Wait for one frame id on a CAN bus without taking frames from the node's own receive socket.

A second python-can bus on the same interface and channel, filtered in the kernel (SocketCAN) or in
python-can (other backends) to one frame id, so every frame still reaches the main socket. Used to
pace two nodes off each other's frames (the daemon's ``firmware`` clock; the emulator's ``--paced``
mode): the daemon starts a cycle when the firmware's last sensor frame of a tick is on the bus, the
paced emulator starts a tick when the daemon's MOTOR_CMD is.
"""

from __future__ import annotations

from typing import Any

import can


class FrameSync:
    """``wait(timeout)``: True once a frame with ``arb_id`` arrived (queued ones are consumed too)."""

    def __init__(self, interface: str, channel: str, arb_id: int, **bus_kwargs: Any) -> None:
        self.arb_id = arb_id
        self.bus = can.Bus(
            interface=interface,
            channel=channel,
            can_filters=[{"can_id": arb_id, "can_mask": 0x7FF, "extended": False}],
            **bus_kwargs,
        )
        self.timeouts = 0
        self.skipped = 0  # frames that arrived while nobody waited (the waiting side fell behind)

    def flush(self) -> None:
        """Forget frames queued so far (start-up backlog)."""
        while self.bus.recv(timeout=0.0) is not None:
            pass

    def wait(self, timeout_s: float) -> bool:
        # can_filters: BusABC.recv returns only arb_id (in the kernel or in python-can)
        if self.bus.recv(timeout=timeout_s) is None:
            self.timeouts += 1
            return False
        recv = self.bus.recv
        while recv(timeout=0.0) is not None:
            self.skipped += 1
        return True

    def close(self) -> None:
        self.bus.shutdown()
