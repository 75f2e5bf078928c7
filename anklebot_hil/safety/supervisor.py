"""The safety supervisor: pure, table-driven, evaluated every cycle before MOTOR_CMD is sent.

No CAN, Zenoh, files or logging. The loop fills the preallocated :class:`SafetyInput`
``supervisor.input`` every cycle and calls :meth:`Supervisor.evaluate`,
which mutates and returns the supervisor's single :class:`Decision`. Per cycle nothing is
allocated beyond Python floats/ints: flags are an integer bitmask (:mod:`.flags`).

Torque pipeline (in this order):

1. non-finite ``tau_req``/``tau_prev`` -> TORQUE_NONFINITE (stop);
2. soft-range policy: while ANGLE_SOFT is active the torque may only point toward the centre of
   the soft range (the outward component is clipped to 0); the restoring torque is kept so the
   impedance controller can bring the ankle back;
3. velocity policy: while VELOCITY is active the torque may only oppose the motion;
4. magnitude: clipped to the (possibly tightened) actuator torque limit;
5. rate: clipped to ``tau_prev +- rate_limit * Ts``; by default reductions of ``|tau|`` toward
   zero are exempt (a safe direction); ``tau_prev`` is taken as 0 when the motor was disabled
   last cycle, so a restart after a reset always ramps up;
6. any stop-level flag (active or latched) -> ``tau = 0`` and ``motor_enable = False`` in the same
   cycle.

The final output is hard-clipped to the actuator limit whatever the input.

Not thread safe: call :meth:`evaluate` and :meth:`request_reset` from the loop thread only.
"""

from __future__ import annotations

from collections.abc import Sequence
from math import isfinite

from anklebot_hil.device.profile import Profile
from anklebot_hil.safety import flags as F
from anklebot_hil.safety.config import SafetyConfig
from anklebot_hil.safety.cycle import Decision, SafetyInput
from anklebot_hil.safety.flags import FLAGS, LATCH_MASK, LIMIT_MASK, N_FLAGS, STOP_MASK, WARN_MASK
from anklebot_hil.safety.plausibility import FrozenSensorCheck

_U64 = (1 << 64) - 1
#: Flags whose cause the firmware latches until MOTOR_CMD.reset_faults (reset deferred, see request_reset).
FW_LATCHED_MASK = F.FW_FAULT | F.FW_STATE_FAULT


