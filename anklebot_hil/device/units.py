"""Sensor and actuator unit models, the one place both sides of the bus convert with.

The daemon reads ``counts -> rad``, ``A -> N m`` and ``N -> N m`` (:meth:`Units.theta`,
:meth:`Units.tau_of_current`, :meth:`Units.tau_of_force`); the emulator (``firmware_sim/sensors.py``)
writes the inverses (:meth:`Units.counts`, :meth:`Units.current_of_tau`, :meth:`Units.force_of_tau`)
and adds its own errors (torque-gain error, noise, tare) on top. Numbers from the device profile.
Pure, float-only per sample.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from anklebot_hil.core.frozen import reduce_by_constructor
from anklebot_hil.device.profile import Profile


@dataclass(frozen=True, slots=True)
class Units:
    """Conversions of one robot (``profile.encoder``, ``profile.actuator``, ``profile.load_cell``)."""

    def __reduce__(self) -> tuple[type, tuple[Any, ...]]:  # copy/pickle, also when compiled
        return reduce_by_constructor(self)

    counts_per_rev: int
    zero_offset_counts: int
    rad_per_count: float  # 2 pi / counts_per_rev
    counts_per_rad: float  # counts_per_rev / 2 pi
    nm_per_a: float  # joint torque per motor amp, k_t N
    lever_arm_m: float
    lc_scale: float
    lc_nm_per_n: float  # scale * lever arm
    lc_offset_n: float  # the profile's tare, subtracted by the daemon
    motor_rad_per_count: float  # motor shaft: 2 pi / motor_encoder.counts_per_rev
    motor_counts_per_joint_rad: float  # ratio * motor counts_per_rev / 2 pi
    ratio: float  # actuator.transmission_ratio

    @classmethod
    def of(cls, profile: Profile) -> Units:
        cpr = profile.encoder.counts_per_rev
        lc = profile.load_cell
        return cls(
            counts_per_rev=cpr,
            zero_offset_counts=profile.encoder.zero_offset_counts,
            rad_per_count=2.0 * math.pi / cpr,
            counts_per_rad=cpr / (2.0 * math.pi),
            nm_per_a=profile.actuator.joint_nm_per_a,
            lever_arm_m=lc.lever_arm_m,
            lc_scale=lc.scale,
            lc_nm_per_n=lc.scale * lc.lever_arm_m,
            lc_offset_n=lc.offset_n,
            motor_rad_per_count=2.0 * math.pi / profile.motor_encoder.counts_per_rev,
            motor_counts_per_joint_rad=profile.actuator.transmission_ratio
            * profile.motor_encoder.counts_per_rev
            / (2.0 * math.pi),
            ratio=profile.actuator.transmission_ratio,
        )

    # --- encoder --------------------------------------------------------------------------------
    def theta(self, counts: int | float) -> float:
        """Joint angle (rad) of an ``ENCODER.angle_counts`` reading."""
        return (counts - self.zero_offset_counts) * self.rad_per_count

    def counts(self, theta: float) -> int:
        """Quantised angle in counts (round half away from zero), zero offset added, wrapped to one
        signed revolution (``ENCODER.angle_counts`` is int16 = +-pi for 2^16 counts/rev)."""
        x = theta * self.counts_per_rad
        c = (int(x + 0.5) if x >= 0.0 else -int(-x + 0.5)) + self.zero_offset_counts
        cpr = self.counts_per_rev
        half = cpr >> 1
        c = (c + half) % cpr - half
        return -32768 if c < -32768 else (32767 if c > 32767 else c)

    def motor_counts(self, theta: float, offset: int = 0) -> int:
        """``MOTOR_CURRENT.motor_counts`` of a joint angle (rad): the motor-side count through the
        transmission, rounded half away from zero, plus ``offset``, mod 2^16."""
        x = theta * self.motor_counts_per_joint_rad
        c = int(x + 0.5) if x >= 0.0 else -int(-x + 0.5)
        return (c + offset) & 0xFFFF

    def motor_angle(self, counts: int) -> float:
        """Motor shaft angle (rad) of an unwrapped motor count."""
        return counts * self.motor_rad_per_count

    # --- actuator -------------------------------------------------------------------------------
    def tau_of_current(self, current_a: float) -> float:
        """Robot torque (N m) from the measured motor current, with the nominal ``k_t N``."""
        return current_a * self.nm_per_a

    def current_of_tau(self, tau_nm: float) -> float:
        """Motor current (A) the drive's current loop sets for a torque command."""
        return tau_nm / self.nm_per_a

    # --- load cell ------------------------------------------------------------------------------
    def tau_of_force(self, force_n: float) -> float:
        """Interaction torque (N m) from a load-cell force, the profile's tare removed."""
        return (force_n - self.lc_offset_n) * self.lc_nm_per_n

    def force_of_tau(self, tau_nm: float) -> float:
        """Ideal load-cell force (N) of an interaction torque, before tare, noise and clipping."""
        return tau_nm / self.lever_arm_m / self.lc_scale
