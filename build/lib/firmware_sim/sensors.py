"""Sensor models of the emulated robot (design notes "Sensors"; numbers from ``profile.emulator.sensors``).

Pure, float-only per sample; seeded.

* **Joint encoder**: ``counts = round(theta * cpr / 2 pi) + zero_offset_counts`` (``profile.encoder``);
  the daemon recovers ``theta = (counts - zero_offset) 2 pi / cpr`` (quantum 2 pi / 65536 = 9.6e-5 rad).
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
        "_g",
        "_k",
    )

    def __init__(
        self, profile: Profile, rng: np.random.Generator | int | None = 0, noise: bool = True
    ) -> None:
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        s = profile.emulator.sensors
        self.cpr = profile.encoder.counts_per_rev
        self.zero_offset = profile.encoder.zero_offset_counts
        self._k = self.cpr / TWO_PI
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
        self._g = Gauss(gen)

    # --- encoder -----------------------------------------------------------------------------------
    def encoder_counts(self, theta: float) -> int:
        """Quantised joint angle in counts (round half away from zero), zero offset added, wrapped to one
        signed revolution (``ENCODER.angle_counts`` is int16 = +-pi for 2^16 counts/rev)."""
        x = theta * self._k
        c = (int(x + 0.5) if x >= 0.0 else -int(-x + 0.5)) + self.zero_offset
        half = self.cpr >> 1
        c = (c + half) % self.cpr - half  # one revolution, signed (int16 on the wire for 2^16)
        return -32768 if c < -32768 else (32767 if c > 32767 else c)

    def counts_to_theta(self, counts: int) -> float:
        return (counts - self.zero_offset) / self._k

    # --- actuator ----------------------------------------------------------------------------------
    def applied_torque(self, tau_cmd: float) -> float:
        """True joint torque the plant receives for a (clipped) command: ``g tau_cmd``."""
        return self.torque_gain * tau_cmd

    def motor_current(self, tau_cmd: float) -> float:
        """Reported motor current (A): ``tau_cmd / (k_t N)`` + noise."""
        return tau_cmd / self.joint_nm_per_a + self.current_noise_a * self._g.next()

    # --- load cell ---------------------------------------------------------------------------------
    def load_cell(self, tau_int: float) -> tuple[float, bool]:
        """(reported force in N, saturated) for the true interaction torque ``tau_int`` (N m)."""
        f = tau_int / self.lever_arm / self.scale + self.lc_offset_n + self.lc_noise_n * self._g.next()
        r = self.range_n
        if f > r:
            return r, True
        if f < -r:
            return -r, True
        return f, False