class Supervisor:
    """Safety supervisor for one device profile at loop period ``ts`` (s)."""

    def __init__(self, profile: Profile, ts: float, config: SafetyConfig | None = None) -> None:
        if not (isfinite(ts) and ts > 0.0):
            raise ValueError(f"ts must be a positive finite period, got {ts!r}")
        cfg = config if config is not None else SafetyConfig()
        self.profile = profile
        self.ts = float(ts)
        self.config = cfg
        rom = profile.range_of_motion
        act = profile.actuator
        self._soft_min = rom.soft_min_rad
        self._soft_max = rom.soft_max_rad
        self._soft_centre = 0.5 * (rom.soft_min_rad + rom.soft_max_rad)
        self._soft_hyst = cfg.soft_range_hysteresis_rad
        self._hard_min = rom.hard_min_rad
        self._hard_max = rom.hard_max_rad
        self._vel_lim = rom.velocity_limit_rad_s
        self._vel_clear = rom.velocity_limit_rad_s * (1.0 - cfg.velocity_hysteresis_fraction)
        self._vel_stop = rom.velocity_limit_rad_s * cfg.overspeed_factor
        self._tau_lim = act.torque_limit_nm * cfg.torque_limit_fraction
        self._tau_step = act.torque_rate_limit_nm_per_s * self.ts
        self._exempt = cfg.rate_limit_exempt_toward_zero
        self._lc_range = profile.load_cell.range_n
        self._lc_overload = profile.load_cell.range_n * cfg.overload_fraction
        self._lc_tau = (
            profile.load_cell.range_n * profile.load_cell.lever_arm_m * cfg.saturation_torque_fraction
        )
        self._missing_after = cfg.missing_after_cycles
        self._stale_after = cfg.stale_after_cycles
        self._status_timeout = cfg.fw_status_timeout_cycles
        self._send_fail_stop = cfg.send_fail_stop_cycles
        self._fault_stop_mask = cfg.fault_stop_mask
        self._fault_warn_mask = ~cfg.fault_stop_mask & _U64
        self._fault_states = frozenset(cfg.fw_fault_states)
        self._obs_bound = cfg.observer_bound_nm
        self._overrun_stop = cfg.overrun_stop_cycles
        self._dt_jump = cfg.clock_jump_periods * self.ts
        self.frozen = FrozenSensorCheck(profile, cfg)

        self.decision = Decision()
        self.raise_counts: list[int] = [0] * N_FLAGS  # times each flag was newly raised
        self.malformed_total = 0
        self._active = 0
        self._latched = 0
        self._flags = 0
        self._send_fail_streak = 0
        self._cycle = 0
        self._was_enabled = False
        self._reboots = 0
        self._fw_window = 0  # cycles left for the firmware to confirm a deferred reset
        self._fw_window_len = cfg.fw_reset_timeout_cycles
        #: the loop's preallocated input (fill it every cycle, pass it to :meth:`evaluate`)
        self.input = self.new_input()

    # ------------------------------------------------------------------ setup / introspection
    def new_input(self) -> SafetyInput:
        """A healthy-looking input for this loop period (allocate once, then mutate)."""
        return SafetyInput(dt=self.ts)

    @property
    def thresholds(self) -> dict[str, object]:
        """The thresholds in force (keys used by the flag-table templates)."""
        return {
            "soft_min": self._soft_min,
            "soft_max": self._soft_max,
            "soft_hyst": self._soft_hyst,
            "hard_min": self._hard_min,
            "hard_max": self._hard_max,
            "vel_lim": self._vel_lim,
            "vel_clear": self._vel_clear,
            "vel_stop": self._vel_stop,
            "tau_lim": self._tau_lim,
            "tau_step": self._tau_step,
            "tau_rate": self._tau_step / self.ts,
            "rate_exempt": " (reductions toward 0 exempt)" if self._exempt else "",
            "lc_range": self._lc_range,
            "lc_overload": self._lc_overload,
            "overload_pct": 100.0 * self.config.overload_fraction,
            "lc_tau": self._lc_tau,
            "lc_tau_frac": self.config.saturation_torque_fraction,
            "missing_after": self._missing_after,
            "stale_after": self._stale_after,
            "fw_status_timeout": self._status_timeout,
            "send_fail_stop": self._send_fail_stop,
            "fault_stop_mask": f"0x{self._fault_stop_mask:X}",
            "fault_warn_mask": f"0x{self._fault_warn_mask:X}",
            "fw_fault_states": sorted(self._fault_states) or "{} (none configured)",
            "obs_bound": self._obs_bound,
            "overrun_stop": self._overrun_stop,
            "clock_jump": self.config.clock_jump_periods,
            "frozen_n": self.frozen.n_identical,
            "frozen_enc": self.frozen.n_encoder,
            "frozen_tau": self.frozen.torque_bound_nm,
            "xcheck_bound": self.frozen.xcheck_bound_rad,
        }

    def describe(self) -> str:
        """The flag table as Markdown, with this supervisor's thresholds filled in."""
        th = self.thresholds

        def cell(text: str) -> str:
            return text.format(**th).replace("|", "\\|")

        rows = [
            "| bit | flag | condition | severity | reaction | latching | stated latency (cycles) "
            "| measured detection latency (cycles) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for f in FLAGS:
            latch = "latched until reset" if f.latching else "self-clearing"
            lat = str(f.latency_cycles) + (f" ({f.latency_note})" if f.latency_note else "")
            rows.append(
                f"| {f.bit} | `{f.name}` | {cell(f.condition)} | {f.severity.name.lower()} "
                f"| {cell(f.reaction)} | {latch} | {lat} | see tests |"
            )
        return "\n".join(rows)

    @staticmethod
    def flag_names(mask: int) -> list[str]:
        return F.flag_names(mask)

    @property
    def latched(self) -> int:
        return self._latched

    # ------------------------------------------------------------------ reset
    def request_reset(self) -> tuple[bool, str]:
        """Clear the latched flags if none of their causes was present in the last cycle.

        Refused (nothing cleared) while the cause of any latched flag persists; the reason names
        them. Exception: faults the firmware itself latches until ``MOTOR_CMD.reset_faults``
        (``FW_FAULT``, ``FW_STATE_FAULT``) cannot clear before the daemon asks the firmware. For
        those the reset is accepted and *deferred*: every other latched flag clears now, and the
        deferred ones clear in the first cycle (within ``fw_reset_timeout_cycles``) that the
        firmware reports them gone; until then the motor stays disabled. On ``ok`` the loop must
        send ``MOTOR_CMD.reset_faults`` (one rising edge). Takes effect at the next :meth:`evaluate`.
        """
        latched = self._latched
        if not latched:
            return True, "nothing latched"
        persist = latched & self._active
        blocking = persist & ~FW_LATCHED_MASK
        if blocking:
            return False, "reset refused, cause persists: " + ", ".join(F.flag_names(blocking))
        deferred = persist & FW_LATCHED_MASK
        cleared = latched & ~deferred
        self._latched = deferred
        parts = []
        if cleared:
            parts.append("cleared " + ", ".join(F.flag_names(cleared)))
        if deferred:
            self._fw_window = self._fw_window_len
            parts.append(
                "firmware-latched " + ", ".join(F.flag_names(deferred)) + " clear(s) when the firmware "
                f"reports it gone (within {self._fw_window_len} cycles of MOTOR_CMD.reset_faults)"
            )
        return True, "reset: " + "; ".join(parts)

    # ------------------------------------------------------------------ the per-cycle check
    def evaluate(self, inp: SafetyInput) -> Decision:
        """Check one cycle's input and decide the torque (mutates and returns ``self.decision``)."""
        prev_active = self._active
        act = 0

        theta = inp.theta
        dth = inp.dtheta
        force = inp.load_cell_force_n
        joint_ok = isfinite(theta) and isfinite(dth)
        if not (joint_ok and isfinite(force)):
            act |= F.SENSOR_NONFINITE

        # --- joint range and speed (flags first, policies below)
        if joint_ok:
            if theta < self._hard_min or theta > self._hard_max:
                act |= F.ANGLE_HARD
            if prev_active & F.ANGLE_SOFT:
                h = self._soft_hyst
                if theta < self._soft_min + h or theta > self._soft_max - h:
                    act |= F.ANGLE_SOFT
            elif theta < self._soft_min or theta > self._soft_max:
                act |= F.ANGLE_SOFT
            speed = dth if dth >= 0.0 else -dth
            if speed > (self._vel_clear if prev_active & F.VELOCITY else self._vel_lim):
                act |= F.VELOCITY
            if speed > self._vel_stop:
                act |= F.OVERSPEED

        # --- load cell
        if force == force:  # not NaN
            mag = force if force >= 0.0 else -force
            if mag > self._lc_overload:
                act |= F.LC_OVERLOAD
            if mag >= self._lc_range:
                act |= F.LC_SATURATED
        if inp.load_cell_saturated:
            act |= F.LC_SATURATED

        # --- frame freshness and sequence gaps
        ma = self._missing_after
        sa = self._stale_after
        age = inp.age_encoder
        if age > sa:
            act |= F.ENC_STALE
            if age > ma:
                act |= F.ENC_MISSING
        age = inp.age_current
        if age > sa:
            act |= F.CUR_STALE
            if age > ma:
                act |= F.CUR_MISSING
        age = inp.age_load_cell
        if age > sa:
            act |= F.LC_STALE
            if age > ma:
                act |= F.LC_MISSING
        if inp.gaps_encoder > 0:
            act |= F.ENC_GAP
        if inp.gaps_current > 0:
            act |= F.CUR_GAP
        if inp.gaps_load_cell > 0:
            act |= F.LC_GAP

        # --- frozen values with a live sequence counter (plausibility.py)
        if inp.fw_reboots != self._reboots:
            self.frozen.reanchor()  # a rebooted drive's motor count has a new origin
        act |= self.frozen.update(
            inp.age_encoder,
            theta,
            inp.age_current,
            inp.motor_current_a,
            inp.motor_enabled_fw,
            inp.age_load_cell,
            force,
            inp.load_cell_saturated,
            inp.seq_encoder,
            inp.seq_current,
            inp.motor_angle_rad,
        )

        # --- CAN
        if inp.can_send_failures > 0:
            act |= F.CAN_SEND_FAIL
            self._send_fail_streak += 1
            if self._send_fail_streak >= self._send_fail_stop:
                act |= F.CAN_TX_LOST
        else:
            self._send_fail_streak = 0
        if inp.can_bus_off:
            act |= F.CAN_BUS_OFF
        if inp.can_error_frames > 0:
            act |= F.CAN_ERROR_FRAME
        if inp.can_tx_queue_full > 0:
            act |= F.CAN_TX_QUEUE_FULL
        if inp.malformed_frames > 0:
            act |= F.MALFORMED_FRAME
            self.malformed_total += inp.malformed_frames
        if inp.staging_failures > 0:
            act |= F.STAGING_FAILED
        if inp.log_write_failed:
            act |= F.LOG_WRITE_FAILED

        # --- firmware
        w = inp.fw_fault_word
        if w:
            if w & self._fault_stop_mask:
                act |= F.FW_FAULT
            if w & self._fault_warn_mask:
                act |= F.FW_FAULT_MINOR
        if self._fault_states and inp.fw_state in self._fault_states:
            act |= F.FW_STATE_FAULT
        if inp.fw_estop:
            act |= F.FW_ESTOP
        reboots = inp.fw_reboots
        if reboots != self._reboots:
            act |= F.FW_REBOOT
            self._reboots = reboots
        if inp.fw_status_age > self._status_timeout:
            act |= F.FW_STATUS_LOST

        # --- observers: one comparison each catches NaN, inf and divergence
        b = self._obs_bound
        bad = 0
        i = 1
        for v in inp.estimates:
            if not abs(v) <= b:
                bad |= i
            i <<= 1
        if bad:
            act |= self._classify_observers(inp.estimates, bad)

        # --- loop timing
        streak = inp.overrun_streak
        if streak > 0:
            act |= F.LOOP_OVERRUN
            if streak >= self._overrun_stop:
                act |= F.OVERRUN_STREAK
        if self._cycle > 0:  # no previous cycle to compare against on the first call
            dt = inp.dt
            if not dt > 0.0:  # also NaN
                act |= F.CLOCK_BACKWARDS
            elif dt > self._dt_jump:  # also +inf
                act |= F.CLOCK_JUMP

        # --- torque pipeline
        req = inp.tau_requested
        prev = inp.tau_previous
        if not (isfinite(req) and isfinite(prev)):
            act |= F.TORQUE_NONFINITE
            tau = 0.0
            if not isfinite(prev):
                prev = 0.0
        else:
            tau = req
        if not self._was_enabled:
            prev = 0.0  # the motor produced no torque last cycle
        lim = self._tau_lim
        if req > lim or req < -lim:
            act |= F.TORQUE_SAT
        if act & F.ANGLE_SOFT:
            if theta < self._soft_centre:
                if tau < 0.0:
                    tau = 0.0
            elif tau > 0.0:
                tau = 0.0
        if act & F.VELOCITY:
            if dth > 0.0:
                if tau > 0.0:
                    tau = 0.0
            elif tau < 0.0:
                tau = 0.0
        if act & F.LC_SATURATED:  # the interaction is beyond the cell's rating: do not push harder
            lc = self._lc_tau
            if tau > lc:
                tau = lc
            elif tau < -lc:
                tau = -lc
        if tau > lim:
            tau = lim
        elif tau < -lim:
            tau = -lim
        step = self._tau_step
        lo = prev - step
        hi = prev + step
        if self._exempt:
            if prev > 0.0 and lo > 0.0:
                lo = 0.0
            elif prev < 0.0 and hi < 0.0:
                hi = 0.0
        if tau > hi:
            tau = hi
            act |= F.TORQUE_RATE
        elif tau < lo:
            tau = lo
            act |= F.TORQUE_RATE
        if tau > lim:  # only if tau_prev itself was beyond the limit
            tau = lim
        elif tau < -lim:
            tau = -lim

        # --- deferred (firmware-latched) reset: clear each such flag once its cause is gone
        if self._fw_window:
            self._fw_window -= 1
            self._latched &= ~(FW_LATCHED_MASK & ~act)
            if not self._latched & FW_LATCHED_MASK:
                self._fw_window = 0

        # --- latch, combine, react
        latched = self._latched | (act & LATCH_MASK)
        if (act | latched) & STOP_MASK:
            act &= ~F.TORQUE_RATE  # no torque goes out: a rate limit would only be noise on the stream
        flags = act | latched
        old = self._flags
        d = self.decision
        if flags & STOP_MASK:
            d.tau_out = 0.0
            d.motor_enable = False
            d.severity = 3
        else:
            d.tau_out = tau
            d.motor_enable = True
            d.severity = 2 if flags & LIMIT_MASK else (1 if flags & WARN_MASK else 0)
        raised = flags & ~old
        d.flags = flags
        d.raised = raised
        d.cleared = old & ~flags
        d.latched = latched
        d.active = act
        d.obs_bad = bad
        self._cycle += 1
        d.cycle = self._cycle
        if raised:
            self._count(raised)
        self._active = act
        self._latched = latched
        self._flags = flags
        self._was_enabled = d.motor_enable
        return d

    # ------------------------------------------------------------------ rare paths
    @staticmethod
    def _classify_observers(estimates: Sequence[float], bad: int) -> int:
        out = 0
        for i, v in enumerate(estimates):
            if (bad >> i) & 1:
                out |= F.OBS_DIVERGED if isfinite(v) else F.OBS_NONFINITE
        return out

    def _count(self, raised: int) -> None:
        counts = self.raise_counts
        while raised:
            low = raised & -raised
            counts[low.bit_length() - 1] += 1
            raised ^= low
