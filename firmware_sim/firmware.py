"""The emulated motor firmware: a CAN node over any python-can bus (timing model: README, "CAN protocol").

Uses the shared protocol (``anklebot_hil.device.protocol`` over ``device_profiles/anklebot.dbc``). One
:meth:`Firmware.tick` = one firmware period ``Ts = 1 / rate_hz`` of emulator time:

1. drain the rx queues non-blocking (MOTOR_CMD, DAEMON_HEARTBEAT on ``bus``; SIM_DISPLAY on ``sim_bus``,
   or the newest display from ``sim_link``);
   malformed frames are counted per kind (``counters``) and dropped, never raised; a MOTOR_CMD that fails
   to decode (DLC, torque outside the DBC range) latches ``CMD_INVALID``;
2. apply the newest valid MOTOR_CMD: ``reset_faults`` rising edge clears the latched faults whose cause is
   gone; the setpoint is clipped to ``actuator.torque_limit_nm`` and slew-limited to
   ``torque_rate_limit_nm_per_s``; the motor runs only when ``enable`` = 1 and ``fault_word`` = 0;
3. firmware watchdog (emulator time): armed by the first valid MOTOR_CMD; trips (latches ``WATCHDOG``,
   motor off at once) when no valid MOTOR_CMD arrived for ``emulator.watchdog_ms`` (20 ms = 40 ticks at
   2 kHz); a separate liveness timeout on DAEMON_HEARTBEAT (armed by the first heartbeat,
   ``emulator.heartbeat_timeout_ms``, 350 ms = 3.5 heartbeat periods) trips it too. A heartbeat does
   not feed the 20 ms command watchdog: it carries no setpoint, and holding a stale setpoint for 100 ms
   is what the watchdog is there to prevent.
   A DAEMON_HEARTBEAT with state FAULT or STOPPING switches the motor off (not latched);
4. simulated patient (:mod:`firmware_sim.patient`) from the last SIM_DISPLAY (reference, instructed mode),
   then the plant (:mod:`firmware_sim.plant`) over ``Ts`` with the applied torque (torque-gain error);
5. sample the sensors (:mod:`firmware_sim.sensors`) and send ENCODER, MOTOR_CURRENT (with the
   motor-side encoder count), LOAD_CELL with
   ``seq = k mod 256``; FW_STATUS every 10 ms and at once when ``fault_word`` or ``state`` changes;
   FW_HEARTBEAT every 100 ms; SIM_TRUTH_A/B on ``sim_bus`` (same seq), or the plant state into
   ``sim_link`` (the emulator process's shared-memory sim channel:
   :mod:`anklebot_hil.device.shm_sim_link`; fault specs that name SIM frames do not apply to it).

Firmware-side limits (latched): ``ROM_LIMIT`` when the angle passes a hard stop of
``range_of_motion``; ``OVERVELOCITY`` above 2x ``range_of_motion.velocity_limit_rad_s`` (the daemon's
supervisor is expected to act first). E-stop (fault ``estop``): ``ESTOP`` latched, MOTOR_CURRENT.estop = 1
while pressed. Reboot (fault ``reboot``): silent for the fault duration, then tick counter/seq, uptime and
counters restart at 0, the command and watchdog are cleared and ``REBOOT`` is latched. The plant keeps
moving meanwhile (physics does not reboot). ``state``: BOOT while rebooting, FAULT when ``fault_word`` != 0,
ENABLED when the motor runs, else READY.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from pathlib import Path

import can

from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.profile import Profile, load_profile
from anklebot_hil.device.protocol import (
    DaemonState,
    EncodeFailed,
    FaultBit,
    FwState,
    MalformedFrame,
    MessagePool,
    Protocol,
    to_message,
)
from firmware_sim.bus_io import discard_pending, send
from firmware_sim.faults import ActiveFaults, Fault, FaultPlan
from firmware_sim.patient import PatientParams
from firmware_sim.realtime import Pacing, run_realtime
from firmware_sim.robot import (
    SimLinkEnd,
    Stoppable,
    Truth,
    build_robot,
    clip,
    physics_step,
    robot_stats,
    robot_truth,
    truth_sample,
)
from firmware_sim.sensor_faults import faulted_sensor_frames

__all__ = ["Firmware", "build_robot", "physics_step"]  # the robot's two names importable from here as before

STATUS_PERIOD_S = 0.010
HEARTBEAT_PERIOD_S = 0.100
OVERVELOCITY_FACTOR = 2.0
_NO_FAULTS = ActiveFaults(())


class Firmware:
    """Emulated ankle-robot firmware node (see the module docstring for the behaviour).

    ``Firmware(profile, user_id, bus, sim_bus=None, seed=0, rate_hz=DEFAULT_RATE_HZ, faults=None)``;
    ``tick()`` once per period (lockstep) or ``run_realtime(stop_event)``; ``truth``: the ground truth.
    ``seed`` draws the true plant (the seeded identification error), the patient's effort and the sensor
    noise; ``plant_seed``, when given, draws the true plant instead, so that sessions with different
    ``seed`` share one robot and user (a study on the robot ``identify --seed S`` measured).
    """

    def __init__(
        self,
        profile: Profile | str | Path,
        user_id: int | str,
        bus: can.BusABC,
        sim_bus: can.BusABC | None = None,
        seed: int | None = 0,
        rate_hz: float = DEFAULT_RATE_HZ,
        faults: FaultPlan | list[Fault] | None = None,
        *,
        protocol: Protocol | None = None,
        sim_link: SimLinkEnd | None = None,
        mode: Mode = Mode.PASSIVE,
        identification_error: float | None = None,
        theta0: float = 0.0,
        patient_params: PatientParams | None = None,
        plant_seed: int | None = None,
        friction: bool = True,
        gravity: bool = True,
        end_stops: bool = True,
        foot_attached: bool = True,
    ) -> None:
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise ValueError("rate_hz must be a positive finite number")
        prof = profile if isinstance(profile, Profile) else load_profile(profile)
        self.profile = prof
        self.user_id = str(user_id)
        self.bus = bus
        self.sim_bus = sim_bus
        if sim_bus is not None and sim_link is not None:
            raise ValueError("Firmware: a sim channel is sim_bus or sim_link, not both")
        self.sim_link = sim_link
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.proto = protocol if protocol is not None else Protocol()
        self.faults = faults if isinstance(faults, FaultPlan) else FaultPlan(faults or (), seed=seed)
        self.params, self.plant, self.patient, self.sensors = build_robot(
            prof, user_id, seed, self.dt, mode=mode, identification_error=identification_error, theta0=theta0,
            patient_params=patient_params, friction=friction, gravity=gravity, end_stops=end_stops,
            foot_attached=foot_attached, plant_seed=plant_seed,
        )  # fmt: skip
        act = prof.actuator
        self.torque_limit = act.torque_limit_nm
        self.slew_per_tick = act.torque_rate_limit_nm_per_s * self.dt
        rom = prof.range_of_motion
        self.hard_min, self.hard_max = rom.hard_min_rad, rom.hard_max_rad
        self.overvelocity = OVERVELOCITY_FACTOR * rom.velocity_limit_rad_s
        self.watchdog_ticks = max(1, round(prof.emulator.watchdog_ms * 1e-3 * self.rate_hz))
        self.hb_timeout_ticks = max(1, round(prof.emulator.heartbeat_timeout_ms * 1e-3 * self.rate_hz))
        self.status_every = max(1, round(STATUS_PERIOD_S * self.rate_hz))
        self.heartbeat_every = max(1, round(HEARTBEAT_PERIOD_S * self.rate_hz))

        p = self.proto
        ids = p.ids
        self._id_cmd = ids["MOTOR_CMD"]
        self._ids = dict(ids)
        self._pk = {name: p.packer(name) for name in ids}
        # every frame it sends without a fault in force is a rewritten preallocated Message
        self._tx_pool = MessagePool({fid: p.lengths[name] for name, fid in ids.items()})
        self.counters: dict[str, int] = {}
        self.total_ticks = 0  # never reset (emulator time)
        self._reset_node()
        self.theta_ref = 0.0
        self.instructed_mode = int(mode)
        self._delayed: deque[tuple[int, bool, can.Message]] = deque()
        self._frozen: dict[Fault, float] = {}
        self._active: ActiveFaults = _NO_FAULTS
        self._estop_pressed = False
        self._reboot_until = -1
        self._handled_reboots: set[Fault] = set()
        self._last_values = {"encoder": 0.0, "current": 0.0, "load_cell": 0.0, "motor_encoder": 0.0}

    # ------------------------------------------------------------------------------------------- state
    def _reset_node(self) -> None:
        """Power-on state of the MCU (construction and after a reboot)."""
        self.tick_count = 0
        self.fault_word = 0
        self.cmd_torque = 0.0
        self.cmd_enable = False
        self._reset_level = False
        self.cmd_tick = -1  # tick of the last valid MOTOR_CMD (-1: watchdog not armed)
        self.hb_tick = -1
        self.daemon_state = -1
        self.enabled = False
        self.tau_cmd = 0.0  # clipped, slew-limited setpoint actually commanded to the drive
        self.watchdog_tripped = False
        self.status_counter = 0
        self.heartbeat_counter = 0
        self.boot_tick = self.total_ticks
        self._last_status = (-1, -1)

    @property
    def t(self) -> float:
        """Emulator time (s) = total ticks x Ts (not reset by a reboot)."""
        return self.total_ticks * self.dt

    @property
    def state(self) -> FwState:
        if self._reboot_until > self.total_ticks:
            return FwState.BOOT
        if self.fault_word:
            return FwState.FAULT
        return FwState.ENABLED if self.enabled else FwState.READY

    @property
    def truth(self) -> Truth:
        return robot_truth(self.plant, self.patient, self.t, (self.tick_count - 1) & 0xFF)

    def truth_sample(self) -> tuple[float, float, float, float]:
        """``(theta, dtheta, tau_int, tau_a)`` of :attr:`truth` without building it (every cycle)."""
        return truth_sample(self.plant)

    def stats(self) -> dict[str, object]:
        """Counters (rx/malformed/fault/watchdog/tx errors), state and the true parameter factors."""
        return robot_stats(
            self.total_ticks, self.faults, self.params, self.sensors, t_s=self.t, state=self.state.name,
            fault_word=int(self.fault_word), counters=dict(self.counters),
        )  # fmt: skip

    def display(self, theta_ref: float, mode: int) -> None:
        """Set what the simulated patient sees (in-process alternative to SIM_DISPLAY)."""
        self.theta_ref = float(theta_ref)
        self.instructed_mode = int(mode)

    def _count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    # -------------------------------------------------------------------------------------------- rx
    def _drain(self, bus: can.BusABC, af: ActiveFaults) -> None:
        proto_decode = self.proto.decode
        while True:
            try:
                msg = bus.recv(timeout=0.0)
            except (can.CanError, OSError, ValueError):
                self._count("rx_bus_error")
                return
            if msg is None:
                return
            if msg.is_error_frame:  # a controller report, not a frame from the daemon
                self._count("rx_error_frame")
                continue
            fid = msg.arbitration_id
            try:
                name, sig = proto_decode(msg)
            except MalformedFrame as exc:
                self._count(f"malformed_{exc.kind.value}")
                if fid == self._id_cmd:
                    self.fault_word |= FaultBit.CMD_INVALID
                continue
            except Exception:  # a malformed frame must never crash the node
                self._count("malformed_payload")
                continue
            if af.drop_rx and self.faults.hits(af.drop_rx.get(name)):
                self._count(f"fault_drop_rx_{name}")
                continue
            if name == "MOTOR_CMD":
                self._count("rx_motor_cmd")
                self.cmd_tick = self.tick_count
                self.cmd_torque = float(sig["torque_setpoint_nm"])
                self.cmd_enable = bool(sig["enable"])
                reset = bool(sig["reset_faults"])
                if reset and not self._reset_level:
                    self._reset_faults()
                self._reset_level = reset
            elif name == "DAEMON_HEARTBEAT":
                self._count("rx_daemon_heartbeat")
                self.hb_tick = self.tick_count
                self.daemon_state = int(sig["state"])
            elif name == "SIM_DISPLAY":
                self._count("rx_sim_display")
                self.theta_ref = float(sig["theta_ref_rad"])
                self.instructed_mode = int(sig["mode"])
            else:
                self._count("rx_ignored")

    def _reset_faults(self) -> None:
        """Clear latched faults whose cause is gone (MOTOR_CMD.reset_faults rising edge)."""
        s = self.plant.state
        keep = 0
        if self._estop_pressed:
            keep |= FaultBit.ESTOP
        if not (self.hard_min <= s.theta <= self.hard_max):
            keep |= FaultBit.ROM_LIMIT
        if abs(s.dtheta) > self.overvelocity:
            keep |= FaultBit.OVERVELOCITY
        for name in self._active.fw_bits:
            keep |= FaultBit[name.upper()]
        self.fault_word &= keep
        self.watchdog_tripped = False
        self._count("fault_resets")

    # ------------------------------------------------------------------------------------------ tick
    def tick(self) -> None:
        """One firmware period: rx, command + watchdog, patient + plant, sensors, tx."""
        k_total = self.total_ticks
        # +1 ns: a window [start, end) given in seconds maps onto whole ticks despite float rounding
        af = self.faults.at(k_total * self.dt + 1e-9) if self.faults else _NO_FAULTS
        if af is not self._active:
            self._on_faults_changed(af)
        if self._reboot_until > k_total:  # MCU down: the plant moves on with the motor off
            self._physics(0.0)
            self.total_ticks = k_total + 1
            return
        if self._reboot_until == k_total:
            self._reboot_until = -1
            self._reset_node()
            self.fault_word |= FaultBit.REBOOT
            self._drain_discard()
        self._drain(self.bus, af)
        if self.sim_bus is not None:
            self._drain(self.sim_bus, af)
        elif self.sim_link is not None:
            shown = self.sim_link.read_display()
            if shown is not None:  # as the frames' drain: the newest display wins, every one counted
                self._count("rx_sim_display", shown[2])
                self.theta_ref = shown[0]
                self.instructed_mode = shown[1]
        k = self.tick_count
        # --- watchdog (emulator time) and latched limits
        if self.cmd_tick >= 0 and k - self.cmd_tick >= self.watchdog_ticks:
            self._trip_watchdog("cmd")
        if self.hb_tick >= 0 and k - self.hb_tick >= self.hb_timeout_ticks:
            self._trip_watchdog("heartbeat")
        if self._estop_pressed:
            self.fault_word |= FaultBit.ESTOP
        if af.fw_bits:
            for name in af.fw_bits:
                self.fault_word |= FaultBit[name.upper()]
        s = self.plant.state
        if not (self.hard_min <= s.theta <= self.hard_max):
            self.fault_word |= FaultBit.ROM_LIMIT
        if abs(s.dtheta) > self.overvelocity:
            self.fault_word |= FaultBit.OVERVELOCITY
        # --- command
        run = (
            self.cmd_enable
            and not self.fault_word
            and self.daemon_state not in (DaemonState.FAULT, DaemonState.STOPPING)
        )
        if run:
            target = self.cmd_torque
            lim = self.torque_limit
            target = lim if target > lim else (-lim if target < -lim else target)
            prev = self.tau_cmd if self.enabled else 0.0
            d = target - prev
            sl = self.slew_per_tick
            tau = prev + (sl if d > sl else (-sl if d < -sl else d))
        else:
            tau = 0.0
        self.enabled = run
        self.tau_cmd = tau
        # --- patient + plant
        st = self._physics(tau)
        # --- sensors + tx
        try:
            self._send_samples(st, af)
        except EncodeFailed:  # e.g. a NaN from a diverged custom plant: count, keep ticking
            self._count("tx_encode_failed")
        self.tick_count = k + 1
        self.total_ticks = k_total + 1

    def _physics(self, tau_cmd: float):  # noqa: ANN202 - PlantState
        return physics_step(
            self.plant, self.patient, self.sensors, tau_cmd, self.theta_ref, self.instructed_mode
        )

    def _trip_watchdog(self, why: str) -> None:
        if not self.watchdog_tripped:
            self._count(f"watchdog_trips_{why}")
        self.watchdog_tripped = True
        self.fault_word |= FaultBit.WATCHDOG
        self.cmd_enable = False
        self.cmd_torque = 0.0
        self.cmd_tick = -1  # re-armed by the next valid MOTOR_CMD
        if why == "heartbeat":
            self.hb_tick = -1

    def _drain_discard(self) -> None:
        """Frames queued while the MCU was down are lost."""
        for bus in (self.bus, self.sim_bus):
            n = discard_pending(bus) if bus is not None else 0
            if n:
                self._count("rx_lost_in_reboot", n)

    def _on_faults_changed(self, af: ActiveFaults) -> None:
        new = af.newly_active(self._active)
        self._active = af
        for f in new:
            self._count(f"fault_{f.kind}")
            if f.kind == "reboot" and f not in self._handled_reboots:
                self._handled_reboots.add(f)
                self._reboot_until = self.total_ticks + max(1, round(f.duration_s * self.rate_hz))
                self.enabled = False
                self.tau_cmd = 0.0
            elif f.kind == "freeze":
                self._frozen[f] = self._last_values[f.target]
        self._estop_pressed = af.estop
        for f in list(self._frozen):
            if f not in af.faults:
                del self._frozen[f]

    # ------------------------------------------------------------------------------------------- tx
    def _send_samples(self, st, af: ActiveFaults) -> None:  # noqa: ANN001 - PlantState
        seq = self.tick_count & 0xFF
        sens = self.sensors
        theta = st.theta
        current = sens.motor_current(self.tau_cmd)
        force, sat = sens.load_cell(st.tau_int)
        lv = self._last_values
        lv["encoder"], lv["current"], lv["load_cell"], lv["motor_encoder"] = theta, current, force, theta
        fault_bit = 1 if self.fault_word else 0
        wd = 1 if self.watchdog_tripped else 0
        estop = 1 if self._estop_pressed else 0
        en = 1 if self.enabled else 0
        pk = self._pk
        if af.sensor:
            bits = (en, fault_bit, estop, wd)
            enc, cur, lc = faulted_sensor_frames(
                pk, sens, af, self.faults, self._frozen, theta, current, force, sat, seq, bits
            )
        else:
            enc = pk["ENCODER"](sens.encoder_counts(theta), seq)
            cur = pk["MOTOR_CURRENT"](
                clip(current, 20.0), en, fault_bit, estop, wd, seq, sens.motor_counts(theta)
            )
            lc = pk["LOAD_CELL"](force, 1 if sat else 0, seq)
        if sat:
            self._count("load_cell_saturated")
        send = self._send
        send("ENCODER", enc, af, False)
        send("MOTOR_CURRENT", cur, af, False)
        send("LOAD_CELL", lc, af, False)
        k = self.tick_count
        state = int(self.state)
        status_key = (self.fault_word, state)
        if k % self.status_every == 0 or status_key != self._last_status:
            self._last_status = status_key
            uptime = int((self.total_ticks - self.boot_tick) * self.dt) & 0xFFFF
            send("FW_STATUS", pk["FW_STATUS"](self.fault_word, state, self.status_counter, uptime), af, False)
            self.status_counter = (self.status_counter + 1) & 0xFF
        if k % self.heartbeat_every == 0:
            send("FW_HEARTBEAT", pk["FW_HEARTBEAT"](self.heartbeat_counter, state), af, False)
            self.heartbeat_counter = (self.heartbeat_counter + 1) & 0xFF
        if self.sim_bus is not None:
            send("SIM_TRUTH_A", pk["SIM_TRUTH_A"](clip(theta, 100.0), clip(st.dtheta, 100.0), seq), af, True)
            send(
                "SIM_TRUTH_B",
                pk["SIM_TRUTH_B"](clip(st.tau_int, 100.0), clip(st.tau_a, 100.0), seq),
                af,
                True,
            )
        elif self.sim_link is not None:  # the values truth_sample gives in one process, not the frames'
            self.sim_link.write_truth(st.theta, st.dtheta, st.tau_int, st.tau_a)
        if af.unknown and not af.silence:
            for fid, dlc in af.unknown:
                self._tx(self.bus, to_message(fid, bytes(dlc)))
        if self._delayed:
            now = self.total_ticks
            while self._delayed and self._delayed[0][0] <= now:
                _, sim, msg = self._delayed.popleft()
                if sim or not af.silence:
                    self._tx(self.sim_bus if sim else self.bus, msg)

    def _send(self, name: str, data: bytes, af: ActiveFaults, sim: bool) -> None:
        bus = self.sim_bus if sim else self.bus
        if af.faults:  # (not `if af:`, a Python __bool__ call per frame)
            if af.silence and not sim:
                return
            if self.faults.hits(af.drop_tx.get(name)):
                self._count(f"fault_drop_tx_{name}")
                return
            msg = to_message(self._ids[name], af.truncated(name, data))
            n_send = 1 + af.dup_tx.get(name, 0)
            delay = af.delay_tx.get(name)
            if delay is not None:  # only the delayed type waits; the others are not blocked behind it
                due = self.total_ticks + max(0, round(delay * self.rate_hz))
                for _ in range(n_send):
                    self._delayed.append((due, sim, msg))
                return
            for _ in range(n_send):
                self._tx(bus, msg)
            return
        self._tx(bus, self._tx_pool.message(self._ids[name], data))

    def _tx(self, bus: can.BusABC | None, msg: can.Message) -> None:
        if bus is not None:
            send(bus, msg, self.counters)

    # ------------------------------------------------------------------------------------ realtime
    def run_realtime(
        self,
        stop_event: Stoppable,
        spin_s: float = 0.0,
        max_catchup_ticks: int = 20,
        wait_command: Callable[[float], bool] | None = None,
        pace_timeout_s: float = 1.0,
        pace_idle_s: float = 0.0,
    ) -> dict[str, float]:
        """Tick at ``rate_hz`` on absolute deadlines until ``stop_event`` is set
        (:func:`firmware_sim.realtime.run_realtime`; ``wait_command``: paced mode); timing statistics."""
        out = run_realtime(
            self, stop_event, Pacing(spin_s, max_catchup_ticks, wait_command, pace_timeout_s, pace_idle_s)
        )
        self._count("rt_overruns", int(out["overruns"]))
        self._count("rt_rebased_ticks", int(out["rebased"]))
        return out
