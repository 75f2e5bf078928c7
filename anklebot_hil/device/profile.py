"""Device profiles: the robot, its CAN bus, its sensors and their scaling, and the emulator's settings.

The profile's ``[users.N]`` and ``[controller]`` tables are the protocol of use, whose models live in
:mod:`anklebot_hil.core.protocol_of_use`; ``[friction]``, ``[gravity]`` and ``[robot]`` are the nominal
models' parameters (:mod:`anklebot_hil.core.model_params`). Core reads those; it imports nothing outside
core.

A profile is a TOML file validated by pydantic. A bad file fails at start with the file, the
dotted field path and the reason (:class:`ProfileError`).
"""

from __future__ import annotations

import contextlib
import math
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    Field,
    ModelWrapValidatorHandler,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from anklebot_hil.core.model_params import Friction, Gravity, Robot
from anklebot_hil.core.protocol_of_use import Controller, Strict, User
from anklebot_hil.device import hardware
from anklebot_hil.device.bounds import (
    ERROR_TYPE,
    Within,
    bounds_lifted,
    fmt,
    out_of_range,
    unsafe_for_testing,
)
from anklebot_hil.device.patient_forms import FORMS, PatientForm, Tracking
from anklebot_hil.device.resources import DEFAULT_PROFILE

#: the fastest a rate limit may let the torque go from 0 to the limit (below: no longer a rate limit)
FULL_SCALE_MIN_S = 1e-3


class Actuator(Strict):
    """Motor + transmission: joint torque = torque_constant * transmission_ratio * current."""

    torque_constant_nm_per_a: float = Field(gt=0)
    transmission_ratio: float = Field(gt=0)
    current_limit_a: float = Field(gt=0)
    torque_limit_nm: Annotated[
        float,
        Within(
            0.0,
            30.0,
            "N m",
            open_lo=True,
            why="2.5x the profile's 12 N m; the paper's protocol stays within 7.7 N m",
        ),
    ] = Field(
        gt=0,
        description="TORQUE_SAT clip. At most the actuator's peak (current_limit_a x torque constant x "
        "ratio, checked below) and at most 30 N m: the paper's experiments stay within +-7.7 N m (its "
        "identification perturbation), the Anklebot profile clips at 12 N m; 30 N m leaves room for another "
        "ankle robot and stays well below a healthy ankle's maximal voluntary torque (~100 N m)",
    )
    torque_rate_limit_nm_per_s: float = Field(
        gt=0,
        description="TORQUE_RATE clip: at most torque_limit_nm / 1 ms (0 to full torque in no less than "
        "1 ms, two cycles at 2 kHz); a faster 'limit' never limits anything",
    )

    @field_validator("torque_rate_limit_nm_per_s")
    @classmethod
    def _rate_is_a_limit(cls, v: float, info: ValidationInfo) -> float:
        lim = info.data.get("torque_limit_nm")
        if lim is not None and not bounds_lifted() and v > lim / FULL_SCALE_MIN_S:
            raise out_of_range(v, f"(0, {fmt(lim / FULL_SCALE_MIN_S)}] N m/s", "torque_limit_nm per 1 ms")
        return v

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


class Encoder(Strict):
    counts_per_rev: Annotated[
        int, Within(4096, 1 << 24, "counts", "coarser than 1.5 mrad per count blunts the angle checks")
    ] = Field(
        gt=0,
        description="at least 4096 (1.5 mrad per count, a third of the 5 mrad soft-range hysteresis): a "
        "coarser encoder hides the motion the angle and frozen-encoder checks look for",
    )
    zero_offset_counts: int = Field(
        default=0,
        description="|offset| < counts_per_rev: an absolute encoder's zero lies within one revolution; "
        "more shifts every angle check by whole turns",
    )
    velocity_cutoff_hz: Annotated[
        float, Within(5.0, 1000.0, "Hz", "below 5 Hz the filtered velocity lags ankle motion: gait <= 6 Hz")
    ] = Field(
        default=50.0,
        description="VELOCITY / OVERSPEED see the filtered velocity: below 5 Hz it lags and damps the "
        "ankle's motion (gait content up to ~6 Hz), so they fire late or never; 1000 Hz is Nyquist at 2 kHz",
    )

    @field_validator("zero_offset_counts")
    @classmethod
    def _within_one_rev(cls, v: int, info: ValidationInfo) -> int:
        cpr = info.data.get("counts_per_rev")
        if cpr is not None and not bounds_lifted() and abs(v) >= cpr:
            raise out_of_range(v, f"({-cpr}, {cpr}) counts", "within one encoder revolution")
        return v


