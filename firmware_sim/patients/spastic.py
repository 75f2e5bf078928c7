"""``spastic``: velocity-dependent stretch reflex of the plantarflexors, with catch-and-release.

Lance (1980) defines spasticity as "a velocity-dependent increase in tonic stretch reflexes"; the
reflex appears above a stretch-velocity threshold (Levin & Feldman 1994; Jobin & Levin 2000) and is
clinically seen as a *catch* when the ankle is dorsiflexed fast, followed by a release (Tardieu scale,
Boyd & Graham 1999). The reflex is modelled as a delayed velocity feedback of the stretched muscle, as in
the system-identification models of the spastic ankle (de Vlugt et al. 2010):

    drive(t) = k_s * max(0, th'(t - d) - v_th)          (th' > 0: dorsiflexion, stretching the plantarflexors)
    y' = (drive - y) / tau_on   while drive > y          (catch: the contraction builds)
    y' = (drive - y) / tau_rel  otherwise                (release once the stretch slows)
    tau_reflex = -y                                       (plantarflexing)

Parameters (``[emulator.patient]``, ranges validated at load): ``velocity_threshold_rad_s`` v_th
[0.05, 3] rad/s (0.2), ``reflex_gain_nms_rad`` k_s [0, 20] N m s/rad (6), ``reflex_delay_ms`` d [20, 100]
ms (40), ``catch_onset_ms`` tau_on [1, 100] ms (15), ``release_ms`` tau_rel [20, 2000] ms (250). At a
constant stretch velocity v the reflex settles at ``-k_s (v - v_th)`` above the threshold and is exactly
zero below it. Added to the tracking patient's torque in every mode (a spastic patient is spastic when
asked to relax too: that is what ``identify``'s passive trials meet); no randomness.
"""

from __future__ import annotations

import math

from anklebot_hil.device.patient_forms import Spastic
from firmware_sim.patients.base import DelayLine, FormModel


class SpasticModel(FormModel):
    __slots__ = ("_delay", "_vth", "_k", "_a_on", "_a_rel", "_y")
    NAME = "spastic"
    INVOLUNTARY = True

    def __init__(self, cfg: Spastic, dt: float) -> None:
        self._delay = DelayLine(cfg.reflex_delay_ms * 1e-3, dt)
        self._vth = cfg.velocity_threshold_rad_s
        self._k = cfg.reflex_gain_nms_rad
        self._a_on = 1.0 - math.exp(-dt / (cfg.catch_onset_ms * 1e-3))
        self._a_rel = 1.0 - math.exp(-dt / (cfg.release_ms * 1e-3))
        self._y = 0.0

    def involuntary(self, theta: float, dtheta: float, mode: int) -> float:
        x = self._delay.push(dtheta) - self._vth
        drive = self._k * x if x > 0.0 else 0.0
        y = self._y
        y += (drive - y) * (self._a_on if drive > y else self._a_rel)
        self._y = y
        return -y
