"""What the loop and the safety supervisor exchange every cycle: the preallocated
:class:`SafetyInput` the loop fills and the one :class:`Decision` that
:meth:`~anklebot_hil.safety.supervisor.Supervisor.evaluate` mutates and returns."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field


@dataclass(slots=True)
class SafetyInput:
    """What the loop fills every cycle (SI units: rad, rad/s, N m, N, s; ages and counts are ints).

    Counters marked "delta" are counts since the previous cycle: the loop adds to them while it
    drains/sends and zeroes them after :meth:`Supervisor.evaluate`.
    """

    t: float = 0.0  # controller time (s); informational, not checked
    # joint state: encoder angle (rad), the daemon's filtered velocity (rad/s)
    theta: float = 0.0
    dtheta: float = 0.0
    # torque (N m): controller request this cycle, command actually sent last cycle (0 if disabled)
    tau_requested: float = 0.0
    tau_previous: float = 0.0
    # load cell: reported force (N, before tare), the frame's saturation bit
    load_cell_force_n: float = 0.0
    load_cell_saturated: bool = False
    # motor current (A, as reported) and the drive's "enabled" bit (MOTOR_CURRENT.enabled)
    motor_current_a: float = 0.0
    motor_enabled_fw: bool = False
    # motor-side encoder (rad of the motor shaft, continuous; NaN = none), sampled with the current
    motor_angle_rad: float = float("nan")
    # sequence numbers (firmware tick mod 256) of the latest encoder and current samples
    seq_encoder: int = -1
    seq_current: int = -1
    # freshness: cycles since the last NEW frame of the type (0 = a new frame this cycle)
    age_encoder: int = 0
    age_current: int = 0
    age_load_cell: int = 0
    # sequence gaps (jumps != +1) seen this cycle, per type
    gaps_encoder: int = 0
    gaps_current: int = 0
    gaps_load_cell: int = 0
    # CAN (deltas), bus-off as a state
    can_send_failures: int = 0
    can_error_frames: int = 0
    can_tx_queue_full: int = 0
    can_bus_off: bool = False
    malformed_frames: int = 0
    staging_failures: int = 0  # acknowledged staged changes that failed this cycle (delta)
    log_write_failed: bool = False  # the I/O process could not write the MCAP log (state)
    # firmware: latest FW_STATUS fault word and state; E-stop pressed now (MOTOR_CURRENT.estop)
    fw_fault_word: int = 0
    fw_state: int = 1  # protocol.FwState.READY
    fw_estop: bool = False
    fw_reboots: int = 0  # cumulative reboots seen; any change raises FW_REBOOT for that cycle
    fw_status_age: int = 0  # cycles since the last FW_STATUS frame
    # the observer estimates (N m), record.ESTIMATE_FIELDS order; any sequence of floats
    estimates: Sequence[float] = field(default_factory=lambda: [0.0] * 6)
    # loop timing: consecutive overrun cycles; time since the previous cycle (s)
    overrun_streak: int = 0
    dt: float = 0.0


@dataclass(slots=True)
class Decision:
    """The supervisor's verdict for one cycle (one instance, mutated in place)."""

    tau_out: float = 0.0  # torque to send
    motor_enable: bool = False  # False while any stop-level flag is active or latched
    flags: int = 0  # active | latched (publish/record this)
    severity: int = 0  # Severity of ``flags`` (0 ok, 1 warn, 2 limit, 3 stop)
    raised: int = 0  # bits set now and not in the previous cycle's ``flags``
    cleared: int = 0  # bits in the previous cycle's ``flags`` and not now
    latched: int = 0  # latched (stop-level) bits awaiting a reset
    active: int = 0  # conditions present this cycle (the "causes")
    obs_bad: int = 0  # bit i: estimate i (record.ESTIMATE_FIELDS order) non-finite or out of bound
    cycle: int = 0  # evaluate() calls so far, including this one
