"""``tremor``: a 4-6 Hz (parkinsonian rest) tremor whose amplitude and frequency drift.

Parkinsonian rest tremor beats at 4-6 Hz (Deuschl et al. 1998, MDS consensus statement on tremor); its
time series is a narrow-band oscillation whose amplitude and frequency wander (Timmer et al. 1996, a
noise-driven linear oscillator). Here:

    f(t) = clip(f_0 + n_f(t), 4, 6) Hz,    phi' = 2 pi f(t)
    A(t) = A_0 max(0, 1 + n_A(t))
    tau_tremor = A(t) sin phi

``n_f``, ``n_A``: seeded white noise low-pass filtered at ``drift_cutoff_hz`` with steady-state std
``frequency_drift_hz`` and ``amplitude_drift`` (:class:`~firmware_sim.noise.LowPassNoise`, drawn from
the patient's own stream, spawned so that the effort noise keeps its draws). Parameters: ``frequency_hz``
f_0 [4, 6] Hz (5), ``frequency_drift_hz`` [0, 0.5] Hz (0.2), ``amplitude_nm`` A_0 [0, 5] N m (1),
``amplitude_drift`` [0, 0.8] (0.3), ``drift_cutoff_hz`` [0.01, 1] Hz (0.1). Added to the tracking
patient's torque in every mode.
"""

from __future__ import annotations

import math

import numpy as np

from anklebot_hil.device.patient_forms import Tremor
from firmware_sim.noise import LowPassNoise
from firmware_sim.patients.base import FormModel

TWO_PI = 2.0 * math.pi
BAND_HZ = (4.0, 6.0)


class TremorModel(FormModel):
    __slots__ = ("_f0", "_a0", "_nf", "_na", "_k", "_phi")
    NAME = "tremor"
    INVOLUNTARY = True

    def __init__(self, cfg: Tremor, dt: float, rng: np.random.Generator) -> None:
        r_f, r_a = rng.spawn(2)
        self._nf = LowPassNoise(r_f, cfg.frequency_drift_hz, cfg.drift_cutoff_hz, dt)
        self._na = LowPassNoise(r_a, cfg.amplitude_drift, cfg.drift_cutoff_hz, dt)
        self._f0 = cfg.frequency_hz
        self._a0 = cfg.amplitude_nm
        self._k = TWO_PI * dt
        self._phi = 0.0

    def involuntary(self, theta: float, dtheta: float, mode: int) -> float:
        f = self._f0 + self._nf.next()
        f = BAND_HZ[0] if f < BAND_HZ[0] else (BAND_HZ[1] if f > BAND_HZ[1] else f)
        phi = self._phi + self._k * f
        self._phi = phi - TWO_PI if phi >= TWO_PI else phi
        g = 1.0 + self._na.next()
        return self._a0 * g * math.sin(phi) if g > 0.0 else 0.0
