"""The fixed-rate daemon cycle (paper Fig. 2): receive, sense, schedule, estimate, control, supervise,
send, record.

Imperative shell around the pure core (controller, observer bank, supervisor). The robot is a
:class:`~anklebot_hil.device.hardware.Hardware` (``read`` / ``write`` / a lifecycle), the implementation
the profile's ``[can] protocol`` names: the cycle never sees a frame; the other ports are in
:mod:`~anklebot_hil.loop.ports`. The observers are those of the daemon's catalog
(:mod:`anklebot_hil.observers.catalog`). The hot path allocates nothing heavy, does no I/O besides the
hardware's, no logging and no JSON: each cycle's record goes into a preallocated
:class:`~anklebot_hil.core.record.RecordRing` that the I/O process (MCAP logger, Zenoh publisher)
reads through shared memory.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import can

from anklebot_hil.commands.inbox import CommandInbox
from anklebot_hil.commands.replies import reply
from anklebot_hil.core.controller import ImpedanceController, VelocityFilter
from anklebot_hil.core.experiments import Experiment, get_experiment
from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ, LoopRate
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.record import RecordRing
from anklebot_hil.core.timing import LoopTiming
from anklebot_hil.device.bounds import unsafe_for_testing
from anklebot_hil.device.frames import (  # re-exported (CAN_ERR_*: SocketCAN error classes)
    CAN_ERR_BUSOFF,
    CAN_ERR_RESTARTED,
    SENSORS,
    UPTIME_WRAP_S,
    FrameCounters,
)
from anklebot_hil.device.hardware import Hardware, HardwareSetup, HwState, Sensors
from anklebot_hil.device.hardware import build as build_hardware
from anklebot_hil.device.profile import Profile
from anklebot_hil.loop import param_log
from anklebot_hil.loop.ports import CanLog, CommandSource, SimLink
from anklebot_hil.loop.record_row import record_row
from anklebot_hil.observers import ObserverParams, bank
from anklebot_hil.observers.catalog import Catalog, current, use
from anklebot_hil.safety import SafetyConfig, ShutdownRamp, Supervisor

__all__ = ["CAN_ERR_BUSOFF", "CAN_ERR_RESTARTED", "SENSORS", "UPTIME_WRAP_S", "Daemon", "FrameCounters"]


class Daemon:
    """One daemon instance: owns the hardware's use, the controller, observers and supervisor.

    ``hardware``: the robot, if built by the caller; else the profile's ``[can] protocol`` built on
    ``bus`` (and ``sim_bus``, ``can_log``; ``protocol`` is the ``dbc`` implementation's loaded DBC).
    ``sim_link`` (an in-process emulator's truth and display) is used when there is no ``sim_bus``.
    """

    def __init__(
        self,
        profile: Profile,
        bus: can.BusABC | None,
        *,
        rate_hz: float = DEFAULT_RATE_HZ,
        sim_bus: can.BusABC | None = None,
        experiment: int | Experiment = 1,
        user: int = 1,
        duration_s: float | None = None,
        ramp_s: float = 2.0,
        autostart: bool = True,
        observer_params: dict[str, Any] | ObserverParams | None = None,
        safety: dict[str, Any] | SafetyConfig | None = None,
        ring: RecordRing | None = None,
        protocol: Any = None,
        can_log: CanLog | None = None,
        sim_link: SimLink | None = None,
        realtime: bool = False,
        inbox: CommandInbox | None = None,
        command_source: CommandSource | None = None,
        hardware: Hardware | None = None,
        catalog: Catalog | None = None,
    ) -> None:
        self.profile = profile
        # the observer catalog: which observers run, the record layout (in force before the ring)
        self.catalog = catalog or current()
        use(self.catalog)
        self.command_source = command_source
        self.bus = bus
        self.sim_link = sim_link if sim_bus is None else None
        self.inbox = inbox
        self.rate_hz = rate_hz
        self.ts = LoopRate(rate_hz).period_s
        if hardware is None:
            opts = {"protocol": protocol} if protocol is not None else None
            hardware = build_hardware(HardwareSetup(profile, bus, rate_hz, sim_bus, can_log, opts))
        self.hw = hardware
        # bound once: a compiled cycle calls a Protocol-typed object's methods through a generic lookup
        self._hw_read: Callable[[float], Sensors] = hardware.read
        self._hw_write: Callable[[float, float, bool, float, int], None] = hardware.write
        self.sensors = hardware.sensors
        self.ring = ring or RecordRing()
        self.timing = LoopTiming(self.ts, realtime=realtime)
        self.counters: FrameCounters = self.sensors.counters
        self.ctrl = ImpedanceController(profile)
        self.vel = VelocityFilter(self.ts, profile.encoder.velocity_cutoff_hz)
        self.obs_params = ObserverParams.model_validate(observer_params or {})
        with unsafe_for_testing(profile.unsafe_for_testing):  # a test profile lifts [safety]'s bounds too
            safety_cfg = SafetyConfig.model_validate(safety or {})
        self.supervisor = Supervisor(profile, self.ts, safety_cfg)
        self.sinp = self.supervisor.input
        self.ramp = ShutdownRamp(self.ts, self.supervisor.config.shutdown_ramp_s)
        self._ramp_s = ramp_s
        # sensor state (the hardware's Sensors; the velocity filter's output)
        self._slots = self.sensors.slots
        self.dtheta = 0.0
        # command state
        self.cycle_no = 0
        self.tau_cmd = 0.0
        self.enable_requested = True
        hardware.lifecycle.activate()  # the motor enable is requested from the start
        self.mode_override: Mode | None = None
        self.t_now = 0.0
        self._t_start = time.monotonic()
        self.bus_load: dict | None = None  # set by the shell after the start-up bus-load check
        self._last_t: float | None = None
        # work too slow for the loop (DAREs) is staged on a helper thread and swapped in by the loop
        self._staging = ThreadPoolExecutor(max_workers=1, thread_name_prefix="daemon-staging")
        self._staged: Future | None = None
        self._staged_what = ""  # the acknowledged command being prepared (for a failure report)
        self._staging_failed = 0  # failures since the last cycle (SafetyInput.staging_failures)
        self.log_health: Any = None  # Outputs.attach: shared int, 1 = the MCAP log cannot be written
        self.staging_last_error: str | None = None
        self._row = record_row(self.ring.buf.shape[1], self.catalog)
        # experiment
        self.experiment: Experiment | None = None
        self.user = user
        self.exp_t0 = 0.0
        self.running = False
        self.finished = False
        self.start_experiment(experiment, user, duration_s, start_now=autostart)

    # ----------------------------------------------------------------- control (commands.DaemonControl)
    def start_experiment(
        self,
        number: int | Experiment,
        user: int | None = None,
        duration_s: float | None = None,
        start_now: bool = True,
        staged: bool = False,
    ) -> tuple[bool, str]:
        """Select (and start) an experiment.

        The observer set is rebuilt for the experiment's trajectory and user (tens of ms of DAREs):
        synchronously at construction, or ``staged`` on the helper thread when commanded while the
        loop runs, and swapped in by the loop when ready. A refused request changes nothing.
        """
        user = self.user if user is None else user
        try:
            if isinstance(number, Experiment):
                exp = number if duration_s is None else number.with_duration(duration_s)
            else:
                exp = get_experiment(number, duration_s)
            self.profile.user(user)
        except (ValueError, KeyError) as exc:
            return False, str(exc)
        if self._staged is not None:
            return False, "busy: a previous experiment or parameter change is still being prepared"

        def build() -> Callable[[], None]:
            trajectory = exp.make_trajectory(self._ramp_s)
            mode0 = exp.segments[0].mode
            observers = bank.build(
                self.profile, user, mode0, trajectory.omegas, self.ts, self.obs_params, self.catalog
            )

            def apply() -> None:
                self.experiment = exp
                self.user = user
                self.trajectory = trajectory
                self.mode_override = None
                self._mode = mode0
                self.active = observers.active
                self.observers = observers
                self.exp_t0 = self.t_now
                self.running = start_now
                self.finished = False
                self._log_param_event(param_log.in_force_entry(self.t_now, self.cycle_no, observers))

            return apply

        msg = f"experiment {exp.number} for user {user} ({exp.duration_s:.0f} s)"
        if staged:
            self._stage(build, f"start_experiment {exp.number} user {user}")
            return True, msg + ": preparing observers off the loop, starts within ~0.1 s"
        build()()
        return True, msg

    def stop_experiment(self) -> tuple[bool, str]:
        if not self.running:
            return False, "no experiment running"
        self.running = False
        return True, "stopped"

    def set_mode(self, mode: Mode) -> tuple[bool, str]:
        self.mode_override = Mode(mode)
        return True, f"mode {Mode(mode).name.lower()} (overrides the protocol's schedule)"

    def enable_motor(self) -> tuple[bool, str]:
        latched = self.supervisor.latched
        if latched:
            names = ", ".join(self.supervisor.flag_names(latched))
            return False, f"stop-level faults latched ({names}): send reset_faults first"
        self.enable_requested = True
        self.hw.lifecycle.activate()
        return True, "motor enable requested"

    def disable_motor(self) -> tuple[bool, str]:
        self.enable_requested = False
        self.hw.lifecycle.deactivate()
        return True, "motor disabled"

    def reset_faults(self) -> tuple[bool, str]:
        ok, why = self.supervisor.request_reset()
        if ok:
            self.hw.lifecycle.reset()  # the device clears its own latches (one reset command)
        return ok, why

    def set_observer_param(self, observer: str, param: str, value: float) -> tuple[bool, str]:
        """Change one observer's parameter; gains are recomputed off the loop, then swapped in."""
        try:
            idx = self.catalog.names().index(observer)
            field_name = self.catalog.param_field(observer, param)
        except (ValueError, KeyError):
            return False, f"unknown observer parameter {observer}.{param}"
        if self._staged is not None:
            return False, "busy: a previous experiment or parameter change is still being prepared"
        obs = self.observers[idx]
        try:
            params = obs.params.model_copy(update={field_name: value})
            params = type(obs.params).model_validate(params.model_dump())
            obs.check_params(params)
        except (ValueError, TypeError) as exc:
            return False, f"{observer}.{param} = {value}: {exc}"

        def build() -> Callable[[], None]:
            plans = obs.prepare_params(params)

            def apply() -> None:
                obs.apply_params(params, plans)
                entry = param_log.applied_entry(self.t_now, self.cycle_no, observer, param, field_name, value)
                self._log_param_event(entry)

            return apply

        self._stage(build, f"set_observer_param {observer}.{param}={value:g}")
        return True, f"{observer}.{param} = {value:g}: gains recomputed off the loop, in effect within ~0.1 s"

    def _stage(self, build: Callable[[], Callable[[], None]], what: str) -> None:
        self._staged_what = what
        self._staged = self._staging.submit(build)

    def _log_param_event(self, entry: param_log.AuditEntry) -> None:
        """Observer parameters in force / changed, for replay (loop/param_log.py); needs the inbox's audit."""
        if self.inbox is not None:
            self.inbox.audit.append(entry)

    def _apply_staged(self) -> None:
        """Swap in finished staged work. A failure (already acknowledged to the operator) is not
        silent: counted, a STAGING_FAILED warning this cycle, an operator event and ``status``."""
        fut = self._staged
        if fut is not None and fut.done():
            self._staged = None
            try:
                fut.result()()
            except Exception as exc:  # noqa: BLE001 - a failed preparation must not stop the loop
                self.counters.staging_failures += 1
                self._staging_failed += 1
                self.staging_last_error = f"{self._staged_what}: {type(exc).__name__}: {exc}"
                if self.inbox is not None:  # operator event on the MCAP /operator channel
                    self.inbox.audit.append(
                        (self.t_now, "staging_failed", {"command": self._staged_what},
                         reply("staging_failed", False, error=self.staging_last_error))
                    )  # fmt: skip

    def wait_for_firmware(
        self, timeout_s: float, poll_s: float = 0.001, stop: Callable[[], bool] | None = None
    ) -> bool:
        """Before the loop starts: configure the hardware (:meth:`Hardware.configure`: until every sensor
        has reported; its ages restart afterwards, so a slow firmware boot is not a missing frame).
        ``stop()`` true (SIGTERM during the wait) gives up at once (returns False).
        """
        return self.hw.configure(timeout_s, poll_s, stop)

    def begin_shutdown(self) -> None:
        """SIGTERM: ramp the torque to zero, then disable the motor (see :class:`ShutdownRamp`)."""
        self.ramp.start()

    @property
    def mode(self) -> Mode:
        """The patient mode in force (the schedule's, or the operator's override)."""
        return Mode(self._mode)

    @property
    def shutdown_done(self) -> bool:
        return self.ramp.done

    def close(self) -> None:
        self._staging.shutdown(wait=False, cancel_futures=True)

    @property
    def log_write_failed(self) -> bool:
        """The I/O process could not write the MCAP log (its shared word, set once)."""
        lh = self.log_health
        return lh is not None and lh.value != 0

    def status(self) -> dict:
        """Snapshot for the ``status`` queryable (called from other threads; reads only)."""
        exp, sup, sen = self.experiment, self.supervisor, self.sensors
        dec = sup.decision
        return {
            "device_profile": self.profile.name,
            "experiment": exp.number if exp else None,
            "experiment_name": exp.name if exp else None,
            "running": self.running,
            "finished": self.finished,
            "user": self.user,
            "mode": Mode(self._mode).name.lower(),
            "mode_overridden": self.mode_override is not None,
            "t_s": self.t_now,
            "experiment_t_s": self.t_now - self.exp_t0 if self.running else None,
            "uptime_s": time.monotonic() - self._t_start,
            "cycles": self.cycle_no,
            "rate_hz": self.rate_hz,
            "motor_enable_requested": self.enable_requested,
            "motor_enabled": bool(dec.motor_enable and self.enable_requested and self.running),
            "firmware": {"state": sen.state, "fault_word": sen.fault_word, "reboots": sen.reboots},
            "hardware": {"protocol": self.hw.name, "state": self.hw.lifecycle.state.name.lower()},
            "safety": {
                "flags": sup.flag_names(dec.flags),
                "severity": dec.severity,
                "latched": sup.flag_names(sup.latched),
            },
            "latched": bool(sup.latched),
            "loop_timing": self.timing.summary(),
            "bus_load": self.bus_load,
            "frames": self.counters.as_dict(),
            "staging": {"failures": self.counters.staging_failures, "last_error": self.staging_last_error},
            "log": {"write_failed": self.log_write_failed},
            "commands": dict(self.inbox.counters) if self.inbox is not None else None,
            "feedforward": {"friction": self.ctrl.friction_on, "gravity": self.ctrl.gravity_on},
            "observers": [o.describe() for o in self.observers],
        }

    # ----------------------------------------------------------------- the cycle (paper Fig. 2)
    def cycle(self, t: float, lateness: float = 0.0) -> None:
        """One control period at controller time ``t`` (s)."""
        c0 = time.perf_counter()
        self.t_now = t
        if self._staged is not None:
            self._apply_staged()
        self._receive(t)  # hardware in: measurements, sequence numbers, freshness
        theta, dtheta, tau_r, tau_lc = self._sense()  # angle, velocity filter, motor torque, load cell
        mode, kv, bv, theta_ref, dtheta_ref = self._schedule(t)  # protocol segment and reference
        # observers (never fed back into control); the SAKF also reads the reference
        ests = self.observers.step(theta, dtheta, tau_r, theta_ref, dtheta_ref)
        if self.running:  # impedance controller + feed-forward (Eq. 1)
            tau_req, tau_ff = self.ctrl.torque(theta_ref, dtheta_ref, theta, dtheta, kv, bv)
        else:
            tau_req = tau_ff = 0.0
        src = self.command_source
        if src is not None and self.running:  # identification hook (CommandSource), still supervised
            tau_req, tau_ff = src.command(t - self.exp_t0, theta, dtheta, tau_req, tau_ff)
        if self.ramp.state:  # faded to zero by the shutdown ramp after SIGTERM
            tau_req = self.ramp.step(tau_req)
        dec = self._supervise(t, theta, dtheta, tau_req, ests)  # before the command is sent
        if dec.latched and self.hw.lifecycle.state != HwState.FAULT:
            self.hw.lifecycle.error()  # a stop-level fault latched: the hardware in FAULT until reset
        enable = dec.motor_enable and self.enable_requested and self.running and self.ramp.motor_enable
        tau_cmd = dec.tau_out if enable else 0.0
        self.tau_cmd = tau_cmd
        self._transmit(t, tau_cmd, enable, theta_ref, mode)  # hardware out: command (and display)
        # record: the whole row in one struct.pack_into (RECORD_FIELDS order: the paper's six estimates
        # in the middle, the device's last EMCY after compute_s, then the catalog's other observers')
        e = ests
        tr = self.sensors.truth
        slots = self._slots
        compute = time.perf_counter() - c0
        self._row.pack_into(
            self.ring.slot(), 0,  # type: ignore[arg-type]  # an ndarray row is a writable buffer
            self.cycle_no, t, self.experiment.number if self.experiment is not None else 0, self.user,
            int(mode), theta_ref, dtheta_ref, theta, dtheta, tau_r, tau_cmd, tau_ff, tau_lc,
            1.0 if enable else 0.0, kv, bv, e[0], e[1], e[2], e[3], e[4], e[5],
            tr[0], tr[1], tr[2], tr[3], dec.flags, dec.severity,
            slots["encoder"].seq, slots["current"].seq, slots["load_cell"].seq, self.sensors.cmd_seq,
            lateness, compute, self.sensors.emcy_code, self.sensors.emcy_node, *e[6:],
        )  # fmt: skip
        self.ring.commit()
        self.cycle_no += 1
        if self.inbox is not None:
            self.inbox.poll(self, t)
        self.timing.add(self.sinp.dt, lateness, compute)

    def _receive(self, t: float) -> None:
        """The hardware's :meth:`~Hardware.read`; the emulator's truth from the in-process sim link."""
        s = self._hw_read(t)
        if self.sim_link is not None:
            s.truth[:] = self.sim_link.truth_sample()

    def _sense(self) -> tuple[float, float, float, float]:
        """``(theta, dtheta, tau_r, tau_lc)`` in rad, rad/s, N m, N m from the latest samples."""
        s = self.sensors
        theta = s.theta
        enc = self._slots["encoder"]
        dtheta = self.vel.update(theta, enc.periods) if enc.fresh else self.vel.value
        self.dtheta = dtheta
        return theta, dtheta, s.tau_motor_nm, s.tau_lc_nm

    def _schedule(self, t: float) -> tuple[Mode, float, float, float, float]:
        """``(mode, kv, bv, theta_ref, dtheta_ref)`` of the experiment at ``t``; ends it when due.

        A mode change switches the active-model observers before this cycle's update (the bank's
        :meth:`~anklebot_hil.observers.bank.ObserverSet.set_mode`).
        """
        exp = self.experiment
        if self.running and exp is not None:
            te = t - self.exp_t0
            if te >= exp.duration_s:
                self.running = False
                self.finished = True
        if self.running and exp is not None:
            seg = exp.segment_at(te)
            mode = self.mode_override if self.mode_override is not None else seg.mode
            kv, bv = seg.kv_nm_per_rad, seg.bv_nms_per_rad
            theta_ref, dtheta_ref = self.trajectory(te)
        else:
            mode = self.mode_override if self.mode_override is not None else self._mode
            kv = bv = 0.0
            theta_ref = dtheta_ref = 0.0
        if mode != self._mode:
            self._mode = mode
            self.observers.set_mode(mode)
        return mode, kv, bv, theta_ref, dtheta_ref

    def _supervise(self, t: float, theta: float, dtheta: float, tau_req: float, ests: list[float]):  # noqa: ANN202
        """Fill the supervisor's input from this cycle's state and evaluate it (a ``Decision``)."""
        si = self.sinp
        s = self.sensors
        slots = self._slots
        enc, cur, lc = slots["encoder"], slots["current"], slots["load_cell"]
        si.t = t
        si.theta = theta
        si.dtheta = dtheta
        si.tau_requested = tau_req
        si.tau_previous = self.tau_cmd
        si.load_cell_force_n = s.force_n
        si.load_cell_saturated = s.force_saturated
        si.motor_current_a = s.current_a
        si.motor_enabled_fw = s.drive_enabled
        si.motor_angle_rad = s.motor_angle_rad
        si.seq_encoder, si.seq_current = enc.seq, cur.seq
        si.age_encoder, si.age_current, si.age_load_cell = enc.age, cur.age, lc.age
        si.gaps_encoder, si.gaps_current, si.gaps_load_cell = (
            enc.gaps_this_cycle, cur.gaps_this_cycle, lc.gaps_this_cycle
        )  # fmt: skip
        si.fw_fault_word = s.fault_word
        si.fw_estop = s.estop
        si.fw_state = s.state
        si.fw_status_age = s.status_age
        si.fw_reboots = s.reboots
        si.can_error_frames, si.can_send_failures = s.error_frames, s.send_failures
        si.can_tx_queue_full, si.malformed_frames, si.can_bus_off = s.tx_queue_full, s.malformed, s.bus_off
        si.estimates = ests
        si.overrun_streak = self.timing.overrun_streak
        si.staging_failures = self._staging_failed
        si.log_write_failed = self.log_write_failed
        si.dt = (t - self._last_t) if self._last_t is not None else self.ts
        self._last_t = t
        dec = self.supervisor.evaluate(si)
        # per-cycle deltas, counted since the last evaluation
        si.can_error_frames = si.can_send_failures = si.can_tx_queue_full = si.malformed_frames = 0
        s.error_frames = s.send_failures = s.tx_queue_full = s.malformed = 0
        si.staging_failures = self._staging_failed = 0
        return dec

    def _transmit(self, t: float, tau_cmd: float, enable: bool, theta_ref: float, mode: Mode) -> None:
        """The hardware's :meth:`~Hardware.write`; the display to the in-process sim link."""
        self._hw_write(t, tau_cmd, enable, theta_ref, int(mode))
        if self.sim_link is not None:
            self.sim_link.display(theta_ref, int(mode))
