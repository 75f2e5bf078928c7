"""The catalogue of patient forms: one module per form behind :class:`~firmware_sim.patients.base.FormModel`.

| form | module | torque |
|---|---|---|
| ``tracking`` | :mod:`.tracking` | the patient of :mod:`firmware_sim.patient` (default) |
| ``spastic`` | :mod:`.spastic` | + velocity-dependent stretch reflex with catch-and-release |
| ``clonus`` | :mod:`.clonus` | + stretch-triggered decaying 5-8 Hz contraction |
| ``tremor`` | :mod:`.tremor` | + 4-6 Hz tremor, amplitude and frequency drifting |
| ``bursts`` | :mod:`.bursts` | cooperative: random voluntary pushes instead of tracking |
| ``fatigue`` | :mod:`.fatigue` | voluntary effort x a decaying exponential |

The form and its parameters come from the profile's ``[emulator.patient]``
(:mod:`anklebot_hil.device.patient_forms`); :func:`make_form` builds its runtime model.
"""

from __future__ import annotations

import numpy as np

from anklebot_hil.device.patient_forms import Bursts, Clonus, Fatigue, Spastic, Tremor
from firmware_sim.patients.base import FormModel
from firmware_sim.patients.bursts import BurstsModel
from firmware_sim.patients.clonus import ClonusModel
from firmware_sim.patients.fatigue import FatigueModel
from firmware_sim.patients.spastic import SpasticModel
from firmware_sim.patients.tracking import TrackingModel
from firmware_sim.patients.tremor import TremorModel

__all__ = ["FormModel", "make_form"]


def make_form(cfg: object, dt: float, rng: np.random.Generator) -> FormModel:
    """The runtime model of the form ``cfg`` (``None``: ``tracking``). A form that draws random numbers
    spawns its own stream off ``rng``; spawning draws nothing from ``rng`` itself."""
    if isinstance(cfg, Spastic):
        return SpasticModel(cfg, dt)
    if isinstance(cfg, Clonus):
        return ClonusModel(cfg, dt)
    if isinstance(cfg, Tremor):
        return TremorModel(cfg, dt, rng)
    if isinstance(cfg, Bursts):
        return BurstsModel(cfg, dt, rng)
    if isinstance(cfg, Fatigue):
        return FatigueModel(cfg, dt)
    return TrackingModel()
