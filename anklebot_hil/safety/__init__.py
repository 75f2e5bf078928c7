"""Safety supervisor: pure, table-driven checks run by the loop every cycle before MOTOR_CMD.

See docs/safety.md for the flag table, the reset semantics and the shutdown ramp.
"""

from __future__ import annotations

from anklebot_hil.safety.config import SafetyConfig
from anklebot_hil.safety.cycle import Decision, SafetyInput
from anklebot_hil.safety.flags import (
    FLAGS,
    LATCH_MASK,
    LIMIT_MASK,
    MASK,
    MASK_NAMES,
    NAMES,
    STOP_MASK,
    WARN_MASK,
    FlagSpec,
    Severity,
    flag_names,
    mask_of,
    severity_of,
)
from anklebot_hil.safety.ramp import ShutdownRamp, ramp_factor
from anklebot_hil.safety.supervisor import FW_LATCHED_MASK, Supervisor

__all__ = [
    "FLAGS",
    "LATCH_MASK",
    "LIMIT_MASK",
    "MASK",
    "MASK_NAMES",
    "NAMES",
    "STOP_MASK",
    "WARN_MASK",
    "FW_LATCHED_MASK",
    "Decision",
    "FlagSpec",
    "SafetyConfig",
    "SafetyInput",
    "Severity",
    "ShutdownRamp",
    "Supervisor",
    "flag_names",
    "mask_of",
    "ramp_factor",
    "severity_of",
]
