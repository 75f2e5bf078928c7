"""The one interface every patient form implements (:class:`FormModel`).

The :class:`~firmware_sim.patient.Patient` keeps what every form shares: the three instructed modes and
their foot impedance, the muscle delay line, the effort noise and the ``max_torque_nm`` cap. A form
changes the active torque through two hooks, called once per period (the emulator's 2 kHz tick), each
float-only with its state preallocated:

* ``voluntary(u, mode)``: the intended torque ``u`` the patient computes now (before the muscle delay)
  -> the one the form intends instead (fatigue scales it, bursts replace it when cooperating);
* ``involuntary(theta, dtheta, mode)``: a torque the patient does not intend (reflex, clonus, tremor),
  added after the muscle delay; the sum is capped at ``max_torque_nm``.

``VOLUNTARY`` / ``INVOLUNTARY`` say which hook the form has; the patient calls no other (the
``tracking`` form has neither, so its torque is computed by exactly today's operations).
"""

from __future__ import annotations


class FormModel:
    """A patient form's runtime model (identity hooks)."""

    __slots__ = ()
    NAME: str = "tracking"
    VOLUNTARY: bool = False
    INVOLUNTARY: bool = False

    def voluntary(self, u: float, mode: int) -> float:
        return u

    def involuntary(self, theta: float, dtheta: float, mode: int) -> float:
        return 0.0


class DelayLine:
    """A fixed delay of ``n >= 1`` samples in a preallocated ring (the reflex loop's latency)."""

    __slots__ = ("_buf", "_i", "_n")

    def __init__(self, delay_s: float, dt: float) -> None:
        self._n = max(1, round(delay_s / dt))
        self._buf = [0.0] * self._n
        self._i = 0

    def push(self, x: float) -> float:
        """Store ``x``; return the value pushed ``n`` samples ago (0 before that)."""
        i = self._i
        y = self._buf[i]
        self._buf[i] = x
        self._i = i + 1 if i + 1 < self._n else 0
        return y