#: the motor-side count is 16 bits, unwrapped by difference: half a wrap must exceed any joint motion
MOTOR_COUNT_HALF_WRAP = 1 << 15


class MotorEncoder(Strict):
    """The drive's own (motor-side) encoder, reported in ``MOTOR_CURRENT.motor_counts`` (16 bits,
    wrapping): a second, independent measure of joint motion through the transmission, which the
    supervisor compares with the joint encoder (``safety/plausibility.py``, ENC_FROZEN / ENC_MISMATCH)."""

    counts_per_rev: Annotated[
        int,
        Within(256, 65536, "counts", "per motor revolution: 256 counts x a 20:1 ratio is 1.2 mrad of joint"),
    ] = Field(
        default=4096,
        description="counts per motor revolution; with the ratio at most 2^15 counts per joint range "
        "(checked below), so the 16-bit count cannot wrap ambiguously between two frames",
    )
    lost_motion_rad: Annotated[
        float,
        Within(
            0.0,
            0.03,
            "rad",
            open_lo=True,
            why="joint-side backlash + compliance; above 0.03 rad a frozen encoder is caught too close "
            "to the 0.05 rad harm bound",
        ),
    ] = Field(
        default=0.01,
        description="largest change of (joint angle - motor angle / ratio) a healthy transmission "
        "shows over a session: backlash plus the compliance deflection across the torque range",
    )


class LoadCell(Strict):
    """AFO load cell: force (N) on a lever arm (m) gives the interaction torque."""

    range_n: Annotated[float, Within(10.0, 2000.0, "N", "AFO cells are rated 10 N to ~2.5 body weights")] = (
        Field(
            gt=0,
            description="LC_OVERLOAD stops above overload_fraction x range, LC_SATURATED caps the torque at "
            "range x lever arm: a range beyond any AFO force (~2.5 body weights of 80 kg) disables both",
        )
    )
    lever_arm_m: Annotated[
        float, Within(0.02, 0.3, "m", "the cell sits on the AFO: its lever arm is shorter than a foot")
    ] = Field(gt=0)
    scale: Annotated[
        float, Within(0.5, 2.0, "", "a calibration factor; a cell off by 2x is the wrong cell")
    ] = Field(default=1.0, gt=0, description="true N per reported N")
    offset_n: float = Field(
        default=0.0,
        description="tare offset subtracted by the daemon; |offset| <= range_n: a tare is what the "
        "unloaded cell reads, which a working cell reports within its range",
    )

    @field_validator("offset_n")
    @classmethod
    def _within_range(cls, v: float, info: ValidationInfo) -> float:
        rng = info.data.get("range_n")
        if rng is not None and not bounds_lifted() and abs(v) > rng:
            raise out_of_range(v, f"[{fmt(-rng)}, {fmt(rng)}] N", "within the cell's range_n")
        return v


class RangeOfMotion(Strict):
    """Joint range (ANGLE_SOFT / ANGLE_HARD) and speed (VELOCITY / OVERSPEED). The hard limits lie
    within the ankle's anatomical range (about 50 deg plantarflexion, 20-30 deg dorsiflexion)."""

    hard_min_rad: Annotated[
        float,
        Within(-0.87, 0.0, "rad", open_hi=True, why="50 deg plantarflexion, the ankle's anatomical limit"),
    ]
    soft_min_rad: float
    soft_max_rad: float
    hard_max_rad: Annotated[
        float,
        Within(
            0.0, 0.61, "rad", open_lo=True, why="35 deg dorsiflexion, beyond the ankle's anatomical 20-30 deg"
        ),
    ]
    velocity_limit_rad_s: Annotated[
        float,
        Within(
            0.0,
            6.0,
            "rad/s",
            open_lo=True,
            why="about the fastest ankle motion in gait: push-off, ~350 deg/s",
        ),
    ] = Field(gt=0)

    @model_validator(mode="after")
    def _ordered(self) -> RangeOfMotion:
        if not (self.hard_min_rad < self.soft_min_rad < 0.0 < self.soft_max_rad < self.hard_max_rad):
            raise ValueError("need hard_min_rad < soft_min_rad < 0 < soft_max_rad < hard_max_rad")
        return self


