"""``fatigue``: the tracking patient whose voluntary effort decays over the session.

Under repeated submaximal contractions the force a muscle can produce declines roughly exponentially
towards a residual capacity (Ma et al. 2009, "A new simple dynamic muscle fatigue model"; the
three-compartment model of Xia & Frey Law 2008 reduces to this first-order decay at constant demand):

    e(t) = r + (1 - r) exp(-t / tau_f),     u_fatigued = e(t) u_tracking

``t``: time since the emulator started. Applied to the intended torque (resistive and cooperative; the
passive patient intends none) before the muscle delay. Parameters: ``time_constant_s`` tau_f
[5, 3600] s (60), ``residual_effort`` r [0, 1] (0.3). No randomness.
"""

from __future__ import annotations

import math

from anklebot_hil.device.patient_forms import Fatigue
from firmware_sim.patients.base import FormModel


class FatigueModel(FormModel):
    __slots__ = ("_r", "_q", "_d", "effort")
    NAME = "fatigue"
    VOLUNTARY = True

    def __init__(self, cfg: Fatigue, dt: float) -> None:
        self._r = cfg.residual_effort
        self._q = math.exp(-dt / cfg.time_constant_s)
        self._d = 1.0
        self.effort = 1.0  # e(t) of the last call

    def voluntary(self, u: float, mode: int) -> float:
        e = self._r + (1.0 - self._r) * self._d
        self._d *= self._q
        self.effort = e
        return e * u
