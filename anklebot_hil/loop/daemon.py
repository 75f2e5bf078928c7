"""The fixed-rate daemon cycle: receive, decode, check freshness, estimate, control, supervise, send.

Imperative shell around the pure core (controller, observers, supervisor). The hot path allocates
nothing heavy, does no I/O besides CAN, no logging and no JSON: each cycle's record goes into a
preallocated :class:`~anklebot_hil.core.record.RecordRing` that the publisher and the logger drain from
their own threads.
"""

from __future__ import annotations

import errno
import math
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Protocol as TypingProtocol

import can

from anklebot_hil.core.controller import ImpedanceController, VelocityFilter
from anklebot_hil.core.experiments import Experiment, get_experiment
from anklebot_hil.core.model import active_model
from anklebot_hil.core.record import COL, RecordRing
from anklebot_hil.core.timing import LoopTiming
from anklebot_hil.device.profile import Mode, Profile
from anklebot_hil.device.protocol import (
    EncodeFailed,
    FaultBit,
    MalformedFrame,
    Protocol,
    seq_delta,
    to_message,
)
from anklebot_hil.loop.commands import OBSERVERS, CommandInbox
from anklebot_hil.observers import ObserverParams, default_observers
from anklebot_hil.safety import SafetyConfig, ShutdownRamp, Supervisor

SENSORS = ("encoder", "current", "load_cell")
#: command parameter name -> ObserverParams field, per algorithm (commands.PARAM_BOUNDS)
PARAM_FIELDS = {
    "gmo": {"K_I": "gmo_k_i"},
    "kf": {"q": "kf_q", "r": "kf_r"},
    "kfm": {"q": "kfm_q", "r": "kfm_r"},
}
UPTIME_WRAP_S = 1 << 16  # FW_STATUS.uptime_s is 16 bits
CAN_ERR_BUSOFF = 0x40
CAN_ERR_RESTARTED = 0x100


class CanLog(TypingProtocol):
    """Where raw frames go for the log (``mcap_log.CanFrameLog`` or ``shm.SharedCanLog``)."""

    def log_rx(self, t: float, arb_id: int, data: bytes) -> None: ...

    def log_tx(self, t: float, arb_id: int, data: bytes) -> None: ...


class SimLink(TypingProtocol):
    """In-process stand-in for the emulator's sim channel (ground truth in, display out).

    Never read for control: the truth only goes into the record for evaluation.
    """

    @property
    def truth(self): ...  # noqa: ANN201 - has theta, dtheta, tau_int, tau_a

    def display(self, theta_ref: float, mode: int) -> None: ...


NAN = float("nan")


@dataclass
class FrameCounters:
    """Bus-level counters, per direction and per sensor type."""

    received: int = 0
    sent: int = 0
    malformed: int = 0
    send_failures: int = 0
    encode_failures: int = 0
    staging_failures: int = 0
    unknown: int = 0
    seq_gaps: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SENSORS, 0))
    lost: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SENSORS, 0))
    stale_cycles: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SENSORS, 0))
    duplicates: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SENSORS, 0))
    out_of_order: dict[str, int] = field(default_factory=lambda: dict.fromkeys(SENSORS, 0))

    def as_dict(self) -> dict:
        return {
            "sent": self.sent,
            "received": self.received,
            "dropped": sum(self.lost.values()),
            "malformed": self.malformed,
            "unknown_id": self.unknown,
            "send_failures": self.send_failures,
            "encode_failures": self.encode_failures,
            "seq_gaps": dict(self.seq_gaps),
            "lost_by_type": dict(self.lost),
            "stale_cycles": dict(self.stale_cycles),
            "duplicates": dict(self.duplicates),
            "out_of_order": dict(self.out_of_order),
        }


