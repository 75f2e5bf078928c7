"""``clonus``: a stretch-triggered, decaying 5-8 Hz rhythmic contraction of the plantarflexors.

Ankle clonus is a self-sustained oscillation of the stretch-reflex loop, set off by a brisk stretch of
the triceps surae, at 5-8 Hz (Hidler & Rymer 1999; Beres-Jones et al. 2003). Here the net ankle torque
oscillates about its tonic level, starting with a plantarflexing half-beat (the stretched muscle's
reflex), and its envelope decays:

    trigger: th'(t - d) > v_trig and the previous train has faded below 10 %  ->  A = A_0, phi = 0
    phi' = 2 pi f,   A' = -A / tau_d
    tau_clonus = -A sin phi

Parameters (``[emulator.patient]``): ``frequency_hz`` f [5, 8] Hz (6), ``amplitude_nm`` A_0 [0, 10] N m
(2), ``decay_s`` tau_d [0.1, 10] s (1), ``trigger_velocity_rad_s`` v_trig [0.05, 3] rad/s (0.25),
``reflex_delay_ms`` d [20, 100] ms (40). The spectrum of ``tau_clonus`` peaks at f. Added
to the tracking patient's torque in every mode; no randomness.
"""

from __future__ import annotations

import math

from anklebot_hil.device.patient_forms import Clonus
from firmware_sim.patients.base import DelayLine, FormModel

TWO_PI = 2.0 * math.pi


class ClonusModel(FormModel):
    __slots__ = ("_delay", "_vtrig", "_a0", "_rearm", "_decay", "_dphi", "_a", "_phi")
    NAME = "clonus"
    INVOLUNTARY = True

    def __init__(self, cfg: Clonus, dt: float) -> None:
        self._delay = DelayLine(cfg.reflex_delay_ms * 1e-3, dt)
        self._vtrig = cfg.trigger_velocity_rad_s
        self._a0 = cfg.amplitude_nm
        self._rearm = 0.1 * cfg.amplitude_nm
        self._decay = math.exp(-dt / cfg.decay_s)
        self._dphi = TWO_PI * cfg.frequency_hz * dt
        self._a = 0.0
        self._phi = 0.0

    def involuntary(self, theta: float, dtheta: float, mode: int) -> float:
        if self._delay.push(dtheta) > self._vtrig and self._a <= self._rearm:
            self._a = self._a0
            self._phi = 0.0
        a = self._a
        if a == 0.0:
            return 0.0
        phi = self._phi + self._dphi
        self._phi = phi - TWO_PI if phi >= TWO_PI else phi
        self._a = a * self._decay
        return -a * math.sin(phi)
