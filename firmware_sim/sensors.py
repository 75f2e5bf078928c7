"""Sensor models of the emulated robot (design notes "Sensors"; numbers from ``profile.emulator.sensors``).

Pure, float-only per sample; seeded.

* **Joint encoder**: ``counts = round(theta * cpr / 2 pi) + zero_offset_counts`` (``profile.encoder``);
  the daemon recovers ``theta = (counts - zero_offset) 2 pi / cpr`` (quantum 2 pi / 65536 = 9.6e-5 rad).
* **Motor encoder** (the drive's own, motor side): ``round(theta * N * cpr_m / 2 pi) + offset mod 2^16``
  (``profile.motor_encoder``, ``emulator.sensors.motor_encoder_offset_counts``), noise-free and drawing
  no random number: a rigid transmission without backlash.
* **Motor current / torque gain**: the drive's current loop delivers ``i = tau_cmd / (k_t N)`` with the
  *nominal* torque constant, but the true joint torque per amp differs by a seeded gain error
  ``g = 1 + U(-e, e)`` (e = ``torque_gain_error``, 3 %), so the plant receives ``g tau_cmd``. The reported
  current is ``i`` plus noise of ``current_noise_nm / (k_t N)`` A rms; equivalently the report is
  ``tau_true / (k_t N g)`` + noise. A daemon converting current with the nominal ``k_t N`` therefore sees a
  3 % torque error, as on a real drive.
* **Load cell**: ``F = (tau_int / lever_arm) / scale + offset_n + tare_n + noise`` (N), noise
  ``load_cell_noise_n`` rms, clipped to ``+-range_n`` with a saturation flag. ``offset_n`` is the
  profile's tare that the daemon subtracts; ``tare_n`` is the emulator's extra, uncorrected tare error.
"""

from __future__ import annotations

import math

import numpy as np

from anklebot_hil.device.profile import Profile
from anklebot_hil.device.units import Units
from firmware_sim.noise import Gauss

TWO_PI = 2.0 * math.pi


class Sensors:
    """Encoder, motor-current and load-cell models of one robot."""

    __slots__ = (
        "cpr",
        "zero_offset",
        "joint_nm_per_a",
        "torque_gain",
        "current_noise_a",
        "lever_arm",
        "scale",
        "lc_offset_n",
        "lc_noise_n",
        "range_n",
        "motor_offset",
        "_g",
        "_k",
        "units",
    )

    def __init__(
        self, profile: Profile, rng: np.random.Generator | int | None = 0, noise: bool = True
    ) -> None:
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        s = profile.emulator.sensors
        self.cpr = profile.encoder.counts_per_rev
        self.zero_offset = profile.encoder.zero_offset_counts
        self.units = Units.of(profile)  # the daemon's conversions; the emulator writes their inverses
        self._k = self.units.counts_per_rad
        self.joint_nm_per_a = profile.actuator.joint_nm_per_a
        e = s.torque_gain_error
        self.torque_gain = float(1.0 + gen.uniform(-e, e)) if e > 0 else 1.0
        self.current_noise_a = (s.current_noise_nm / self.joint_nm_per_a) if noise else 0.0
        lc = profile.load_cell
        self.lever_arm = lc.lever_arm_m
        self.scale = lc.scale
        self.lc_offset_n = lc.offset_n + s.load_cell_tare_n
        self.lc_noise_n = s.load_cell_noise_n if noise else 0.0
        self.range_n = lc.range_n
        self.motor_offset = s.motor_encoder_offset_counts
        self._g = Gauss(gen)

    # --- encoder -----------------------------------------------------------------------------------
    def encoder_counts(self, theta: float) -> int:
        """Quantised joint angle in counts (round half away from zero), zero offset added, wrapped to one
        signed revolution (``ENCODER.angle_counts`` is int16 = +-pi for 2^16 counts/rev)."""
        return self.units.counts(theta)

    def counts_to_theta(self, counts: int) -> float:
        return self.units.theta(counts)

    def motor_counts(self, theta: float) -> int:
        """``MOTOR_CURRENT.motor_counts`` of the joint angle ``theta`` (no noise, no random number)."""
        return self.units.motor_counts(theta, self.motor_offset)

    # --- actuator ----------------------------------------------------------------------------------
    def applied_torque(self, tau_cmd: float) -> float:
        """True joint torque the plant receives for a (clipped) command: ``g tau_cmd``."""
        return self.torque_gain * tau_cmd

    def motor_current(self, tau_cmd: float) -> float:
        """Reported motor current (A): ``tau_cmd / (k_t N)`` + noise."""
        return self.units.current_of_tau(tau_cmd) + self.current_noise_a * self._g.next()

    # --- load cell ---------------------------------------------------------------------------------
    def load_cell(self, tau_int: float) -> tuple[float, bool]:
        """(reported force in N, saturated) for the true interaction torque ``tau_int`` (N m)."""
        f = self.units.force_of_tau(tau_int) + self.lc_offset_n + self.lc_noise_n * self._g.next()
        r = self.range_n
        if f > r:
            return r, True
        if f < -r:
            return -r, True
        return f, False
