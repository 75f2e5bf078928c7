"""The safety flag table: one row of data per flag (bit, name, severity, latching, texts).

Severities (IEC 60601-style graded reaction; libfranka-style split between self-clearing
"contact-like" reflexes and latched "collision-like" stops):

* ``WARN``  - publish and log; the command is untouched.
* ``LIMIT`` - saturate the command (the supervisor's torque policies); clears itself.
* ``STOP``  - zero torque and disable the motor in the detecting cycle; latched until
  :meth:`Supervisor.request_reset`, which is refused while the cause persists.

Bits stay below 53 so the mask is exact in the float64 ``flags`` record column. Append only:
the bit of a flag never changes (logs and dashboards decode by bit).

``condition`` and ``reaction`` are ``str.format`` templates filled by
:meth:`Supervisor.describe` with the thresholds in force (keys: see ``Supervisor.thresholds``).
``latency_cycles`` is the stated detection latency counted from the cycle whose input shows the
condition (0 = the same cycle); the measured latency is left to the integration tests.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum


class Severity(IntEnum):
    OK = 0
    WARN = 1
    LIMIT = 2
    STOP = 3


@dataclass(frozen=True, slots=True)
class FlagSpec:
    bit: int
    name: str
    severity: Severity
    latching: bool
    condition: str
    reaction: str
    latency_cycles: int = 0
    latency_note: str = ""


W, L, S = Severity.WARN, Severity.LIMIT, Severity.STOP
_SAT = "torque saturated (see policy)"
_STOP = "tau = 0, motor disabled"
_FWR = "; reset deferred until the firmware clears it"

#: The table. Order = bit order.
FLAGS: tuple[FlagSpec, ...] = (
    # --- joint range and speed -----------------------------------------------------------------
    FlagSpec(0, "ANGLE_SOFT", L, False,
             "theta outside soft range [{soft_min:.3f}, {soft_max:.3f}] rad "
             "(clears {soft_hyst:.3f} rad inside)",
             "torque only toward the range centre (outward component clipped to 0)"),
    FlagSpec(1, "ANGLE_HARD", S, True,
             "theta outside hard range [{hard_min:.3f}, {hard_max:.3f}] rad", _STOP),
    FlagSpec(2, "VELOCITY", L, False,
             "|dtheta| > {vel_lim:.3f} rad/s (clears below {vel_clear:.3f})",
             "torque may only oppose the motion (tau * dtheta <= 0)"),
    FlagSpec(3, "OVERSPEED", S, True, "|dtheta| > {vel_stop:.3f} rad/s", _STOP),
    # --- torque command ------------------------------------------------------------------------
    FlagSpec(4, "TORQUE_SAT", L, False,
             "|tau_requested| > {tau_lim:.3f} N m", "clipped to +-{tau_lim:.3f} N m"),
    FlagSpec(5, "TORQUE_RATE", L, False,
             "|tau - tau_previous| > {tau_step:.4f} N m per cycle ({tau_rate:.0f} N m/s)",
             "clipped to tau_previous +- step{rate_exempt}"),
    FlagSpec(6, "TORQUE_NONFINITE", S, True, "tau_requested or tau_previous is NaN/inf", _STOP),
    # --- sensors -------------------------------------------------------------------------------
    FlagSpec(7, "SENSOR_NONFINITE", S, True, "theta, dtheta or load-cell force is NaN/inf", _STOP),
    FlagSpec(8, "LC_OVERLOAD", S, True,
             "|F_lc| > {lc_overload:.1f} N ({overload_pct:.0f} % of range: beyond what a healthy, "
             "saturating cell can report)", _STOP),
    FlagSpec(9, "LC_SATURATED", L, False,
             "load-cell saturation bit set or |F_lc| >= {lc_range:.1f} N (range)",
             "|tau| clipped to {lc_tau:.2f} N m (rated force x lever arm x {lc_tau_frac:.2f}): the AFO is "
             "not loaded further"),
    FlagSpec(10, "ENC_STALE", W, False, "no new ENCODER frame for > {stale_after} cycle(s)", "publish, log"),
    FlagSpec(11, "ENC_MISSING", S, True, "no new ENCODER frame for > {missing_after} cycles", _STOP,
             0, "raised on the cycle the age exceeds the bound"),
    FlagSpec(12, "ENC_GAP", W, False, "ENCODER sequence jump != +1 this cycle", "publish, log"),
    FlagSpec(13, "CUR_STALE", W, False, "no new MOTOR_CURRENT frame for > {stale_after} cycle(s)",
             "publish, log"),
    FlagSpec(14, "CUR_MISSING", S, True, "no new MOTOR_CURRENT frame for > {missing_after} cycles",
             _STOP, 0, "raised on the cycle the age exceeds the bound"),
    FlagSpec(15, "CUR_GAP", W, False, "MOTOR_CURRENT sequence jump != +1 this cycle", "publish, log"),
    FlagSpec(16, "LC_STALE", W, False, "no new LOAD_CELL frame for > {stale_after} cycle(s)", "publish, log"),
    FlagSpec(17, "LC_MISSING", S, True, "no new LOAD_CELL frame for > {missing_after} cycles", _STOP,
             0, "raised on the cycle the age exceeds the bound"),
    FlagSpec(18, "LC_GAP", W, False, "LOAD_CELL sequence jump != +1 this cycle", "publish, log"),
    # --- CAN -----------------------------------------------------------------------------------
    FlagSpec(19, "CAN_SEND_FAIL", W, False, "a send failed (reported in the next cycle's input)",
             "publish, log", 1, "the send follows evaluate(), so it is seen one cycle later"),
    FlagSpec(20, "CAN_TX_LOST", S, True, "sends failed in >= {send_fail_stop} consecutive cycles",
             _STOP, 1, "as CAN_SEND_FAIL"),
    FlagSpec(21, "CAN_BUS_OFF", S, True, "controller reports bus-off", _STOP),
    FlagSpec(22, "CAN_ERROR_FRAME", W, False, "error frames received this cycle", "publish, log"),
    FlagSpec(23, "CAN_TX_QUEUE_FULL", W, False, "transmit queue full this cycle", "publish, log"),
    # --- firmware ------------------------------------------------------------------------------
    FlagSpec(24, "FW_FAULT", S, True, "FW_STATUS fault word & {fault_stop_mask} != 0", _STOP + _FWR),
    FlagSpec(25, "FW_FAULT_MINOR", W, False, "fault word & {fault_warn_mask} != 0", "publish, log"),
    FlagSpec(26, "FW_STATE_FAULT", S, True, "FW_STATUS state in {fw_fault_states}", _STOP + _FWR),
    FlagSpec(27, "FW_ESTOP", S, True, "E-stop pressed (MOTOR_CURRENT.estop)", _STOP),
    FlagSpec(28, "FW_REBOOT", S, True, "firmware reboot seen: fw_reboots changed (event)", _STOP),
    FlagSpec(29, "FW_STATUS_LOST", S, True, "no FW_STATUS for > {fw_status_timeout} cycles", _STOP),
    # --- observers -----------------------------------------------------------------------------
    FlagSpec(30, "OBS_NONFINITE", W, False, "an observer estimate is NaN/inf", "publish, log"),
    FlagSpec(31, "OBS_DIVERGED", W, False, "an observer estimate |d| > {obs_bound:.1f} N m",
             "publish, log"),
    # --- loop timing ---------------------------------------------------------------------------
    FlagSpec(32, "LOOP_OVERRUN", W, False, "overrun streak >= 1", "publish, log"),
    FlagSpec(33, "OVERRUN_STREAK", S, True, "overrun streak >= {overrun_stop} cycles", _STOP),
    FlagSpec(34, "CLOCK_BACKWARDS", S, True, "cycle dt <= 0 or not finite (event)", _STOP),
    FlagSpec(35, "CLOCK_JUMP", S, True, "cycle dt > {clock_jump} periods (event)", _STOP),
    FlagSpec(36, "MALFORMED_FRAME", W, False, "malformed frames this cycle (counted)", "publish, log, count"),
    # --- daemon --------------------------------------------------------------------------------
    FlagSpec(37, "STAGING_FAILED", W, False,
             "an acknowledged experiment/parameter change failed while being prepared (event, counted)",
             "publish, log, operator event; the previous set keeps running"),
    # --- sensor plausibility: frozen value, live sequence counter (safety/plausibility.py) -------
    FlagSpec(38, "ENC_FROZEN", S, True,
             "ENCODER count unchanged while the motor encoder (motor angle / ratio, same tick) moved "
             "more than {xcheck_bound:.4f} rad from it (lost motion + one count of each); or unchanged "
             "over {frozen_enc} new frames while |tau_r + tau_lc| > {frozen_tau:.2f} N m (beyond static "
             "friction: the joint cannot be at rest)", _STOP,
             0, "raised on the frame that shows it"),
    FlagSpec(39, "CUR_FROZEN", S, True,
             "{frozen_n} consecutive new MOTOR_CURRENT frames bit-identical while the drive is enabled",
             _STOP, 0, "raised on the frame that reaches the count"),
    FlagSpec(40, "LC_FROZEN", S, True,
             "{frozen_n} consecutive new LOAD_CELL frames bit-identical (not saturated)", _STOP,
             0, "raised on the frame that reaches the count"),
    # --- outputs (io/io_process.py) ----------------------------------------------------------
    FlagSpec(41, "LOG_WRITE_FAILED", W, False,
             "the MCAP log cannot be written (disk full, file too large, I/O error): logging stopped "
             "(state, from then on)", "publish, status, journal, non-zero exit; the loop keeps controlling"),
    # --- sensor plausibility: the two encoders disagree (safety/plausibility.py) ---------------
    FlagSpec(42, "ENC_MISMATCH", S, True,
             "joint and motor encoder (motor angle / ratio, same tick) differ by more than "
             "{xcheck_bound:.4f} rad from their first agreement while the joint count moved (a frozen "
             "motor encoder, a slipping transmission, a joint-encoder jump)", _STOP,
             0, "raised on the frame that shows it"),
)  # fmt: skip

N_FLAGS = len(FLAGS)
NAMES: tuple[str, ...] = tuple(f.name for f in FLAGS)
BY_NAME: dict[str, FlagSpec] = {f.name: f for f in FLAGS}
#: ``MASK["ANGLE_HARD"] == 1 << 1``
MASK: dict[str, int] = {f.name: 1 << f.bit for f in FLAGS}
#: ``MASK_NAMES[1 << 1] == "ANGLE_HARD"`` (bit value -> name, for decoders/publishers)
MASK_NAMES: dict[int, str] = {1 << f.bit: f.name for f in FLAGS}


def _mask_of(pred: Callable[[FlagSpec], bool]) -> int:
    m = 0
    for f in FLAGS:
        if pred(f):
            m |= 1 << f.bit
    return m


WARN_MASK = _mask_of(lambda f: f.severity == Severity.WARN)
LIMIT_MASK = _mask_of(lambda f: f.severity == Severity.LIMIT)
STOP_MASK = _mask_of(lambda f: f.severity == Severity.STOP)
LATCH_MASK = _mask_of(lambda f: f.latching)
ALL_MASK = (1 << N_FLAGS) - 1


def _check_table() -> None:
    """Import-time invariants: dense bits in order, unique names, < 53 bits, STOP => latching."""
    for i, f in enumerate(FLAGS):
        if f.bit != i:
            raise AssertionError(f"flag {f.name}: bit {f.bit} != position {i}")
        if f.severity == Severity.STOP and not f.latching:
            raise AssertionError(f"flag {f.name}: stop-level flags must latch")
        if not 0 <= f.latency_cycles <= 2:
            raise AssertionError(f"flag {f.name}: stated latency must be 0-2 cycles")
    if len(BY_NAME) != N_FLAGS:
        raise AssertionError("duplicate flag names")
    if N_FLAGS > 53:
        raise AssertionError("more than 53 flags do not fit exactly in a float64 record column")


_check_table()

# Per-flag masks as module constants (plain ints, for the hot loop).
ANGLE_SOFT = MASK["ANGLE_SOFT"]
ANGLE_HARD = MASK["ANGLE_HARD"]
VELOCITY = MASK["VELOCITY"]
OVERSPEED = MASK["OVERSPEED"]
TORQUE_SAT = MASK["TORQUE_SAT"]
TORQUE_RATE = MASK["TORQUE_RATE"]
TORQUE_NONFINITE = MASK["TORQUE_NONFINITE"]
SENSOR_NONFINITE = MASK["SENSOR_NONFINITE"]
LC_OVERLOAD = MASK["LC_OVERLOAD"]
LC_SATURATED = MASK["LC_SATURATED"]
ENC_STALE = MASK["ENC_STALE"]
ENC_MISSING = MASK["ENC_MISSING"]
ENC_GAP = MASK["ENC_GAP"]
CUR_STALE = MASK["CUR_STALE"]
CUR_MISSING = MASK["CUR_MISSING"]
CUR_GAP = MASK["CUR_GAP"]
LC_STALE = MASK["LC_STALE"]
LC_MISSING = MASK["LC_MISSING"]
LC_GAP = MASK["LC_GAP"]
CAN_SEND_FAIL = MASK["CAN_SEND_FAIL"]
CAN_TX_LOST = MASK["CAN_TX_LOST"]
CAN_BUS_OFF = MASK["CAN_BUS_OFF"]
CAN_ERROR_FRAME = MASK["CAN_ERROR_FRAME"]
CAN_TX_QUEUE_FULL = MASK["CAN_TX_QUEUE_FULL"]
FW_FAULT = MASK["FW_FAULT"]
FW_FAULT_MINOR = MASK["FW_FAULT_MINOR"]
FW_STATE_FAULT = MASK["FW_STATE_FAULT"]
FW_ESTOP = MASK["FW_ESTOP"]
FW_REBOOT = MASK["FW_REBOOT"]
FW_STATUS_LOST = MASK["FW_STATUS_LOST"]
OBS_NONFINITE = MASK["OBS_NONFINITE"]
OBS_DIVERGED = MASK["OBS_DIVERGED"]
LOOP_OVERRUN = MASK["LOOP_OVERRUN"]
OVERRUN_STREAK = MASK["OVERRUN_STREAK"]
CLOCK_BACKWARDS = MASK["CLOCK_BACKWARDS"]
CLOCK_JUMP = MASK["CLOCK_JUMP"]
MALFORMED_FRAME = MASK["MALFORMED_FRAME"]
STAGING_FAILED = MASK["STAGING_FAILED"]
ENC_FROZEN = MASK["ENC_FROZEN"]
CUR_FROZEN = MASK["CUR_FROZEN"]
LC_FROZEN = MASK["LC_FROZEN"]
LOG_WRITE_FAILED = MASK["LOG_WRITE_FAILED"]
ENC_MISMATCH = MASK["ENC_MISMATCH"]


def flag_names(mask: int) -> list[str]:
    """Names of the flags set in ``mask``, in bit order (unknown high bits are ignored)."""
    return [f.name for f in FLAGS if (mask >> f.bit) & 1]


def mask_of(*names: str) -> int:
    """Bitmask of the named flags (``KeyError`` on an unknown name)."""
    m = 0
    for n in names:
        m |= MASK[n]
    return m


def severity_of(mask: int) -> Severity:
    """Highest severity among the flags in ``mask``."""
    if mask & STOP_MASK:
        return Severity.STOP
    if mask & LIMIT_MASK:
        return Severity.LIMIT
    if mask & WARN_MASK:
        return Severity.WARN
    return Severity.OK
