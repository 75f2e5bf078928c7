"""Nominal ankle/robot models (paper Eqs. 3-4) used by the controller and the observers.

Pure, float-only code: nothing here knows about CAN, Zenoh or files.

Two nominal models (design notes, "Observers"):

* **interaction** - robot only: ``I_r th'' + B_r th' + tau_f(th') = tau_r + d`` with ``d = tau_int``,
  what the AFO load cell measures. No stiffness, no gravity.
* **active** - the paper's lumped Eq. 3:
  ``I_hr th'' + B_hr th' + K_hr th + G(th) + tau_f(th') = tau_r + d`` with ``d = tau_a``, the
  patient's active torque.

Every disturbance ``d`` is signed "positive = torque acting on the robot in +theta".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

from anklebot_hil.core.frozen import reduce_by_constructor
from anklebot_hil.core.model_params import Friction, PlantParams
from anklebot_hil.core.protocol_of_use import Mode

ModelKind = Literal["interaction", "active"]


def sign(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


def friction_eq4(dtheta: float, tau_applied: float, f: Friction) -> float:
    """Eq. 4, read as in the design notes.

    ``|th'| <= delta`` and ``|tau| < tau_s``: stuck, friction balances the applied torque;
    ``|th'| <= delta`` and ``|tau| >= tau_s``: breakaway, ``tau_c sgn(tau)``;
    otherwise ``tau_c sgn(th') + tau_v th'``.

    Departure from the paper: Eq. 4 prints ``tau_s`` (a constant) for the stuck case and
    ``sgn(th')`` at breakaway, which would give a friction torque with no sign or a zero one;
    the design notes settle it as implemented here. ``tau_applied`` is the torque the model knows
    (``tau_r`` for the observers).
    """
    return eq4(
        dtheta, tau_applied, f.static_nm, f.coulomb_nm, f.viscous_nms_per_rad, f.stiction_velocity_rad_s
    )


def eq4(dtheta: float, tau: float, static: float, coulomb: float, viscous: float, delta: float) -> float:
    """Eq. 4 on plain floats (the observers' hot path); see :func:`friction_eq4`."""
    if abs(dtheta) <= delta:
        if abs(tau) < static:
            return tau
        return coulomb * (1.0 if tau > 0.0 else (-1.0 if tau < 0.0 else 0.0))
    return coulomb * (1.0 if dtheta > 0.0 else -1.0) + viscous * dtheta


@dataclass(frozen=True, slots=True)
class NominalModel:
    """``I th'' + B th' + K th + G(th) + tau_f(th') = tau_r + d`` (Eq. 3 / robot-only variant)."""

    def __reduce__(self) -> tuple[type, tuple[Any, ...]]:  # copy/pickle, also when compiled
        return reduce_by_constructor(self)

    kind: ModelKind
    inertia: float
    damping: float
    stiffness: float
    gravity_mgx: float  # m g x_cm (N m); 0 for the interaction model
    friction: Friction

    def friction_torque(self, dtheta: float, tau_r: float) -> float:
        return friction_eq4(dtheta, tau_r, self.friction)

    def gravity_torque(self, theta: float) -> float:
        """G(theta) = m g x_cm cos(theta), on the left-hand side of Eq. 3."""
        return self.gravity_mgx * math.cos(theta) if self.gravity_mgx else 0.0

    def known_torque(self, theta: float, dtheta: float, tau_r: float) -> float:
        """tau_bar = tau_r - B th' - K th - G(th) - tau_f(th') (paper Section 2.4.3)."""
        return (
            tau_r
            - self.damping * dtheta
            - self.stiffness * theta
            - self.gravity_torque(theta)
            - self.friction_torque(dtheta, tau_r)
        )


def interaction_model(profile: PlantParams) -> NominalModel:
    """Robot-only nominal model; its disturbance is the load-cell torque tau_int."""
    return NominalModel(
        kind="interaction",
        inertia=profile.robot.inertia_kgm2,
        damping=profile.robot.damping_nms_per_rad,
        stiffness=0.0,
        gravity_mgx=0.0,
        friction=profile.friction,
    )


def active_model(profile: PlantParams, user_id: int | str, mode: Mode) -> NominalModel:
    """Lumped Eq. 3 model of robot + the user's foot in ``mode``; its disturbance is tau_a.

    Gravity uses the profile's averaged nominal m and x_cm (paper Section 2.3), not the user's own.
    """
    user = profile.user(user_id)
    imp = user.impedance(mode)
    g = profile.gravity
    return NominalModel(
        kind="active",
        inertia=profile.robot.inertia_kgm2 + user.foot_inertia_kgm2,
        damping=profile.robot.damping_nms_per_rad + imp.damping_nms_per_rad,
        stiffness=imp.stiffness_nm_per_rad,
        gravity_mgx=g.mass_kg * g.g_m_s2 * g.com_m,
        friction=profile.friction,
    )
