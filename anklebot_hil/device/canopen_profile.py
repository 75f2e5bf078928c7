"""The CANopen part of a device profile, ``[can] protocol = "canopen"`` (``anklebot_canopen.toml``).

The ordinary loader (:func:`anklebot_hil.device.profile.load_profile`) forbids unknown keys, so
:func:`load_canopen_profile` takes the CANopen keys out of ``[can]`` (``protocol``, ``default_rate_hz``,
``heartbeat_ms``, ``heartbeat_consumer_ms``, ``[can.drive]``, ``[can.force_sensor]``), validates them
here and the rest there. The
scalings the profile owns (CiA 402: position in drive increments, torque in per mille of the motor's rated
torque; CiA 404: force in counts of ``newton_per_count``) are :class:`CanopenDrive` /
:class:`CanopenForceSensor` properties, one rule for the emulator and the daemon.
:func:`canopen_schedule` is the bus-load schedule of this mapping for :mod:`anklebot_hil.device.busload`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from anklebot_hil.device.busload import ScheduleEntry
from anklebot_hil.device.profile import (
    Profile,
    ProfileError,
    format_validation_error,
    load_toml,
    register_loader,
)
from anklebot_hil.device.resources import data_path

CANOPEN_KEYS = (
    "protocol",
    "default_rate_hz",
    "heartbeat_ms",
    "heartbeat_consumer_ms",
    "drive",
    "force_sensor",
)
DEFAULT_CANOPEN_PROFILE = data_path("anklebot_canopen.toml")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


class CanopenNode(_Strict):
    node_id: int = Field(ge=1, le=127)
    eds: str = Field(min_length=1)  # beside the profile file, else in the package data


class CanopenDrive(CanopenNode):
    """CiA 402 drive: RPDO1 = controlword 0x6040 + target torque 0x6071; TPDO1 = statusword 0x6041 +
    position actual 0x6064 + torque actual 0x6077."""

    encoder_increments_per_rev: int = Field(gt=0)  # 0x608F, per motor revolution
    gear_ratio: float = Field(gt=0)  # 0x6091, motor revolutions per joint revolution
    rated_torque_mnm: int = Field(gt=0)  # 0x6076, motor
    max_torque_per_mille: int = Field(gt=0, le=32767)  # 0x6072
    rpdo_timeout_ms: float = Field(default=20.0, gt=0, le=100.0)  # 0x1400 sub 5: the drive's watchdog

    @property
    def increments_per_rad(self) -> float:
        """Drive increments (0x6064) per joint radian."""
        return self.encoder_increments_per_rev * self.gear_ratio / (2.0 * math.pi)

    @property
    def joint_nm_per_mille(self) -> float:
        """Joint torque (N m) of one per mille of rated torque (0x6071, 0x6077)."""
        return self.rated_torque_mnm * 1e-6 * self.gear_ratio


class CanopenForceSensor(CanopenNode):
    """CiA 404-style force sensor: TPDO1 = AI process value 0x6130 sub 1 (INTEGER32) + AI status 0x6150."""

    newton_per_count: float = Field(gt=0)  # 10^-(0x6132 sub 1) N
    tare_at_start: bool = True  # write 0x6125 sub 1 ("zero") at start-up


class CanopenSettings(_Strict):
    protocol: Literal["canopen"]
    default_rate_hz: float = Field(gt=0)
    heartbeat_ms: int = Field(default=100, ge=0, le=65535)  # 0x1017 the daemon writes on both nodes
    # the daemon's consumer heartbeat time (CiA 301 0x1016 of a consumer): a node whose heartbeat is
    # older than this is lost (FW_STATUS_LOST); default 1.5 x heartbeat_ms, above heartbeat_ms
    heartbeat_consumer_ms: int | None = Field(default=None, ge=1, le=65535)
    drive: CanopenDrive
    force_sensor: CanopenForceSensor

    @property
    def consumer_ms(self) -> int:
        """The heartbeat consumer time in force (ms; 0 = no heartbeat monitoring)."""
        if not self.heartbeat_ms:
            return 0
        return self.heartbeat_consumer_ms or math.ceil(1.5 * self.heartbeat_ms)

    def bus_schedule(self) -> tuple[ScheduleEntry, ...]:
        """:func:`canopen_schedule` of these settings (what ``busload.check_profile_bus_load`` counts)."""
        return canopen_schedule(self)


class CanopenProfile(_Strict):
    """What :func:`load_canopen_profile` validates of ``[can]``; ``source`` is the profile file."""

    can: CanopenSettings


def eds_file(node: CanopenNode, profile_path: Path | str | None = None) -> Path:
    """The node's EDS: beside the profile file if it is there, else the packaged one."""
    p = Path(node.eds)
    if p.is_absolute():
        return p
    if profile_path is not None and (Path(profile_path).parent / p).is_file():
        return Path(profile_path).parent / p
    return data_path(node.eds)


