"""Device profiles: the robot, its sensors, the users' impedances and the emulator's settings.

A profile is a TOML file validated by pydantic. A bad file fails at start with the file, the
dotted field path and the reason (:class:`ProfileError`).
"""

from __future__ import annotations

import tomllib
from enum import IntEnum
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from anklebot_hil.device import hardware
from anklebot_hil.device.resources import DEFAULT_PROFILE


class Mode(IntEnum):
    """Patient interaction mode (paper Section 2.2)."""

    PASSIVE = 0
    RESISTIVE = 1
    COOPERATIVE = 2


class _Strict(BaseModel):
    """No unknown keys, no silent coercion ("65536" is not 65536, "off" is not False) and finite
    numbers only: an ``inf`` limit would make its safety check unable to fire (issue #16)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


class Actuator(_Strict):
    """Motor + transmission: joint torque = torque_constant * transmission_ratio * current."""

    torque_constant_nm_per_a: float = Field(gt=0)
    transmission_ratio: float = Field(gt=0)
    current_limit_a: float = Field(gt=0)
    torque_limit_nm: float = Field(gt=0)
    torque_rate_limit_nm_per_s: float = Field(gt=0)

    @property
    def joint_nm_per_a(self) -> float:
        return self.torque_constant_nm_per_a * self.transmission_ratio

    @model_validator(mode="after")
    def _limits_consistent(self) -> Actuator:
        if self.torque_limit_nm > self.current_limit_a * self.joint_nm_per_a + 1e-9:
            raise ValueError(
                "torque_limit_nm exceeds current_limit_a * torque_constant_nm_per_a * transmission_ratio"
            )
        return self


class Encoder(_Strict):
    counts_per_rev: int = Field(gt=0, le=1 << 24)
    zero_offset_counts: int = 0
    velocity_cutoff_hz: float = Field(default=50.0, gt=0)


class LoadCell(_Strict):
    """AFO load cell: force (N) on a lever arm (m) gives the interaction torque."""

    range_n: float = Field(gt=0)
    lever_arm_m: float = Field(gt=0)
    scale: float = Field(default=1.0, gt=0, description="true N per reported N")
    offset_n: float = Field(default=0.0, description="tare offset subtracted by the daemon")


class RangeOfMotion(_Strict):
    hard_min_rad: float
    soft_min_rad: float
    soft_max_rad: float
    hard_max_rad: float
    velocity_limit_rad_s: float = Field(gt=0)

    @model_validator(mode="after")
    def _ordered(self) -> RangeOfMotion:
        if not (self.hard_min_rad < self.soft_min_rad < 0.0 < self.soft_max_rad < self.hard_max_rad):
            raise ValueError("need hard_min_rad < soft_min_rad < 0 < soft_max_rad < hard_max_rad")
        return self


class Friction(_Strict):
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


class Gravity(_Strict):
    """G(theta) = m g x_cm cos(theta). x_cm in metres (the paper's "0.05 cm" is a typo)."""

    mass_kg: float = Field(default=1.507, ge=0)
    com_m: float = Field(default=0.05, ge=0, le=0.3)
    g_m_s2: float = Field(default=9.81, gt=0)


class Robot(_Strict):
    """Robot-side constants (not in the paper; design notes)."""

    inertia_kgm2: float = Field(default=0.010, gt=0)
    damping_nms_per_rad: float = Field(default=0.10, ge=0)


class Impedance(_Strict):
    damping_nms_per_rad: float = Field(ge=0)
    stiffness_nm_per_rad: float = Field(ge=0)


class User(_Strict):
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


class Controller(_Strict):
    """Impedance controller options (Eq. 1 + optional model-based feed-forward, design notes)."""

    friction_feedforward: bool = True
    gravity_feedforward: bool = True
    friction_feedforward_fraction: float = Field(default=0.9, ge=0, le=1.0)


class Sensors(_Strict):
    """Sensor non-idealities used by the emulator (defaults from the design notes)."""

    current_noise_nm: float = Field(default=0.03, ge=0)
    torque_gain_error: float = Field(default=0.03, ge=0, le=0.5)
    load_cell_noise_n: float = Field(default=0.15, ge=0)
    load_cell_tare_n: float = Field(default=0.4)


class Emulator(_Strict):
    """Firmware emulator settings (ignored by the daemon)."""

    substeps: int = Field(default=4, ge=1, le=64)
    watchdog_ms: float = Field(default=20.0, gt=0)
    #: DAEMON_HEARTBEAT liveness: once one has arrived, none for this long trips the watchdog (3.5 periods)
    heartbeat_timeout_ms: float = Field(default=350.0, gt=0)
    identification_error: float = Field(default=0.15, ge=0, le=0.9)
    muscle_delay_ms: float = Field(default=120.0, ge=0, le=500)
    effort_noise_nm: float = Field(default=0.15, ge=0)
    sensors: Sensors = Sensors()


class Can(_Strict):
    bitrate: int = Field(default=1_000_000, gt=0, le=1_000_000)
    fd: bool = False
    data_bitrate: int = Field(default=5_000_000, gt=0, le=8_000_000)
    max_bus_load: float = Field(default=0.80, gt=0, le=1.0)
    #: the hardware implementation (device/hardware.py): "dbc" = the anklebot firmware's frames
    protocol: str = "dbc"

    @field_validator("protocol")
    @classmethod
    def _known_protocol(cls, v: str) -> str:
        try:
            return hardware.check_name(v)
        except hardware.UnknownHardware as exc:
            raise ValueError(str(exc)) from None


class Profile(_Strict):
    """A whole device profile (see ``device_profiles/anklebot.toml``)."""

    name: str
    description: str = ""
    can: Can = Can()
    actuator: Actuator
    encoder: Encoder
    load_cell: LoadCell
    range_of_motion: RangeOfMotion
    friction: Friction = Friction()
    gravity: Gravity = Gravity()
    robot: Robot = Robot()
    controller: Controller = Controller()
    emulator: Emulator = Emulator()
    users: dict[str, User] = Field(min_length=1)
    source: Literal["file", "inline"] = "inline"

    def user(self, user_id: int | str) -> User:
        key = str(user_id)
        if key not in self.users:
            raise KeyError(f"user {key!r} not in profile {self.name!r} (have {sorted(self.users)})")
        return self.users[key]


class ProfileError(ValueError):
    """A profile or config file that cannot be used; the message names file, field and reason."""


def format_validation_error(path: Path | str, err: ValidationError) -> str:
    """One line per problem: ``FILE: field.path: reason``."""
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        lines.append(f"{path}: {loc}: {e['msg']}")
    return "\n".join(lines)


def load_toml(path: Path | str) -> dict:
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ProfileError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{path}: not valid TOML: {exc}") from None


def load_profile(path: Path | str = DEFAULT_PROFILE) -> Profile:
    """Load and validate a profile; raise :class:`ProfileError` naming file, field and reason."""
    data = load_toml(path)
    data["source"] = "file"
    try:
        return Profile.model_validate(data)
    except ValidationError as err:
        raise ProfileError(format_validation_error(path, err)) from None