class _SensorSlot:
    """Latest value of one sensor frame type and its freshness."""

    __slots__ = ("seq", "fresh", "age", "gaps_this_cycle", "ever", "periods", "backwards", "cycle_seq")

    def __init__(self) -> None:
        self.seq = -1
        self.fresh = False
        self.age = 0  # cycles since the last new frame (counts from start-up until the first one)
        self.gaps_this_cycle = 0
        self.ever = False
        self.periods = 1  # firmware ticks between the samples used in the last two cycles
        self.cycle_seq = -1  # seq of the sample used in the previous cycle
        self.backwards = 0  # consecutive frames numbered behind the last accepted one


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
        observer_params: dict | None = None,
        safety: dict | None = None,
        ring: RecordRing | None = None,
        protocol: Protocol | None = None,
        can_log: CanLog | None = None,
        sim_link: SimLink | None = None,
        realtime: bool = False,
        inbox: CommandInbox | None = None,
    ) -> None:
        self.profile = profile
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
        self.supervisor = Supervisor(profile, self.ts, SafetyConfig.model_validate(safety or {}))
        self.sinp = self.supervisor.input
        self.ramp = ShutdownRamp(self.ts, self.supervisor.config.shutdown_ramp_s)
        self._rad_per_count = 2.0 * math.pi / profile.encoder.counts_per_rev
        self._zero = profile.encoder.zero_offset_counts
        self._nm_per_a = profile.actuator.joint_nm_per_a
        lc = profile.load_cell
        self._lc_gain = lc.scale * lc.lever_arm_m
        self._lc_offset = lc.offset_n
        self._ramp_s = ramp_s
        # sensor state
        self._slots = {name: _SensorSlot() for name in SENSORS}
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
        self._last_t = None
        self._hb_every = max(1, int(round(rate_hz / 10.0)))
        self._hb_counter = 0
        p = self.proto
        self._id_cmd, self._pack_cmd = p.id.MOTOR_CMD, p.packer("MOTOR_CMD")
        self._id_hb, self._pack_hb = p.id.DAEMON_HEARTBEAT, p.packer("DAEMON_HEARTBEAT")
        self._id_disp, self._pack_disp = p.id.SIM_DISPLAY, p.packer("SIM_DISPLAY")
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
            active = {m: active_model(self.profile, user, m) for m in Mode}
            observers = default_observers(
                self.profile, user, mode0, trajectory.omegas, self.ts, self.obs_params
            )

            def apply() -> None:
                self.experiment = exp
                self.user = user
                self.trajectory = trajectory
                self.mode_override = None
                self._mode = mode0
                self.active = active
                self.observers = observers
                self.exp_t0 = self.t_now
                self.running = start_now
                self.finished = False

            return apply

        msg = f"experiment {exp.number} for user {user} ({exp.duration_s:.0f} s)"
        if staged:
            self._staged = self._staging.submit(build)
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
            idx = OBSERVERS.index(observer)
            field_name = PARAM_FIELDS[observer.rsplit("_", 1)[0]][param]
        except (ValueError, KeyError):
            return False, f"unknown observer parameter {observer}.{param}"
        if self._staged is not None:
            return False, "busy: a previous experiment or parameter change is still being prepared"
        obs = self.observers[idx]
        try:
            params = obs.params.model_copy(update={field_name: value})
            params = type(obs.params).model_validate(params.model_dump())
            obs._check_params(params)
        except (ValueError, TypeError) as exc:
            return False, f"{observer}.{param} = {value}: {exc}"

        def build() -> Callable[[], None]:
            plans = obs.prepare_params(params)
            return lambda: obs.apply_params(params, plans)

        self._staged = self._staging.submit(build)
        return True, f"{observer}.{param} = {value:g}: gains recomputed off the loop, in effect within ~0.1 s"

    def _apply_staged(self) -> None:
        fut = self._staged
        if fut is not None and fut.done():
            self._staged = None
            try:
                fut.result()()
            except Exception:  # noqa: BLE001 - a failed preparation must not stop the loop
                self.counters.staging_failures += 1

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
            if all(slot.ever for slot in self._slots.values()):
                for slot in self._slots.values():
                    slot.age = 0
                self.fw_status_age = 0
                return True
            time.sleep(poll_s)
        return False

    def begin_shutdown(self) -> None:
        """SIGTERM: ramp the torque to zero, then disable the motor (see :class:`ShutdownRamp`)."""
        self.ramp.start()

    @property
    def shutdown_done(self) -> bool:
        return self.ramp.done

    def close(self) -> None:
        self._staging.shutdown(wait=False, cancel_futures=True)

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
            "feedforward": {"friction": self.ctrl.friction_on, "gravity": self.ctrl.gravity_on},
            "observers": [o.describe() for o in self.observers],
        }

    # ----------------------------------------------------------------- frame handlers
    def _fresh(self, name: str, seq: int) -> bool:
        """Sequence bookkeeping of a sensor frame; False = do not use its value.

        +1 is the normal case; a forward jump is a gap (the skipped frames are counted as lost); the
        same number again is a duplicate; a number *behind* the last one is a late frame (e.g. released
        by a delaying gateway) and is dropped so it cannot overwrite a newer value, unless three come
        in a row, which means the firmware restarted its counter (reboot): then it resynchronises.
        """
        slot = self._slots[name]
        if slot.ever:
            d = seq_delta(slot.seq, seq)
            if d == 0:
                self.counters.duplicates[name] += 1
                return False
            if d >= 128:
                slot.backwards += 1
                if slot.backwards < 3:
                    self.counters.out_of_order[name] += 1
                    return False
            elif d != 1:
                slot.gaps_this_cycle += 1
                self.counters.seq_gaps[name] += 1
                self.counters.lost[name] += d - 1
        slot.backwards = 0
        slot.ever = True
        slot.seq = seq
        slot.fresh = True
        return True

    def _on_encoder(self, s: dict) -> None:
        if self._fresh("encoder", s["seq"]):
            self.theta = (s["angle_counts"] - self._zero) * self._rad_per_count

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
                # SocketCAN error classes (linux/can/error.h): CAN_ERR_BUSOFF, CAN_ERR_RESTARTED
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
        msg = to_message(frame_id, data)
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

    # ----------------------------------------------------------------- the cycle
    def cycle(self, t: float, lateness: float = 0.0) -> None:
        """One control period at controller time ``t`` (s)."""
        c0 = time.perf_counter()
        self.t_now = t
        if self._staged is not None:
            self._apply_staged()
        for slot in self._slots.values():
            slot.fresh = False
            slot.gaps_this_cycle = 0
        self._drain(self.bus, self._decoders, t)
        if self.sim_bus is not None:
            self._drain(self.sim_bus, self._sim_decoders, t)
        elif self.sim_link is not None:
            tr = self.sim_link.truth
            truth = self.truth
            truth[0], truth[1], truth[2], truth[3] = tr.theta, tr.dtheta, tr.tau_int, tr.tau_a
        self.fw_status_age += 1
        for name, slot in self._slots.items():
            if slot.fresh:
                # ticks the new sample is after the previous cycle's (several if the daemon stalled
                # and drained a backlog, or frames were lost): what theta differences span
                slot.periods = seq_delta(slot.cycle_seq, slot.seq) if slot.cycle_seq >= 0 else 1
                slot.cycle_seq = slot.seq
                slot.age = 0
            else:
                slot.age += 1
                if slot.ever:
                    self.counters.stale_cycles[name] += 1

        theta = self.theta
        enc = self._slots["encoder"]
        dtheta = self.vel.update(theta, enc.periods) if enc.fresh else self.vel.value
        self.dtheta = dtheta
        tau_r = self.current_a * self._nm_per_a
        tau_lc = (self.lc_force - self._lc_offset) * self._lc_gain

        # experiment schedule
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
            act = self.active[mode]
            for obs in self.observers[3:]:
                obs.set_model(act)

        # observers (never fed back into control)
        ests = [obs.update(theta, dtheta, tau_r) for obs in self.observers]

        # controller (faded to zero by the shutdown ramp after SIGTERM)
        if self.running:
            tau_req, tau_ff = self.ctrl.torque(theta_ref, dtheta_ref, theta, dtheta, kv, bv)
        else:
            tau_req = tau_ff = 0.0
        ramp = self.ramp
        if ramp.state:
            tau_req = ramp.step(tau_req)

        # supervisor (before the command is sent)
        si = self.sinp
        si.t = t
        si.theta = theta
        si.dtheta = dtheta
        si.tau_requested = tau_req
        si.tau_previous = self.tau_cmd
        si.load_cell_force_n = self.lc_force
        si.load_cell_saturated = self.lc_saturated
        si.age_encoder = self._slots["encoder"].age
        si.age_current = self._slots["current"].age
        si.age_load_cell = self._slots["load_cell"].age
        si.gaps_encoder = self._slots["encoder"].gaps_this_cycle
        si.gaps_current = self._slots["current"].gaps_this_cycle
        si.gaps_load_cell = self._slots["load_cell"].gaps_this_cycle
        si.fw_fault_word = self.fw_status_word
        si.fw_estop = self.fw_estop
        si.fw_state = self.fw_state
        si.fw_status_age = self.fw_status_age
        si.fw_reboots = self.fw_reboots
        si.estimates = ests
        si.overrun_streak = self.timing.overrun_streak
        si.dt = (t - self._last_t) if self._last_t is not None else self.ts
        self._last_t = t
        dec = self.supervisor.evaluate(si)
        si.can_error_frames = 0
        si.can_send_failures = 0
        si.can_tx_queue_full = 0
        si.malformed_frames = 0
        tau_cmd = dec.tau_out
        enable = dec.motor_enable and self.enable_requested and self.running and ramp.motor_enable
        if not enable:
            tau_cmd = 0.0
        self.tau_cmd = tau_cmd

        # send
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

        # record
        row = self.ring.slot()
        row[COL["cycle"]] = self.cycle_no
        row[COL["t_s"]] = t
        row[COL["experiment"]] = exp.number if exp is not None else 0
        row[COL["user"]] = self.user
        row[COL["mode"]] = int(mode)
        row[COL["theta_ref_rad"]] = theta_ref
        row[COL["dtheta_ref_rad_s"]] = dtheta_ref
        row[COL["theta_rad"]] = theta
        row[COL["dtheta_rad_s"]] = dtheta
        row[COL["tau_r_nm"]] = tau_r
        row[COL["tau_cmd_nm"]] = tau_cmd
        row[COL["tau_ff_nm"]] = tau_ff
        row[COL["tau_lc_nm"]] = tau_lc
        row[COL["motor_enabled"]] = 1.0 if enable else 0.0
        row[COL["kv_nm_per_rad"]] = kv
        row[COL["bv_nms_per_rad"]] = bv
        row[COL["est_gmo_int_nm"] : COL["est_kfm_act_nm"] + 1] = ests
        row[COL["true_theta_rad"] : COL["true_tau_a_nm"] + 1] = self.truth
        row[COL["flags"]] = dec.flags
        row[COL["severity"]] = dec.severity
        row[COL["seq_enc"]] = self._slots["encoder"].seq
        row[COL["seq_cur"]] = self._slots["current"].seq
        row[COL["seq_lc"]] = self._slots["load_cell"].seq
        row[COL["seq_cmd"]] = self.cmd_seq
        row[COL["lateness_s"]] = lateness
        compute = time.perf_counter() - c0
        row[COL["compute_s"]] = compute
        self.ring.commit()
        self.cycle_no += 1
        if self.inbox is not None:
            self.inbox.poll(self, t)
        self.timing.add(si.dt, lateness, compute)