class Sensors(Strict):
    """Sensor non-idealities used by the emulator (defaults from the design notes)."""

    current_noise_nm: float = Field(default=0.03, ge=0)
    torque_gain_error: float = Field(default=0.03, ge=0, le=0.5)
    load_cell_noise_n: float = Field(default=0.15, ge=0)
    load_cell_tare_n: float = Field(default=0.4)
    #: origin of the emulated motor-side count (MOTOR_CURRENT.motor_counts at theta = 0)
    motor_encoder_offset_counts: int = Field(default=0, ge=0, le=65535)


class Emulator(Strict):
    """Firmware emulator settings (ignored by the daemon)."""

    substeps: int = Field(default=4, ge=1, le=64)
    watchdog_ms: float = Field(default=20.0, gt=0)
    #: DAEMON_HEARTBEAT liveness: once one has arrived, none for this long trips the watchdog (3.5 periods)
    heartbeat_timeout_ms: float = Field(default=350.0, gt=0)
    identification_error: float = Field(default=0.15, ge=0, le=0.9)
    muscle_delay_ms: float = Field(default=120.0, ge=0, le=500)
    effort_noise_nm: float = Field(default=0.15, ge=0)
    sensors: Sensors = Sensors()
    #: the form of patient (``firmware_sim.patients``): ``[emulator.patient] form = "spastic"`` + parameters
    patient: PatientForm = Tracking()


class Can(Strict):
    bitrate: int = Field(default=1_000_000, gt=0, le=1_000_000)
    fd: bool = False
    data_bitrate: int = Field(default=5_000_000, gt=0, le=8_000_000)
    max_bus_load: float = Field(default=0.80, gt=0, le=1.0)
    #: the hardware implementation (device/hardware.py): "dbc" = the anklebot firmware's frames
    protocol: str = "dbc"
    #: ``protocol = "canopen"``: the validated CANopen settings (device/canopen_profile.py), set by
    #: :func:`load_profile`; not part of the profile's dump
    canopen: Any = Field(default=None, exclude=True)

    @field_validator("protocol")
    @classmethod
    def _known_protocol(cls, v: str) -> str:
        try:
            return hardware.check_name(v)
        except hardware.UnknownHardware:  # the loader adds ", got 'NAME'"
            known = ", ".join(hardware.known())
            msg = "no such hardware (known: {known})"
            raise PydanticCustomError("unknown_hardware", msg, {"known": known}) from None


#: static friction at most this fraction of the torque limit (the frozen-encoder threshold, a
#: multiple of it, must stay reachable by the actuator)
STATIC_FRICTION_MAX_FRACTION = 0.5


