"""Sum-of-sines reference trajectories (paper Eq. 2, Table 1) with a smooth ramp-in from rest."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from anklebot_hil.core.frozen import reduce_by_constructor


@dataclass(frozen=True, slots=True)
class SineComponent:
    """One term a_n sin(omega_n t + phi_n) of Eq. 2; frequency in Hz as in Table 1."""

    def __reduce__(self) -> tuple[type, tuple[Any, ...]]:  # copy/pickle, also when compiled
        return reduce_by_constructor(self)

    amplitude_rad: float
    frequency_hz: float
    phase_rad: float = 0.0

    @property
    def omega(self) -> float:
        return 2.0 * math.pi * self.frequency_hz


#: Table 1, Experiment 1: flexion-extension sine.
SINE: tuple[SineComponent, ...] = (SineComponent(0.1745, 0.25, 0.0),)
#: Table 1, Experiments 2 and 3: gait-shaped trajectory (n_d = 3). The first component's
#: f = 0.000027 Hz is effectively a constant offset; it is kept as data (design notes).
GAIT: tuple[SineComponent, ...] = (
    SineComponent(0.0909, 0.000027, 1.518),
    SineComponent(0.1472, 0.25, -0.3619),
    SineComponent(0.1214, 0.5001, 2.559),
)


class Trajectory:
    """theta_ref(t) = w(t) * sum a_n sin(omega_n t + phi_n) (Eq. 2).

    Departure from the paper: Eq. 2 starts at full amplitude, which is a step in theta_ref when a
    phase is non-zero (the gait starts at ~0.2 rad). Per the design notes the reference ramps in over
    ``ramp_s`` with w(t) = (1 - cos(pi t / ramp_s)) / 2, so theta_ref and its rate start at zero.
    """

    def __init__(self, components: tuple[SineComponent, ...], ramp_s: float = 2.0) -> None:
        if not components:
            raise ValueError("a trajectory needs at least one sine component")
        if ramp_s < 0:
            raise ValueError("ramp_s must be >= 0")
        self.components = components
        self.ramp_s = ramp_s
        self._terms = tuple((c.amplitude_rad, c.omega, c.phase_rad) for c in components)

    @property
    def omegas(self) -> tuple[float, ...]:
        """Angular frequencies omega_n (rad/s), used by the KF's sinusoidal disturbance model."""
        return tuple(w for _, w, _ in self._terms)

    def __call__(self, t: float) -> tuple[float, float]:
        """(theta_ref, dtheta_ref) at time t (s)."""
        s = 0.0
        ds = 0.0
        for a, w, p in self._terms:
            arg = w * t + p
            s += a * math.sin(arg)
            ds += a * w * math.cos(arg)
        if t <= 0.0:
            return 0.0, 0.0
        if t >= self.ramp_s:
            return s, ds
        k = math.pi / self.ramp_s
        ramp = 0.5 * (1.0 - math.cos(k * t))
        dramp = 0.5 * k * math.sin(k * t)
        return ramp * s, ramp * ds + dramp * s