def load_canopen_profile(path: Path | str = DEFAULT_CANOPEN_PROFILE) -> tuple[Profile, CanopenSettings]:
    """The robot profile and its CANopen settings; :class:`ProfileError` names file, field and reason."""
    data = load_toml(path)
    can = data.get("can")
    if not isinstance(can, dict) or can.get("protocol") != "canopen":
        raise ProfileError(f'{path}: can.protocol: expected "canopen" (got {can and can.get("protocol")!r})')
    co = {k: can.pop(k) for k in CANOPEN_KEYS if k in can}
    can["protocol"] = "canopen"
    try:
        settings = CanopenProfile.model_validate({"can": co}).can
    except ValidationError as err:
        raise ProfileError(format_validation_error(path, err)) from None
    data["source"] = "file"
    try:
        profile = Profile.model_validate(data)
    except ValidationError as err:
        raise ProfileError(format_validation_error(path, err)) from None
    for node in (settings.drive, settings.force_sensor):
        f = eds_file(node, path)
        if not f.is_file():
            raise ProfileError(
                f"{path}: can.*.eds: {node.eds!r} not found beside the profile or in the package"
            )
    d = settings.drive
    if d.gear_ratio != profile.actuator.transmission_ratio:
        raise ProfileError(
            f"{path}: can.drive.gear_ratio: {d.gear_ratio:g} differs from actuator.transmission_ratio "
            f"{profile.actuator.transmission_ratio:g} (one joint, one ratio)"
        )
    top = d.max_torque_per_mille * d.joint_nm_per_mille
    if top > profile.actuator.torque_limit_nm * (1 + 1e-9):
        raise ProfileError(
            f"{path}: can.drive.max_torque_per_mille: {d.max_torque_per_mille} = {top:g} N m at the joint, "
            f"above actuator.torque_limit_nm {profile.actuator.torque_limit_nm:g}"
        )
    hc = settings.heartbeat_consumer_ms
    if hc is not None and settings.heartbeat_ms and hc <= settings.heartbeat_ms:
        raise ProfileError(
            f"{path}: can.heartbeat_consumer_ms: {hc} must exceed can.heartbeat_ms {settings.heartbeat_ms} "
            "(a node's heartbeat would be overdue at every period)"
        )
    if settings.drive.node_id == settings.force_sensor.node_id:
        raise ProfileError(
            f"{path}: can.force_sensor.node_id: {settings.force_sensor.node_id} is the drive's too"
        )
    for key in ("drive", "force_sensor"):  # EDS paths resolved once: the daemon has no profile path
        node = getattr(settings, key)
        settings = settings.model_copy(
            update={key: node.model_copy(update={"eds": str(eds_file(node, path).resolve())})}
        )
    profile = profile.model_copy(update={"can": profile.can.model_copy(update={"canopen": settings})})
    return profile, settings


def canopen_schedule(settings: CanopenSettings) -> tuple[ScheduleEntry, ...]:
    """Control-bus frames of this mapping: SYNC, the drive's RPDO1 and TPDO1, the sensor's TPDO1 once per
    cycle, and both heartbeats (EMCY, SDO and NMT are rare and not counted)."""
    d, s = settings.drive.node_id, settings.force_sensor.node_id
    out = [
        ScheduleEntry("SYNC", 0x80, 0, True),
        ScheduleEntry("DRIVE_RPDO1", 0x200 + d, 4, True),
        ScheduleEntry("DRIVE_TPDO1", 0x180 + d, 8, True),
        ScheduleEntry("FORCE_TPDO1", 0x180 + s, 5, True),
    ]
    if settings.heartbeat_ms > 0:
        hb = settings.heartbeat_ms * 1e-3
        out += [
            ScheduleEntry("DRIVE_HEARTBEAT", 0x700 + d, 1, False, hb),
            ScheduleEntry("FORCE_HEARTBEAT", 0x700 + s, 1, False, hb),
        ]
    return tuple(out)


register_loader("canopen", lambda path: load_canopen_profile(path)[0])
