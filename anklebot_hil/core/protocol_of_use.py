"""The protocol of use: interaction modes, the users' impedances, the controller's options.

What a session does with the robot, as opposed to what the robot is (``device/profile.py``: actuator,
encoders, load cell, range of motion, CAN; ``core/model_params.py``: friction, gravity, inertia). The
device profile's TOML carries both
(``[users.N]``, ``[controller]``) and validates them with these models (core imports nothing outside
core).
"""

from __future__ import annotations

from enum import IntEnum

from pydantic import BaseModel, ConfigDict, Field


class Mode(IntEnum):
    """Patient interaction mode (paper Section 2.2)."""

    PASSIVE = 0
    RESISTIVE = 1
    COOPERATIVE = 2


class Strict(BaseModel):
    """No unknown keys, no silent coercion ("65536" is not 65536, "off" is not False) and finite
    numbers only: an ``inf`` limit would make its safety check unable to fire (issue #16)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


class Impedance(Strict):
    damping_nms_per_rad: float = Field(ge=0)
    stiffness_nm_per_rad: float = Field(ge=0)


class User(Strict):
    """A (synthetic) user: foot inertia, impedance per mode, foot mass and centre of mass."""

    foot_inertia_kgm2: float = Field(gt=0)
    passive: Impedance
    resistive: Impedance
    cooperative: Impedance | None = Field(default=None, description="default: mean of passive and resistive")
    mass_kg: float = Field(gt=0)
    com_m: float = Field(gt=0, le=0.3)

    def impedance(self, mode: Mode) -> Impedance:
        if mode == Mode.PASSIVE:
            return self.passive
        if mode == Mode.RESISTIVE:
            return self.resistive
        if self.cooperative is not None:
            return self.cooperative
        return Impedance(
            damping_nms_per_rad=0.5 * (self.passive.damping_nms_per_rad + self.resistive.damping_nms_per_rad),
            stiffness_nm_per_rad=0.5
            * (self.passive.stiffness_nm_per_rad + self.resistive.stiffness_nm_per_rad),
        )


class Controller(Strict):
    """Impedance controller options (Eq. 1 + optional model-based feed-forward, design notes)."""

    friction_feedforward: bool = True
    gravity_feedforward: bool = True
    friction_feedforward_fraction: float = Field(default=0.9, ge=0, le=1.0)
