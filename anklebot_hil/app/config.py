"""Daemon configuration (TOML, pydantic). A bad file fails at start naming file, field and reason."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ
from anklebot_hil.device.bounds import bounds_lifted, fmt, out_of_range
from anklebot_hil.device.profile import DEFAULT_PROFILE, ProfileError, format_validation_error, load_toml
from anklebot_hil.device.resources import DEFAULT_ZENOH_CONFIG
from anklebot_hil.observers.base import ObserverParams
from anklebot_hil.safety.config import MAX_LOOP_HZ, STOP_WITHIN_S, SafetyConfig

#: [loop].rate_hz and every --rate: at 50 Hz the loop sends one MOTOR_CMD per 20 ms firmware command
#: watchdog (``emulator.watchdog_ms``); the [safety] stop counts raise the lower end (:func:`min_rate_hz`),
#: the CAN bus load caps the upper one (``device/busload.py``; 2 018 Hz on the packaged 1 Mbit/s profile)
RATE_MIN_HZ, RATE_MAX_HZ = 50.0, MAX_LOOP_HZ
MAX_DURATION_S = 24 * 3600.0  #: [experiment].duration_s and every --duration


def min_rate_hz(safety: SafetyConfig) -> tuple[float, str]:
    """The lowest ``[loop].rate_hz`` a config with ``safety`` passes (:class:`DaemonConfig`'s rule: every
    count-based stop fires within STOP_WITHIN_S), and why."""
    name, n = max(safety.stop_cycle_fields().items(), key=lambda kv: kv[1])
    if n / STOP_WITHIN_S <= RATE_MIN_HZ:
        return RATE_MIN_HZ, "the range of [loop].rate_hz"
    return (
        n / STOP_WITHIN_S,
        f"[loop].rate_hz with [safety].{name} = {n:g}: a stop within {STOP_WITHIN_S:g} s",
    )


class _Strict(BaseModel):
    """No unknown keys, no silent coercion ("12" is not 12), finite numbers only (issue #16)."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class BusConfig(_Strict):
    """Any python-can bus: ``virtual`` (in-process, tests), ``socketcan`` (can0/vcan0), ..."""

    interface: str = "virtual"
    channel: str = "anklebot0"
    bitrate: int | None = None  # default: the profile's
    fd: bool | None = None
    receive_own_messages: bool = False
    dbc: Path | None = Field(default=None, strict=False)  # another DBC (default: the packaged anklebot.dbc)


class SimBusConfig(BusConfig):
    """The emulator's ground-truth / display channel; never read for control."""

    enabled: bool = True
    channel: str = "anklebot0-sim"


class LoopConfig(_Strict):
    rate_hz: float = Field(default=DEFAULT_RATE_HZ, ge=RATE_MIN_HZ, le=RATE_MAX_HZ)
    # realtime: wall-clock deadlines (the lab default); lockstep: simulated, as fast as possible;
    # firmware: one cycle per firmware tick, started by its `sync_frame` (loop.clock.FirmwareClock;
    # CANopen: by the force sensor's TPDO, the last frame the daemon's SYNC brings)
    clock: Literal["realtime", "lockstep", "firmware"] = "realtime"
    sync_frame: Literal["ENCODER", "MOTOR_CURRENT", "LOAD_CELL"] = "LOAD_CELL"  # the tick's last
    sync_timeout_ms: float = Field(default=100.0, gt=0.0, le=10_000.0)
    realtime_scheduling: bool = True  # SCHED_FIFO + affinity + mlockall for the loop thread
    cpu: int | None = Field(default=None, ge=0)
    sched_priority: int = Field(default=80, ge=1, le=99)
    lock_memory: bool = True


class ExperimentConfig(_Strict):
    number: int = Field(default=1, ge=1, le=3)
    user: int = Field(default=1, ge=1)
    duration_s: float | None = Field(default=None, gt=0, le=MAX_DURATION_S)
    autostart: bool = True
    ramp_s: float = Field(default=2.0, ge=0, le=30)


class ZenohConfig(_Strict):
    enabled: bool = True
    config: Path = Field(default=DEFAULT_ZENOH_CONFIG, strict=False)  # TOML has no path type
    batch_ms: float = Field(default=10.0, ge=1.0, le=1000.0)


class LogConfig(_Strict):
    enabled: bool = True
    dir: Path = Field(default=Path("logs"), strict=False)


class DaemonConfig(_Strict):
    device_id: str = Field(default="anklebot01", pattern=r"^[A-Za-z0-9_\-]+$")
    profile: Path = Field(default=DEFAULT_PROFILE, strict=False)
    bus: BusConfig = BusConfig()
    sim_bus: SimBusConfig = SimBusConfig()
    loop: LoopConfig = LoopConfig()
    experiment: ExperimentConfig = ExperimentConfig()
    zenoh: ZenohConfig = ZenohConfig()
    log: LogConfig = LogConfig()
    safety: SafetyConfig = SafetyConfig()  # typed tables: a typo is a "file: field: reason" error
    observers: ObserverParams = ObserverParams()

    @model_validator(mode="after")
    def _stops_within_a_second(self) -> DaemonConfig:
        """Each count-based stop of ``[safety]`` fires within STOP_WITHIN_S at ``[loop].rate_hz``."""
        most = STOP_WITHIN_S * self.loop.rate_hz
        for name, value in self.safety.stop_cycle_fields().items():
            if value > most and not bounds_lifted():
                why = f"a stop within {STOP_WITHIN_S:g} s at loop.rate_hz = {fmt(self.loop.rate_hz)}"
                raise out_of_range(value, f"(0, {fmt(most)}] cycles", why, field=f"safety.{name}")
        return self

    def resolve_paths(self, base: Path) -> DaemonConfig:
        """Relative paths in a config file are relative to that file's folder."""
        upd = self.model_copy(deep=True)
        if not upd.profile.is_absolute():
            upd.profile = (base / upd.profile).resolve()
        if not upd.zenoh.config.is_absolute():
            upd.zenoh.config = (base / upd.zenoh.config).resolve()
        if upd.bus.dbc is not None and not upd.bus.dbc.is_absolute():
            upd.bus.dbc = (base / upd.bus.dbc).resolve()
        if not upd.log.dir.is_absolute():
            upd.log.dir = (base / upd.log.dir).resolve()
        return upd


def load_config(path: Path | str) -> DaemonConfig:
    """Load and validate a daemon config; raise ProfileError naming file, field and reason."""
    path = Path(path)
    data = load_toml(path)
    try:
        cfg = DaemonConfig.model_validate(data)
    except ValidationError as err:
        raise ProfileError(format_validation_error(path, err)) from None
    return cfg.resolve_paths(path.resolve().parent)
