"""Frozen-sensor plausibility checks: a value that stops changing while its frame counter keeps running.

Pure and allocation-free per cycle (floats, ints). Called by :meth:`Supervisor.evaluate`; the flags
(``ENC_FROZEN``, ``CUR_FROZEN``, ``LC_FROZEN``) are stop-level and latched. Bounds and their
justification: ``docs/safety-plausibility.md``.

* **Motor current, load cell** (noisy, quantised): ``n`` consecutive *new* frames with bit-identical
  values. A healthy sensor with white noise ``sigma`` and quantum ``q`` repeats its value ``n`` times
  with probability about ``(q / (sqrt(2 pi) sigma))**(n-1) / sqrt(n)`` (see :func:`repeat_probability`).
  The current is only judged while the firmware reports the motor enabled (a disabled drive may report
  a clean 0 A); the load cell not while saturated (a saturated cell legitimately reports its range).
* **Encoder** (noise-free: a joint at rest, e.g. held by friction, has a constant count): an unchanged
  count is evidence of a fault only when the robot-side torque balance says the joint cannot be at rest.
  At rest the robot-side equation (``I_r th'' + B_r th' + tau_f + tau_stop = tau_r + tau_int``,
  ``firmware_sim/plant.py``; paper Eq. 3 split at the load cell) reduces to ``tau_f = tau_r + tau_int``
  with ``|tau_f| <= tau_s`` (static friction, Eq. 4) inside the hard range. So ``n`` consecutive new
  ENCODER frames with the same count while ``|tau_r + tau_lc| > friction_factor * tau_s + margin``
  in every one of them -> ``ENC_FROZEN``. Departure from a pure "no change" test: the torque evidence
  is required because the encoder has no noise to lose. Limit: a joint creeping under kinetic friction
  has ``|R| ~ tau_c + (tau_v + B_r)|v|``, inside the band a joint at rest may hold, and the load cell's
  change is the patient's to make; so a frozen encoder on a slowly moving joint is not detected before it
  is 0.05 rad off by this rule alone (issue #36; docs/safety-plausibility.md). Hence:
* **Encoder cross-check** (the drive's motor-side encoder, ``MOTOR_CURRENT.motor_counts``): joint angle
  and motor angle / ratio of the same firmware tick (paired by sequence number, up to 7 ticks apart)
  differ by a constant plus the transmission's lost motion (backlash, compliance). The first pair sets
  the constant; a later pair off it by more than ``motor_encoder.lost_motion_rad`` plus one count of
  each encoder is a failed sensor, whatever the friction and the patient: ``ENC_FROZEN`` if the joint
  count has not changed since the last pair within the bound, else ``ENC_MISMATCH``. The state holds
  until the next pair (a reset is refused while they disagree); a firmware reboot (the drive's count
  restarts) takes a new constant. Noise-free on both sides, so one pair is enough.
"""

from __future__ import annotations

import math

from anklebot_hil.device.profile import Profile
from anklebot_hil.safety import flags as F
from anklebot_hil.safety.config import SafetyConfig

_RING = 8  # ticks of skew between ENCODER and MOTOR_CURRENT that still pair (power of two)
_MASK = _RING - 1


def repeat_probability(sigma: float, quantum: float, n: int) -> float:
    """Probability that ``n`` independent samples of ``N(mu, sigma^2)``, quantised to ``quantum``, all
    fall in the same bin (worst case over ``mu``; valid for ``quantum << sigma``):
    ``sum_b p_b^n ~= q^(n-1) / ((2 pi sigma^2)^((n-1)/2) sqrt(n))``."""
    if sigma <= 0.0:
        return 1.0
    return (quantum / (math.sqrt(2.0 * math.pi) * sigma)) ** (n - 1) / math.sqrt(n)


