"""Supervisor thresholds that the device profile does not define (pydantic, bounded, frozen).

Range of motion, velocity limit, torque and torque-rate limits and the load-cell range come from
the profile (:mod:`anklebot_hil.device.profile`); this config may only tighten the torque limit.

Every field that can disable or blunt a check has a physical range (:class:`~anklebot_hil.device.bounds.
Within`, docs/safety.md "Bounded settings"), lifted only for a profile with ``unsafe_for_testing = true``:
stop counts fire within :data:`STOP_WITHIN_S` at the fastest loop rate (and at the configured rate:
``app.config.DaemonConfig``), the fault-word stop mask keeps every latched firmware fault, the
firmware's FAULT state always stops.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, field_validator

from anklebot_hil.device.bounds import Within, bounds_lifted, out_of_range

#: a count-based stop must fire within this long after its condition began (s)
STOP_WITHIN_S = 1.0
#: the fastest loop rate ``[loop].rate_hz`` allows (Hz): the absolute maxima of the stop counts
MAX_LOOP_HZ = 5000.0
MAX_STOP_CYCLES = int(STOP_WITHIN_S * MAX_LOOP_HZ)
_STOP_1S = f"a stop within {STOP_WITHIN_S:g} s at {MAX_LOOP_HZ:g} Hz"
#: bits 0-31 of FW_STATUS.fault_word are the firmware's latched faults (protocol.FaultBit; the unused
#: ones are reserved for faults this daemon does not know yet): every one must stop
STOP_LEVEL_FAULT_BITS = 0xFFFF_FFFF
#: protocol.FwState.FAULT: the firmware's own fault state must stop
FW_FAULT_STATE = 3


class SafetyConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

    # joint range / speed
    soft_range_hysteresis_rad: float = Field(
        default=0.005, ge=0, le=0.1, description="ANGLE_SOFT clears this far back inside the soft range"
    )
    velocity_hysteresis_fraction: float = Field(
        default=0.05, ge=0, lt=0.5, description="VELOCITY clears below (1 - this) * velocity limit"
    )
    overspeed_factor: Annotated[
        float, Within(1.0, 2.0, "", "the firmware trips OVERVELOCITY at 2x: the daemon stops no later")
    ] = Field(default=1.5, ge=1.0, description="OVERSPEED stops above this * profile velocity limit")
    # torque
    torque_limit_fraction: float = Field(
        default=1.0, gt=0, le=1.0, description="tighten the profile torque limit (never loosen)"
    )
    rate_limit_exempt_toward_zero: bool = Field(
        default=True, description="reductions of |tau| toward zero are not rate limited"
    )
    # load cell
    overload_fraction: Annotated[
        float,
        Within(
            1.0,
            1.5,
            "",
            open_lo=True,
            why="a healthy cell reads at most its range; 1.5x is noise many times over",
        ),
    ] = Field(
        default=1.1,
        gt=1.0,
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
    fw_status_timeout_cycles: Annotated[int, Within(2, MAX_STOP_CYCLES, "cycles", _STOP_1S)] = Field(
        default=100, ge=2, description="FW_STATUS_LOST after this many cycles without FW_STATUS"
    )
    # frozen sensors with a live sequence counter (safety/plausibility.py, docs/safety-plausibility.md)
    frozen_identical_frames: Annotated[int, Within(3, MAX_STOP_CYCLES, "frames", _STOP_1S)] = Field(
        default=20,
        ge=3,
        description="CUR_FROZEN / LC_FROZEN after this many consecutive new frames with bit-identical values "
        "(emulator noise/quantum = 15: a healthy sensor repeats 20 times with probability ~1e-30)",
    )
    frozen_encoder_frames: Annotated[int, Within(2, MAX_STOP_CYCLES, "frames", _STOP_1S)] = Field(
        default=10,
        ge=2,
        description="ENC_FROZEN after this many new ENCODER frames repeating the count while the torque "
        "balance excludes rest",
    )
    frozen_encoder_friction_factor: Annotated[
        float, Within(1.0, 1.5, "", "friction is identified to +-15 %; 1.5 is three times that")
    ] = Field(
        default=1.15,
        ge=1.0,
        description="bound on the true static friction as a multiple of the profile's static_nm (the "
        "friction identification uncertainty; the emulator draws +-15 %)",
    )
    frozen_encoder_margin_nm: Annotated[
        float, Within(0.0, 1.0, "N m", "~3x the 0.35 N m of errors it covers, well below static friction")
    ] = Field(
        default=0.35,
        ge=0.0,
        description="N m beyond friction_factor x static friction: torque-gain error (3 % of up to 6 N m), "
        "load-cell tare (0.06 N m) and noise, robot inertia x acceleration while within one count. At "
        "most 1 N m (about 3x that sum, a quarter of the 3.88 N m static friction): with friction_factor "
        "<= 1.5 and static friction <= half the torque limit the threshold stays below the torque limit",
    )
    # CAN
    send_fail_stop_cycles: Annotated[int, Within(1, MAX_STOP_CYCLES, "cycles", _STOP_1S)] = Field(
        default=10, ge=1
    )
    # firmware
    fault_stop_mask: int = Field(
        default=0xFFFF_FFFF,
        ge=0,
        lt=1 << 64,
        description="fault-word bits that stop; others warn. Always contains bits 0-31, the firmware's "
        "latched faults (a firmware that latched a fault holds the motor off: the daemon must stop too); "
        "only the informational bits 32-63 may be chosen",
    )
    fw_fault_states: tuple[int, ...] = Field(
        default=(3,),
        strict=False,  # a TOML array is a list
        description="FW_STATUS.state codes that stop; always contains protocol.FwState.FAULT = 3",
    )
    fw_reset_timeout_cycles: int = Field(
        default=200,
        ge=1,
        le=100_000,
        description="a deferred reset of firmware-latched faults expires after this many cycles",
    )
    # observers
    observer_bound_nm: Annotated[
        float,
        Within(0.0, 100.0, "N m", open_lo=True, why="beyond ~a healthy ankle's voluntary torque: divergence"),
    ] = Field(default=50.0, gt=0)
    # loop timing: a loop behind schedule (or a time jump) for longer than the firmware watchdog
    # (20 ms = 40 periods at 2 kHz) stops; shorter gaps are bridged by the firmware holding the last
    # command, exactly what its watchdog allows, and are counted and warned about (LOOP_OVERRUN).
    overrun_stop_cycles: Annotated[int, Within(1, MAX_STOP_CYCLES, "cycles", _STOP_1S)] = Field(
        default=40, ge=1
    )
    clock_jump_periods: Annotated[float, Within(1.5, MAX_STOP_CYCLES, "periods", _STOP_1S)] = Field(
        default=40.0, ge=1.5
    )
    # shutdown
    shutdown_ramp_s: float = Field(default=0.5, ge=0, le=10.0)

    @field_validator("fault_stop_mask")
    @classmethod
    def _latched_faults_stop(cls, v: int) -> int:
        if v & STOP_LEVEL_FAULT_BITS != STOP_LEVEL_FAULT_BITS and not bounds_lifted():
            raise out_of_range(
                f"0x{v:X}", "masks containing 0xFFFFFFFF", "bits 0-31 are the firmware's latched faults"
            )
        return v

    @field_validator("fw_fault_states")
    @classmethod
    def _fault_state_stops(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if FW_FAULT_STATE not in v and not bounds_lifted():
            raise out_of_range(
                list(v), f"lists containing {FW_FAULT_STATE}", "protocol.FwState.FAULT must stop"
            )
        return v

    def stop_cycle_fields(self) -> dict[str, float]:
        """The count-based stops (cycles / frames / periods at the loop rate) and their values."""
        return {name: getattr(self, name) for name in STOP_CYCLE_FIELDS}


#: the fields whose count, at the loop rate, must stay within STOP_WITHIN_S
STOP_CYCLE_FIELDS = (
    "missing_after_cycles",
    "fw_status_timeout_cycles",
    "frozen_identical_frames",
    "frozen_encoder_frames",
    "send_fail_stop_cycles",
    "overrun_stop_cycles",
    "clock_jump_periods",
)
