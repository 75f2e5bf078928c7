"""``bursts``: voluntary pushes at random times, of random duration and amplitude, ignoring the screen.

Many patients do not follow the target: they push when they decide to. The pushes are a renewal
process of smooth pulses: Poisson onsets (a modelling choice: self-paced, unrelated to the task) and a
bell-shaped torque profile like those of point-to-point voluntary movements (Flash & Hogan 1985):

    onsets: intervals ~ Exp(mean T_i) (counted from the end of the previous push)
    push k: duration D_k ~ U(D_min, D_max), amplitude A_k ~ U(-A_max, A_max)
    tau_burst(t) = A_k sin^2(pi (t - t_k) / D_k)   during push k, else 0

When the patient is instructed to **cooperate**, this replaces the tracking torque entirely (it is
independent of the reference); passive and resistive stay the tracking patient's. The pushes run on
their own clock whatever the mode. Parameters: ``mean_interval_s`` T_i [0.5, 60] s (3),
``min_duration_s`` / ``max_duration_s`` [0.1, 5] / [0.1, 10] s (0.3 / 1.5, min <= max),
``max_amplitude_nm`` [0, 15] N m (4). Seeded: uniform draws from a stream spawned off the patient's.
"""

from __future__ import annotations

import math

import numpy as np

from anklebot_hil.device.patient_forms import Bursts
from firmware_sim.noise import Gauss
from firmware_sim.patients.base import FormModel

COOPERATIVE = 2  # Mode.COOPERATIVE


class BurstsModel(FormModel):
    __slots__ = ("_u", "_dt", "_ti", "_dmin", "_dspan", "_amax", "_wait", "_t", "_dur", "_amp")
    NAME = "bursts"
    VOLUNTARY = True

    def __init__(self, cfg: Bursts, dt: float, rng: np.random.Generator) -> None:
        self._u = Gauss(rng.spawn(1)[0], uniform=True)
        self._dt = dt
        self._ti = cfg.mean_interval_s
        self._dmin = cfg.min_duration_s
        self._dspan = cfg.max_duration_s - cfg.min_duration_s
        self._amax = cfg.max_amplitude_nm
        self._wait = -self._ti * math.log(1.0 - self._u.next())
        self._t = 0.0
        self._dur = 0.0
        self._amp = 0.0

    def voluntary(self, u: float, mode: int) -> float:
        tau = 0.0
        if self._dur > 0.0:  # in a push
            t = self._t + self._dt
            if t < self._dur:
                s = math.sin(math.pi * t / self._dur)
                tau = self._amp * s * s
                self._t = t
            else:
                self._dur = 0.0
                self._wait = -self._ti * math.log(1.0 - self._u.next())
        else:
            w = self._wait - self._dt
            self._wait = w
            if w <= 0.0:
                self._dur = self._dmin + self._dspan * self._u.next()
                self._amp = self._amax * (2.0 * self._u.next() - 1.0)
                self._t = 0.0
        return tau if mode == COOPERATIVE else u