class FrozenSensorCheck:
    """Per-sensor repeat counters; :meth:`update` returns the frozen-sensor flag bits for one cycle."""

    __slots__ = (
        "n_identical",
        "n_encoder",
        "torque_bound_nm",
        "_nm_per_a",
        "_lc_gain",
        "_lc_offset",
        "_lc_range",
        "_enc_last",
        "_enc_n",
        "_cur_last",
        "_cur_n",
        "_lc_last",
        "_lc_n",
        "xcheck_bound_rad",
        "_inv_ratio",
        "_j_seq",
        "_j_val",
        "_m_seq",
        "_m_val",
        "_j_at",
        "_m_at",
        "_calls",
        "_offset",
        "_agree_theta",
        "_xcheck",
    )

    def __init__(self, profile: Profile, cfg: SafetyConfig) -> None:
        self.n_identical = cfg.frozen_identical_frames
        self.n_encoder = cfg.frozen_encoder_frames
        self.torque_bound_nm = (
            cfg.frozen_encoder_friction_factor * profile.friction.static_nm + cfg.frozen_encoder_margin_nm
        )
        self._nm_per_a = profile.actuator.joint_nm_per_a
        lc = profile.load_cell
        self._lc_gain = lc.scale * lc.lever_arm_m
        self._lc_offset = lc.offset_n
        self._lc_range = lc.range_n
        # cross-check: lost motion + one joint count + one motor count (seen at the joint)
        ratio = profile.actuator.transmission_ratio
        self._inv_ratio = 1.0 / ratio
        self.xcheck_bound_rad = (
            profile.motor_encoder.lost_motion_rad
            + 2.0 * math.pi / profile.encoder.counts_per_rev
            + 2.0 * math.pi / (profile.motor_encoder.counts_per_rev * ratio)
        )
        self._j_seq = [-1] * _RING  # joint angle per tick (seq & 7): seq, value
        self._j_val = [0.0] * _RING
        self._m_seq = [-2] * _RING  # motor angle / ratio per tick
        self._m_val = [0.0] * _RING
        self._j_at = [0] * _RING  # update() call that stored the entry (a seq repeats every 256 ticks)
        self._m_at = [0] * _RING
        self._calls = 0
        self.reset()

    def reset(self) -> None:
        nan = math.nan
        self._enc_last = nan
        self._enc_n = 0  # consecutive new ENCODER frames: same angle and torque beyond the bound
        self._cur_last = nan
        self._cur_n = 0  # consecutive new MOTOR_CURRENT frames equal to the previous one
        self._lc_last = nan
        self._lc_n = 0
        self.reanchor()

    def reanchor(self) -> None:
        """Forget the joint/motor constant (the next pair sets it): the drive's count restarted."""
        for i in range(_RING):
            self._j_seq[i] = -1
            self._m_seq[i] = -2
        self._offset = math.nan
        self._agree_theta = math.nan
        self._xcheck = 0

    @property
    def counts(self) -> tuple[int, int, int]:
        """(encoder, current, load cell) evidence counters (for tests and status)."""
        return self._enc_n, self._cur_n, self._lc_n

    def update(
        self,
        age_encoder: int,
        theta: float,
        age_current: int,
        current_a: float,
        motor_enabled_fw: bool,
        age_load_cell: int,
        force_n: float,
        saturated: bool,
        seq_encoder: int = -1,
        seq_current: int = -1,
        motor_angle_rad: float = math.nan,
    ) -> int:
        """Advance the counters on the new frames of this cycle (``age == 0``); returns the active bits.
        ``motor_angle_rad`` NaN: no motor encoder (no cross-check)."""
        out = 0
        # --- encoder cross-check: pair the two encoders' samples of one tick (stored <= _RING calls ago)
        pj = pm = math.nan
        n = self._calls = self._calls + 1
        if age_encoder == 0 and seq_encoder >= 0:
            i = seq_encoder & _MASK
            self._j_seq[i] = seq_encoder
            self._j_val[i] = theta
            self._j_at[i] = n
            if self._m_seq[i] == seq_encoder and n - self._m_at[i] < _RING:
                pj = theta
                pm = self._m_val[i]
        if age_current == 0 and seq_current >= 0 and motor_angle_rad == motor_angle_rad:
            i = seq_current & _MASK
            m = motor_angle_rad * self._inv_ratio
            self._m_seq[i] = seq_current
            self._m_val[i] = m
            self._m_at[i] = n
            if self._j_seq[i] == seq_current and n - self._j_at[i] < _RING:
                pj = self._j_val[i]
                pm = m
        if pj == pj:
            d = pj - pm
            off = self._offset
            if off != off:
                self._offset = off = d
            d -= off
            if -self.xcheck_bound_rad <= d <= self.xcheck_bound_rad:
                self._xcheck = 0
                self._agree_theta = pj
            elif not self._xcheck:  # the first pair beyond the bound says which sensor stood still
                self._xcheck = F.ENC_FROZEN if pj == self._agree_theta else F.ENC_MISMATCH
        out |= self._xcheck
        lc_ok = not saturated and -self._lc_range < force_n < self._lc_range
        # --- load cell: bit-identical repeats
        if age_load_cell == 0:
            self._lc_n = self._lc_n + 1 if lc_ok and force_n == self._lc_last else 0
            self._lc_last = force_n
        if self._lc_n >= self.n_identical - 1:
            out |= F.LC_FROZEN
        # --- motor current: bit-identical repeats while the drive is enabled
        if age_current == 0:
            self._cur_n = self._cur_n + 1 if motor_enabled_fw and current_a == self._cur_last else 0
            self._cur_last = current_a
        if self._cur_n >= self.n_identical - 1:
            out |= F.CUR_FROZEN
        # --- encoder: unchanged count while the torque balance excludes rest
        if age_encoder == 0:
            r = current_a * self._nm_per_a + (force_n - self._lc_offset) * self._lc_gain
            b = self.torque_bound_nm
            if theta == self._enc_last and lc_ok and (r > b or r < -b):
                self._enc_n += 1
            else:
                self._enc_n = 0
            self._enc_last = theta
        if self._enc_n >= self.n_encoder:
            out |= F.ENC_FROZEN
        return out
