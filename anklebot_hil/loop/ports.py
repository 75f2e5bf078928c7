"""The daemon's ports besides the hardware: where raw frames go, the in-process emulator's sim link
and the identification hook (typing protocols; :class:`~anklebot_hil.loop.daemon.Daemon` takes them)."""

from __future__ import annotations

from typing import Protocol


class CanLog(Protocol):
    """Where raw frames go for the log (``io.ports.CanFrameLog`` or ``shm.SharedCanLog``), for the
    hardware implementations that have frames (:class:`~anklebot_hil.device.hardware.HardwareSetup`)."""

    def log_rx(self, t: float, arb_id: int, data: bytes | bytearray) -> None: ...

    def log_tx(self, t: float, arb_id: int, data: bytes) -> None: ...


class SimLink(Protocol):
    """In-process stand-in for the emulator's sim channel (ground truth in, display out).

    Never read for control: the truth only goes into the record for evaluation.
    """

    def truth_sample(self) -> tuple[float, float, float, float]:
        """``(theta, dtheta, tau_int, tau_a)`` of the plant now (what the sim bus would carry)."""
        ...

    def display(self, theta_ref: float, mode: int) -> None: ...


class CommandSource(Protocol):
    """Optional hook the cycle consults after the impedance controller (identification, app/identify.py).

    ``command(te, theta, dtheta, tau_req, tau_ff) -> (tau_req, tau_ff)``: replace the controller's request
    (open-loop torque mode) or add to it (perturbation); float-only, no allocation. The result still goes
    through the shutdown ramp and the safety supervisor like any request.
    """

    def command(
        self, te: float, theta: float, dtheta: float, tau_req: float, tau_ff: float
    ) -> tuple[float, float]: ...