class Profile(Strict):
    """A whole device profile (see ``device_profiles/anklebot.toml``).

    ``unsafe_for_testing = true`` lifts the physical bounds (:mod:`anklebot_hil.device.bounds`) of this
    profile and of the ``[safety]`` table the daemon builds for it: ``run`` refuses such a profile,
    ``doctor`` fails it, ``demo`` and tests may use it.
    """

    unsafe_for_testing: bool = Field(
        default=False,
        description="lift the physical bounds of the safety-relevant fields (tests only: the service "
        "refuses to start with it)",
    )
    name: str
    description: str = ""
    can: Can = Can()
    actuator: Actuator
    encoder: Encoder
    motor_encoder: MotorEncoder = MotorEncoder()
    load_cell: LoadCell
    range_of_motion: RangeOfMotion
    friction: Friction = Friction()
    gravity: Gravity = Gravity()
    robot: Robot = Robot()
    controller: Controller = Controller()
    emulator: Emulator = Emulator()
    users: dict[str, User] = Field(min_length=1)
    source: Literal["file", "inline"] = "inline"

    @model_validator(mode="wrap")
    @classmethod
    def _bounds_scope(cls, data: Any, handler: ModelWrapValidatorHandler[Profile]) -> Profile:
        """Validate the sub-models with the bounds lifted iff the data says ``unsafe_for_testing = true``."""
        with unsafe_for_testing(isinstance(data, dict) and data.get("unsafe_for_testing") is True):
            return handler(data)

    @model_validator(mode="after")
    def _friction_below_torque_limit(self) -> Profile:
        cap = STATIC_FRICTION_MAX_FRACTION * self.actuator.torque_limit_nm
        if self.friction.static_nm > cap and not bounds_lifted():
            raise out_of_range(
                self.friction.static_nm,
                f"[0, {fmt(cap)}] N m",
                "half of actuator.torque_limit_nm: the frozen-encoder threshold must stay reachable",
                field="friction.static_nm",
            )
        return self

    @model_validator(mode="after")
    def _motor_count_unwraps(self) -> Profile:
        rom = self.range_of_motion
        span = rom.hard_max_rad - rom.hard_min_rad
        per_rad = self.motor_encoder.counts_per_rev * self.actuator.transmission_ratio / (2.0 * math.pi)
        if span * per_rad >= MOTOR_COUNT_HALF_WRAP and not bounds_lifted():
            cap = int(MOTOR_COUNT_HALF_WRAP * 2.0 * math.pi / (span * self.actuator.transmission_ratio))
            raise out_of_range(
                self.motor_encoder.counts_per_rev,
                f"[256, {cap}] counts",
                "the joint's hard range must stay within half the 16-bit motor count's wrap",
                field="motor_encoder.counts_per_rev",
            )
        return self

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
        parts = [str(p) for p in e["loc"]]
        if e["type"] == ERROR_TYPE and e.get("ctx", {}).get("field"):
            parts.append(e["ctx"]["field"])  # a model validator's bound on one of its fields
        loc = ".".join(parts) or "<root>"
        lines.append(f"{path}: {loc}: {e['msg']}{_got(e)}")
    return "\n".join(lines)


def _got(e: Any) -> str:
    """``, got VALUE`` after pydantic's own reasons (a bound refusal names its value already)."""
    value = e.get("input")
    if e["type"] == ERROR_TYPE or isinstance(value, dict | list | tuple) or value is None:
        return ""
    return f", got {fmt(value) if isinstance(value, float | int) else repr(value)}"


def load_toml(path: Path | str) -> dict:
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ProfileError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{path}: not valid TOML: {exc}") from None


#: ``[can] protocol`` -> the loader of a profile whose protocol has settings of its own beyond
#: :class:`Profile` (registered by ``device/<name>_hardware.py`` or the module it imports, e.g.
#: ``canopen_profile``): the hardware registry imports it by name, so no static edge points back here
_LOADERS: dict[str, Callable[[Path | str], Profile]] = {}


def register_loader(protocol: str, loader: Callable[[Path | str], Profile]) -> None:
    """Let :func:`load_profile` hand a file whose ``[can] protocol`` is ``protocol`` to ``loader``."""
    _LOADERS[protocol] = loader


def load_profile(path: Path | str = DEFAULT_PROFILE) -> Profile:
    """Load and validate a profile; raise :class:`ProfileError` naming file, field and reason."""
    data = load_toml(path)
    can_table = data.get("can")
    protocol = can_table.get("protocol") if isinstance(can_table, dict) else None
    if isinstance(protocol, str) and protocol != "dbc":
        # import its module, which may register a loader; an unknown name: the validation below says
        # so, naming file and field
        with contextlib.suppress(ValueError, ImportError):
            hardware.factory(protocol)
        if protocol in _LOADERS:
            return _LOADERS[protocol](path)
    data["source"] = "file"
    try:
        return Profile.model_validate(data)
    except ValidationError as err:
        raise ProfileError(format_validation_error(path, err)) from None


def with_patient_form(profile: Profile, form: str | None) -> Profile:
    """``profile`` with ``[emulator.patient]`` replaced by the form ``form`` at its default parameters
    (``--patient-form NAME``); ``None`` or the profile's own form: ``profile`` unchanged."""
    if form is None or form == profile.emulator.patient.form:
        return profile
    if form not in FORMS:
        raise ProfileError(f"--patient-form: unknown form {form!r} (one of {', '.join(FORMS)})")
    emulator = profile.emulator.model_copy(update={"patient": FORMS[form]()})
    return profile.model_copy(update={"emulator": emulator})
