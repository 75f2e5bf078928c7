"""The fixed-rate daemon cycle (paper Fig. 2): receive, sense, schedule, estimate, control, supervise,
send, record.

Imperative shell around the pure core (controller, observer bank, supervisor). Frame freshness lives
in :mod:`anklebot_hil.loop.frames`, unit conversion in :mod:`anklebot_hil.device.units` (shared with
the emulator), the observers in :mod:`anklebot_hil.observers.bank`. The hot path allocates nothing
heavy, does no I/O besides CAN, no logging and no JSON: each cycle's record goes into a preallocated
:class:`~anklebot_hil.core.record.RecordRing` that the I/O process (MCAP logger, Zenoh publisher)
reads through shared memory.
"""

from __future__ import annotations

import errno
import struct
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any
from typing import Protocol as TypingProtocol

import can

from anklebot_hil.core.controller import ImpedanceController, VelocityFilter
from anklebot_hil.core.experiments import Experiment, get_experiment
from anklebot_hil.core.record import COL, RecordRing
from anklebot_hil.core.timing import LoopTiming
from anklebot_hil.device.bounds import unsafe_for_testing
from anklebot_hil.device.profile import Mode, Profile
from anklebot_hil.device.protocol import (
    EncodeFailed,
    FaultBit,
    MalformedFrame,
    MessagePool,
    Protocol,
)
from anklebot_hil.device.units import Units
from anklebot_hil.loop import param_log
from anklebot_hil.loop.commands import CommandInbox, reply
from anklebot_hil.loop.frames import (
    CAN_ERR_BUSOFF,
    CAN_ERR_RESTARTED,
    SENSORS,
    UPTIME_WRAP_S,
    FrameCounters,
    Freshness,
)
from anklebot_hil.observers import ObserverParams, bank
from anklebot_hil.safety import SafetyConfig, ShutdownRamp, Supervisor

__all__ = ["CAN_ERR_BUSOFF", "CAN_ERR_RESTARTED", "SENSORS", "UPTIME_WRAP_S", "Daemon", "FrameCounters"]


class CanLog(TypingProtocol):
    """Where raw frames go for the log (``mcap_log.CanFrameLog`` or ``shm.SharedCanLog``)."""

    def log_rx(self, t: float, arb_id: int, data: bytes | bytearray) -> None: ...

    def log_tx(self, t: float, arb_id: int, data: bytes) -> None: ...


class SimLink(TypingProtocol):
    """In-process stand-in for the emulator's sim channel (ground truth in, display out).

    Never read for control: the truth only goes into the record for evaluation.
    """

    def truth_sample(self) -> tuple[float, float, float, float]:
        """``(theta, dtheta, tau_int, tau_a)`` of the plant now (what SIM_TRUTH_A/B carry)."""
        ...

    def display(self, theta_ref: float, mode: int) -> None: ...


NAN = float("nan")


class CommandSource(TypingProtocol):
    """Optional hook the cycle consults after the impedance controller (identification, app/identify.py).

    ``command(te, theta, dtheta, tau_req, tau_ff) -> (tau_req, tau_ff)``: replace the controller's request
    (open-loop torque mode) or add to it (perturbation); float-only, no allocation. The result still goes
    through the shutdown ramp and the safety supervisor like any request.
    """

    def command(
        self, te: float, theta: float, dtheta: float, tau_req: float, tau_ff: float
    ) -> tuple[float, float]: ...


