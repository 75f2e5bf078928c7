"""``tracking``: the patient of :mod:`firmware_sim.patient` as it is, no further torque.

Passive relaxed, resistive a delayed hold-neutral PD, cooperative following the screen's reference
(feed-forward ``K_h th_ref + B_h th_ref'``, gravity compensation, a PD on the tracking error); see that
module. Parameters: ``[emulator]``'s ``muscle_delay_ms`` and ``effort_noise_nm`` only.
"""

from __future__ import annotations

from firmware_sim.patients.base import FormModel


class TrackingModel(FormModel):
    __slots__ = ()
    NAME = "tracking"
