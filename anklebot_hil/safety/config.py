"""Supervisor thresholds that the device profile does not define (pydantic, bounded, frozen).

Range of motion, velocity limit, torque and torque-rate limits and the load-cell range come from
the profile (:mod:`anklebot_hil.device.profile`); this config may only tighten the torque limit.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class SafetyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

    # joint range / speed
    soft_range_hysteresis_rad: float = Field(
        default=0.005, ge=0, le=0.1, description="ANGLE_SOFT clears this far back inside the soft range"
    )
    velocity_hysteresis_fraction: float = Field(
        default=0.05, ge=0, lt=0.5, description="VELOCITY clears below (1 - this) * velocity limit"
    )
    overspeed_factor: float = Field(
        default=1.5, ge=1.0, le=5.0, description="OVERSPEED stops above this * profile velocity limit"
    )
    # torque
    torque_limit_fraction: float = Field(
        default=1.0, gt=0, le=1.0, description="tighten the profile torque limit (never loosen)"
    )
    rate_limit_exempt_toward_zero: bool = Field(
        default=True, description="reductions of |tau| toward zero are not rate limited"
    )
    # load cell
    overload_fraction: float = Field(
        default=1.1,
        gt=1.0,
        le=3.0,
        description="LC_OVERLOAD (stop) above this fraction of the load-cell range: a saturating cell "
        "reports at most its range, so a larger reading is a sensor or firmware fault",
    )
    saturation_torque_fraction: float = Field(
        default=0.9,
        gt=0.0,
        le=1.0,
        description="while LC_SATURATED, |tau| <= this fraction of range_n x lever_arm_m (limit level)",
    )
    # frames
    stale_after_cycles: int = Field(
        default=1,
        ge=0,
        le=200,
        description="*_STALE (warn) when no new frame for more than this many cycles: one period without "
        "a frame is the normal phase jitter between the firmware's clock and the daemon's",
    )
    missing_after_cycles: int = Field(
        default=10,
        ge=1,
        le=200,
        description="*_MISSING (stop) when no new frame for more than this many cycles (10 = 5 ms at 2 kHz, "
        "a quarter of the firmware watchdog)",
    )
    fw_status_timeout_cycles: int = Field(
        default=100, ge=2, le=20_000, description="FW_STATUS_LOST after this many cycles without FW_STATUS"
    )
    # frozen sensors with a live sequence counter (safety/plausibility.py, docs/safety-plausibility.md)
    frozen_identical_frames: int = Field(
        default=20,
        ge=3,
        le=20_000,
        description="CUR_FROZEN / LC_FROZEN after this many consecutive new frames with bit-identical values "
        "(emulator noise/quantum = 15: a healthy sensor repeats 20 times with probability ~1e-30)",
    )
    frozen_encoder_frames: int = Field(
        default=10,
        ge=2,
        le=20_000,
        description="ENC_FROZEN after this many new ENCODER frames repeating the count while the torque "
        "balance excludes rest",
    )
    frozen_encoder_friction_factor: float = Field(
        default=1.15,
        ge=1.0,
        le=5.0,
        description="bound on the true static friction as a multiple of the profile's static_nm (the "
        "friction identification uncertainty; the emulator draws +-15 %)",
    )
    frozen_encoder_margin_nm: float = Field(
        default=0.35,
        ge=0.0,
        le=50.0,
        description="N m beyond friction_factor x static friction: torque-gain error (3 % of up to 6 N m), "
        "load-cell tare (0.06 N m) and noise, robot inertia x acceleration while within one count",
    )
    # CAN
    send_fail_stop_cycles: int = Field(default=10, ge=1, le=10_000)
    # firmware
    fault_stop_mask: int = Field(
        default=0xFFFF_FFFF, ge=0, lt=1 << 64, description="fault-word bits that stop; others warn"
    )
    fw_fault_states: tuple[int, ...] = Field(
        default=(3,),
        strict=False,  # a TOML array is a list
        description="FW_STATUS.state codes that stop (protocol.FwState.FAULT = 3)",
    )
    fw_reset_timeout_cycles: int = Field(
        default=200,
        ge=1,
        le=100_000,
        description="a deferred reset of firmware-latched faults expires after this many cycles",
    )
    # observers
    observer_bound_nm: float = Field(default=50.0, gt=0, le=1e6)
    # loop timing: a loop behind schedule (or a time jump) for longer than the firmware watchdog
    # (20 ms = 40 periods at 2 kHz) stops; shorter gaps are bridged by the firmware holding the last
    # command, exactly what its watchdog allows, and are counted and warned about (LOOP_OVERRUN).
    overrun_stop_cycles: int = Field(default=40, ge=1, le=10_000)
    clock_jump_periods: float = Field(default=40.0, ge=1.5, le=1e6)
    # shutdown
    shutdown_ramp_s: float = Field(default=0.5, ge=0, le=10.0)
