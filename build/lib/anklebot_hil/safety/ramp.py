"""Shutdown ramp (SIGTERM): fade the commanded torque to zero over ``ramp_s``, then disable.

The ramp scales the controller's request by a factor falling linearly from 1 to 0, so the
impedance controller keeps acting (and keeps the ankle supported) while its authority fades,
rather than freezing the last torque. The scaled request still goes through
:meth:`Supervisor.evaluate`, so every limit and stop applies during the ramp.

Per cycle in the loop::

    tau_req = ramp.step(controller_tau)   # 1.0 * tau while IDLE
    inp.tau_requested = tau_req
    d = supervisor.evaluate(inp)
    send(d.tau_out, d.motor_enable and ramp.motor_enable)
    if ramp.done: exit the loop (after sending the disabling command)
"""

from __future__ import annotations

IDLE = 0
RAMPING = 1
DONE = 2


def ramp_factor(elapsed_s: float, ramp_s: float) -> float:
    """Linear fade: 1 at ``elapsed_s <= 0``, 0 at ``elapsed_s >= ramp_s`` (0 at once if ``ramp_s <= 0``)."""
    if not ramp_s > 0.0:
        return 0.0
    if elapsed_s <= 0.0:
        return 1.0
    f = 1.0 - elapsed_s / ramp_s
    return f if f > 0.0 else 0.0


class ShutdownRamp:
    """State machine IDLE -> RAMPING -> DONE, advanced once per cycle by :meth:`step`.

    The k-th cycle after :meth:`start` requests ``(1 - k / N) * tau`` with ``N = round(ramp_s / ts)``;
    at ``k = N`` (``ramp_s`` after the start) it requests 0 and ``motor_enable`` becomes False.
    """

    __slots__ = ("ts", "ramp_s", "n_ramp", "state", "n", "factor", "motor_enable")

    def __init__(self, ts: float, ramp_s: float) -> None:
        if not ts > 0.0:
            raise ValueError(f"ts must be > 0, got {ts!r}")
        if not ramp_s >= 0.0:
            raise ValueError(f"ramp_s must be >= 0, got {ramp_s!r}")
        self.ts = float(ts)
        self.ramp_s = float(ramp_s)
        self.n_ramp = round(self.ramp_s / self.ts)  # cycles to zero (integer: no float drift)
        self.state = IDLE
        self.n = 0  # cycles since start()
        self.factor = 1.0
        self.motor_enable = True

    @property
    def done(self) -> bool:
        return self.state == DONE

    @property
    def active(self) -> bool:
        return self.state != IDLE

    def start(self) -> None:
        """Begin the ramp (idempotent: a second SIGTERM does not restart it)."""
        if self.state == IDLE:
            self.state = RAMPING
            self.n = 0

    def abort(self) -> None:
        """Skip to DONE: zero torque and motor disabled from the next :meth:`step`."""
        self.state = DONE
        self.factor = 0.0
        self.motor_enable = False

    def step(self, tau_req: float) -> float:
        """The torque to request this cycle; updates ``factor``, ``motor_enable`` and ``state``."""
        state = self.state
        if state == IDLE:
            return tau_req
        if state == RAMPING:
            self.n += 1
            f = 1.0 - self.n / self.n_ramp if self.n < self.n_ramp else 0.0
            self.factor = f
            if f > 0.0:
                return f * tau_req
            self.state = DONE
        self.factor = 0.0
        self.motor_enable = False
        return 0.0