class Daemon:
    """One daemon instance: owns the buses' use, the controller, observers and supervisor."""

    def __init__(
        self,
        profile: Profile,
        bus: can.BusABC,
        *,
        rate_hz: float = 2000.0,
        sim_bus: can.BusABC | None = None,
        experiment: int | Experiment = 1,
        user: int = 1,
        duration_s: float | None = None,
        ramp_s: float = 2.0,
        autostart: bool = True,
        observer_params: dict[str, Any] | ObserverParams | None = None,
        safety: dict[str, Any] | SafetyConfig | None = None,
        ring: RecordRing | None = None,
        protocol: Protocol | None = None,
        can_log: CanLog | None = None,
        sim_link: SimLink | None = None,
        realtime: bool = False,
        inbox: CommandInbox | None = None,
        command_source: CommandSource | None = None,
    ) -> None:
        self.profile = profile
        self.command_source = command_source
        self.bus = bus
        self.sim_bus = sim_bus
        self.sim_link = sim_link
        self.inbox = inbox
        self.rate_hz = rate_hz
        self.ts = 1.0 / rate_hz
        self.proto = protocol or Protocol()
        self.ring = ring or RecordRing()
        self.timing = LoopTiming(self.ts, realtime=realtime)
        self.counters = FrameCounters()
        self.can_log = can_log  # raw frames for the MCAP log (O(1) per frame, never blocks)
        self.ctrl = ImpedanceController(profile)
        self.vel = VelocityFilter(self.ts, profile.encoder.velocity_cutoff_hz)
        self.obs_params = ObserverParams.model_validate(observer_params or {})
        with unsafe_for_testing(profile.unsafe_for_testing):  # a test profile lifts [safety]'s bounds too
            safety_cfg = SafetyConfig.model_validate(safety or {})
        self.supervisor = Supervisor(profile, self.ts, safety_cfg)
        self.sinp = self.supervisor.input
        self.ramp = ShutdownRamp(self.ts, self.supervisor.config.shutdown_ramp_s)
        self.units = Units.of(profile)  # counts -> rad, A -> N m, N -> N m (the emulator writes the inverse)
        self._ramp_s = ramp_s
        # sensor state
        self.freshness = Freshness(self.counters)
        self._slots = self.freshness.slots
        self.theta = 0.0
        self.dtheta = 0.0
        self.current_a = 0.0
        self.motor_enabled_fw = False
        self.fw_estop = False
        self.fw_watchdog = False
        self.lc_force = 0.0
        self.lc_saturated = False
        self.fw_status_word = 0
        self.fw_state = 0
        self.fw_uptime = -1
        self.fw_status_age = 0
        self.fw_reboots = 0
        self.truth = [NAN, NAN, NAN, NAN]
        # command state
        self.cycle_no = 0
        self.cmd_seq = 0
        self.tau_cmd = 0.0
        self.enable_requested = True
        self.reset_pending = False
        self.mode_override: Mode | None = None
        self.t_now = 0.0
        self._t_start = time.monotonic()
        self.bus_load: dict | None = None  # set by the shell after the start-up bus-load check
        self._last_t: float | None = None
        self._hb_every = max(1, int(round(rate_hz / 10.0)))
        self._hb_counter = 0
        p = self.proto
        self._id_cmd, self._pack_cmd = p.id.MOTOR_CMD, p.packer("MOTOR_CMD")
        self._id_hb, self._pack_hb = p.id.DAEMON_HEARTBEAT, p.packer("DAEMON_HEARTBEAT")
        self._id_disp, self._pack_disp = p.id.SIM_DISPLAY, p.packer("SIM_DISPLAY")
        self._tx_pool = MessagePool(  # 4 reused can.Message per sent frame type
            {fid: p.lengths[p.names[fid]] for fid in (self._id_cmd, self._id_hb, self._id_disp)}
        )
        self._decoders = {
            self.proto.id.ENCODER: self._on_encoder,
            self.proto.id.MOTOR_CURRENT: self._on_current,
            self.proto.id.LOAD_CELL: self._on_load_cell,
            self.proto.id.FW_STATUS: self._on_status,
            self.proto.id.FW_HEARTBEAT: self._on_fw_heartbeat,
        }
        self._sim_decoders = {
            self.proto.id.SIM_TRUTH_A: self._on_truth_a,
            self.proto.id.SIM_TRUTH_B: self._on_truth_b,
        }
        # work too slow for the loop (DAREs) is staged on a helper thread and swapped in by the loop
        self._staging = ThreadPoolExecutor(max_workers=1, thread_name_prefix="daemon-staging")
        self._staged: Future | None = None
        self._staged_what = ""  # the acknowledged command being prepared (for a failure report)
        self._staging_failed = 0  # failures since the last cycle (SafetyInput.staging_failures)
        self.log_health: Any = None  # Outputs.attach: shared int, 1 = the MCAP log cannot be written
        self.staging_last_error: str | None = None
        self._row = record_row(self.ring.buf.shape[1])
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
            observers = bank.build(self.profile, user, mode0, trajectory.omegas, self.ts, self.obs_params)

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
        return True, "motor enable requested"

    def disable_motor(self) -> tuple[bool, str]:
        self.enable_requested = False
        return True, "motor disabled"

    def reset_faults(self) -> tuple[bool, str]:
        ok, why = self.supervisor.request_reset()
        if ok:
            self.reset_pending = True  # MOTOR_CMD.reset_faults goes out once, for the firmware's latches
        return ok, why

    def set_observer_param(self, observer: str, param: str, value: float) -> tuple[bool, str]:
        """Change one observer's parameter; gains are recomputed off the loop, then swapped in."""
        try:
            idx = bank.names().index(observer)
            field_name = bank.param_field(observer, param)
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
        """Before the loop starts: drain the bus until every sensor frame type has arrived (handshake).

        Freshness ages restart from zero afterwards, so a slow firmware boot is not a missing frame.
        ``stop()`` true (SIGTERM during the wait) gives up at once (returns False).
        """
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not (stop is not None and stop()):
            self._drain(self.bus, self._decoders, 0.0)
            if self.sim_bus is not None:
                self._drain(self.sim_bus, self._sim_decoders, 0.0)
            if self.freshness.all_seen():
                self.freshness.restart_ages()
                self.fw_status_age = 0
                return True
            time.sleep(poll_s)
        return False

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
        exp = self.experiment
        sup = self.supervisor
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
            "firmware": {
                "state": self.fw_state,
                "fault_word": self.fw_status_word,
                "reboots": self.fw_reboots,
            },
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

    # ----------------------------------------------------------------- frame handlers
    def _fresh(self, name: str, seq: int) -> bool:
        """Sequence bookkeeping of a sensor frame (:meth:`Freshness.accept`); False = do not use it."""
        return self.freshness.accept(name, seq)

    def _on_encoder(self, s: dict) -> None:
        if self._fresh("encoder", s["seq"]):
            self.theta = self.units.theta(s["angle_counts"])

    def _on_current(self, s: dict) -> None:
        if self._fresh("current", s["seq"]):
            self.current_a = s["current_a"]
            self.motor_enabled_fw = bool(s["enabled"])
            self.fw_estop = bool(s["estop"])
            self.fw_watchdog = bool(s["watchdog_tripped"])

    def _on_load_cell(self, s: dict) -> None:
        if self._fresh("load_cell", s["seq"]):
            self.lc_force = s["force_n"]
            self.lc_saturated = bool(s["saturated"])

    def _on_status(self, s: dict) -> None:
        self.fw_status_age = -1  # becomes 0 at the end of this cycle's drain
        word = int(s["fault_word"])
        # a reboot: uptime went backwards, or the firmware's REBOOT fault bit newly set (uptime_s has a 1 s
        # resolution, so a reboot within the first second of uptime does not show in it)
        new_reboot_bit = word & ~self.fw_status_word & FaultBit.REBOOT
        self.fw_status_word = word
        self.fw_state = int(s["state"])
        up = int(s["uptime_s"])
        wrapped = self.fw_uptime >= UPTIME_WRAP_S - 600 and up < 600  # u16 seconds wrap after ~18 h
        if (0 <= up < self.fw_uptime and not wrapped) or new_reboot_bit:
            self.fw_reboots += 1
        self.fw_uptime = up

    def _on_fw_heartbeat(self, s: dict) -> None:
        self.fw_state = int(s["state"])

    def _on_truth_a(self, s: dict) -> None:
        self.truth[0] = s["theta_rad"]
        self.truth[1] = s["dtheta_rad_s"]

    def _on_truth_b(self, s: dict) -> None:
        self.truth[2] = s["tau_int_nm"]
        self.truth[3] = s["tau_a_nm"]

    def _drain(self, bus: can.BusABC, handlers: dict, t: float) -> None:
        proto = self.proto
        counters = self.counters
        log = self.can_log
        while True:
            msg = bus.recv(0.0)
            if msg is None:
                return
            counters.received += 1
            if log is not None:
                log.log_rx(t, msg.arbitration_id, msg.data)
            if msg.is_error_frame:
                self.sinp.can_error_frames += 1
                if msg.arbitration_id & CAN_ERR_BUSOFF:
                    self.sinp.can_bus_off = True
                elif msg.arbitration_id & CAN_ERR_RESTARTED:
                    self.sinp.can_bus_off = False
                continue
            handler = handlers.get(msg.arbitration_id)
            if handler is None:
                counters.unknown += 1
                counters.malformed += 1
                self.sinp.malformed_frames += 1
                continue
            try:  # the Message (not id + data): extended/remote frames aliasing a protocol ID are malformed
                _, signals = proto.decode(msg)
            except MalformedFrame:
                counters.malformed += 1
                self.sinp.malformed_frames += 1
                continue
            handler(signals)

    def _send(
        self, bus: can.BusABC, frame_id: int, pack: Callable[..., bytes], values: tuple, t: float
    ) -> bool:
        try:
            data = pack(*values)
        except EncodeFailed:
            self.counters.encode_failures += 1
            return False
        # a preallocated Message rewritten (no allocation per send): a peer on a zero-copy bus
        # (device/inproc_bus.py) may lag 3 frames of a type behind before its object is rewritten
        msg = self._tx_pool.message(frame_id, data)
        try:
            bus.send(msg, timeout=0.0)
        except can.CanError as exc:
            self.counters.send_failures += 1
            if getattr(exc, "error_code", None) == errno.ENOBUFS:
                self.sinp.can_tx_queue_full += 1
            # a full queue loses the frame too: it counts toward the CAN_TX_LOST streak
            self.sinp.can_send_failures += 1
            return False
        self.counters.sent += 1
        if self.can_log is not None:
            self.can_log.log_tx(t, frame_id, data)
        return True

    # ----------------------------------------------------------------- the cycle (paper Fig. 2)
    def cycle(self, t: float, lateness: float = 0.0) -> None:
        """One control period at controller time ``t`` (s)."""
        c0 = time.perf_counter()
        self.t_now = t
        if self._staged is not None:
            self._apply_staged()
        self._receive(t)  # CAN in: decode, sequence numbers, freshness
        theta, dtheta, tau_r, tau_lc = self._sense()  # encoder, velocity filter, current, load cell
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
        enable = dec.motor_enable and self.enable_requested and self.running and self.ramp.motor_enable
        tau_cmd = dec.tau_out if enable else 0.0
        self.tau_cmd = tau_cmd
        self._transmit(t, tau_cmd, enable, theta_ref, mode)  # CAN out: command, heartbeat, display
        # record: the whole row in one struct.pack_into (RECORD_FIELDS order: the paper's six estimates
        # in the middle, the others after compute_s)
        e = ests
        tr = self.truth
        slots = self._slots
        compute = time.perf_counter() - c0
        self._row.pack_into(
            self.ring.slot(), 0,  # type: ignore[arg-type]  # an ndarray row is a writable buffer
            self.cycle_no, t, self.experiment.number if self.experiment is not None else 0, self.user,
            int(mode), theta_ref, dtheta_ref, theta, dtheta, tau_r, tau_cmd, tau_ff, tau_lc,
            1.0 if enable else 0.0, kv, bv, e[0], e[1], e[2], e[3], e[4], e[5],
            tr[0], tr[1], tr[2], tr[3], dec.flags, dec.severity,
            slots["encoder"].seq, slots["current"].seq, slots["load_cell"].seq, self.cmd_seq,
            lateness, compute, *e[6:],
        )  # fmt: skip
        self.ring.commit()
        self.cycle_no += 1
        if self.inbox is not None:
            self.inbox.poll(self, t)
        self.timing.add(self.sinp.dt, lateness, compute)

    def _receive(self, t: float) -> None:
        """Drain both buses; then every sensor's freshness for this cycle."""
        self.freshness.begin_cycle()
        self._drain(self.bus, self._decoders, t)
        if self.sim_bus is not None:
            self._drain(self.sim_bus, self._sim_decoders, t)
        elif self.sim_link is not None:
            self.truth[:] = self.sim_link.truth_sample()
        self.fw_status_age += 1
        self.freshness.end_drain()

    def _sense(self) -> tuple[float, float, float, float]:
        """``(theta, dtheta, tau_r, tau_lc)`` in rad, rad/s, N m, N m from the latest samples."""
        theta = self.theta
        enc = self._slots["encoder"]
        dtheta = self.vel.update(theta, enc.periods) if enc.fresh else self.vel.value
        self.dtheta = dtheta
        u = self.units
        return theta, dtheta, u.tau_of_current(self.current_a), u.tau_of_force(self.lc_force)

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
        slots = self._slots
        enc, cur, lc = slots["encoder"], slots["current"], slots["load_cell"]
        si.t = t
        si.theta = theta
        si.dtheta = dtheta
        si.tau_requested = tau_req
        si.tau_previous = self.tau_cmd
        si.load_cell_force_n = self.lc_force
        si.load_cell_saturated = self.lc_saturated
        si.motor_current_a = self.current_a
        si.motor_enabled_fw = self.motor_enabled_fw
        si.age_encoder, si.age_current, si.age_load_cell = enc.age, cur.age, lc.age
        si.gaps_encoder, si.gaps_current, si.gaps_load_cell = (
            enc.gaps_this_cycle, cur.gaps_this_cycle, lc.gaps_this_cycle
        )  # fmt: skip
        si.fw_fault_word = self.fw_status_word
        si.fw_estop = self.fw_estop
        si.fw_state = self.fw_state
        si.fw_status_age = self.fw_status_age
        si.fw_reboots = self.fw_reboots
        si.estimates = ests
        si.overrun_streak = self.timing.overrun_streak
        si.staging_failures = self._staging_failed
        si.log_write_failed = self.log_write_failed
        si.dt = (t - self._last_t) if self._last_t is not None else self.ts
        self._last_t = t
        dec = self.supervisor.evaluate(si)
        # per-cycle deltas, counted since the last evaluation
        si.can_error_frames = si.can_send_failures = si.can_tx_queue_full = si.malformed_frames = 0
        si.staging_failures = self._staging_failed = 0
        return dec

    def _transmit(self, t: float, tau_cmd: float, enable: bool, theta_ref: float, mode: Mode) -> None:
        """MOTOR_CMD every cycle, DAEMON_HEARTBEAT at 10 Hz, the emulator's display."""
        self.cmd_seq = (self.cmd_seq + 1) & 0xFF
        reset = self.reset_pending
        self.reset_pending = False
        self._send(
            self.bus, self._id_cmd, self._pack_cmd, (tau_cmd, int(enable), int(reset), self.cmd_seq), t
        )
        self._hb_counter += 1
        if self._hb_counter >= self._hb_every:
            self._hb_counter = 0
            state = 2 if enable else 1
            self._send(self.bus, self._id_hb, self._pack_hb, (self.cycle_no & 0xFF, state), t)
        if self.sim_bus is not None:
            disp = (theta_ref, int(mode), self.cmd_seq)
            self._send(self.sim_bus, self._id_disp, self._pack_disp, disp, t)
        elif self.sim_link is not None:
            self.sim_link.display(theta_ref, int(mode))


def record_row(width: int) -> struct.Struct:
    """The packer of one record row (float64 x ``width``), after checking the layout it assumes: the
    bank's estimates are the paper's six in RECORD_FIELDS' middle, then every column after
    ``compute_s`` (the SAKF's and any registered observer's, in bank order)."""
    cols = [COL[c] for c in bank.columns()]
    head = COL["compute_s"] + 1
    paper = list(range(COL["est_gmo_int_nm"], COL["est_kfm_act_nm"] + 1))
    if cols[:6] != paper or cols[6:] != list(range(head, width)):
        raise RuntimeError(f"record layout {cols} (width {width}) is not the one Daemon.cycle packs")
    return struct.Struct(f"={width}d")
