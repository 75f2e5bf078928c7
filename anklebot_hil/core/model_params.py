"""The nominal models' parameters (paper Eqs. 3-4): friction, gravity, the robot's inertia and damping.

The device profile's ``[friction]``, ``[gravity]`` and ``[robot]`` tables validate with these models;
:class:`PlantParams` is what ``core.model`` and ``core.controller`` read of a whole profile
(``device.profile.Profile`` satisfies it), so core imports nothing outside core.
"""

from __future__ import annotations

from typing import Protocol

from pydantic import Field, model_validator

from anklebot_hil.core.protocol_of_use import Controller, Strict, User


class Friction(Strict):
    """Eq. 4 parameters (paper Section 2.3)."""

    static_nm: float = Field(default=3.88, ge=0)
    coulomb_nm: float = Field(default=3.76, ge=0)
    viscous_nms_per_rad: float = Field(default=0.61, ge=0)
    stiction_velocity_rad_s: float = Field(default=0.05, gt=0)

    @model_validator(mode="after")
    def _static_ge_coulomb(self) -> Friction:
        if self.static_nm < self.coulomb_nm:
            raise ValueError("static_nm must be >= coulomb_nm")
        return self


class Gravity(Strict):
    """G(theta) = m g x_cm cos(theta). x_cm in metres (the paper's "0.05 cm" is a typo)."""

    mass_kg: float = Field(default=1.507, ge=0)
    com_m: float = Field(default=0.05, ge=0, le=0.3)
    g_m_s2: float = Field(default=9.81, gt=0)


class Robot(Strict):
    """Robot-side constants (not in the paper; design notes)."""

    inertia_kgm2: float = Field(default=0.010, gt=0)
    damping_nms_per_rad: float = Field(default=0.10, ge=0)


class ActuatorLimit(Protocol):
    """The actuator's torque clip (the device profile's ``[actuator] torque_limit_nm``)."""

    @property
    def torque_limit_nm(self) -> float: ...


class PlantParams(Protocol):
    """What the nominal models and the controller read of a device profile."""

    @property
    def robot(self) -> Robot: ...
    @property
    def friction(self) -> Friction: ...
    @property
    def gravity(self) -> Gravity: ...
    @property
    def actuator(self) -> ActuatorLimit: ...
    @property
    def controller(self) -> Controller: ...
    def user(self, user_id: int | str) -> User: ...
