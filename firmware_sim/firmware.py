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
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace as dc_replace
from pathlib import Path
from typing import NamedTuple
from typing import Protocol as TypingProtocol

import can
import numpy as np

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
from firmware_sim.faults import ActiveFaults, Fault, FaultPlan
from firmware_sim.noise import child_rngs
from firmware_sim.patient import Patient, PatientParams
from firmware_sim.plant import Plant, PlantParams, PlantState, true_parameters
from firmware_sim.sensors import Sensors

STATUS_PERIOD_S = 0.010
HEARTBEAT_PERIOD_S = 0.100
OVERVELOCITY_FACTOR = 2.0
_NO_FAULTS = ActiveFaults(())


class _Stoppable(TypingProtocol):
    """What :meth:`Firmware.run_realtime` polls: a ``threading.Event`` or the CLI's signal flag."""

    def is_set(self) -> bool: ...


class SimLinkEnd(TypingProtocol):
    """The firmware's end of a sim channel that is not a bus
    (:class:`~anklebot_hil.device.shm_sim_link.ShmSimLink`)."""

    def write_truth(self, theta: float, dtheta: float, tau_int: float, tau_a: float) -> None: ...

    def read_display(self) -> tuple[float, int, int] | None: ...


class Truth(NamedTuple):
    """Ground truth at the end of the last tick (in-process evaluation; also sent as SIM_TRUTH_A/B)."""

    t: float
    seq: int
    theta: float
    dtheta: float
    ddtheta: float
    tau_int: float
    tau_a: float
    tau_motor: float
    tau_friction: float
    mode: int
    stuck: bool


def plant_rng(seed: int | None) -> np.random.Generator:
    """The stream an emulator seeded ``seed`` draws its true plant from (the first of its three child
    streams: plant, patient, sensors). ``Firmware(plant_seed=S)`` and reports that rebuild the plant of
    ``identify --seed S`` use this one rule."""
    return child_rngs(seed, 3)[0]


class Robot(NamedTuple):
    """The emulated robot and user without a bus: true parameters, plant, patient and sensor models."""

    params: PlantParams
    plant: Plant
    patient: Patient
    sensors: Sensors


def build_robot(
    prof: Profile,
    user_id: int | str,
    seed: int | None,
    dt: float,
    *,
    mode: Mode = Mode.PASSIVE,
    identification_error: float | None = None,
    theta0: float = 0.0,
    patient_params: PatientParams | None = None,
    friction: bool = True,
    gravity: bool = True,
    end_stops: bool = True,
    foot_attached: bool = True,
    plant_seed: int | None = None,
) -> Robot:
    """The robot every emulated device front end (:class:`Firmware`, the CANopen nodes of
    :mod:`firmware_sim.canopen_devices`) drives: ``seed`` splits into the plant, patient and sensor
    streams (:func:`plant_rng`); the arguments are :class:`Firmware`'s of the same names."""
    r_plant, r_patient, r_sensors = child_rngs(seed, 3)
    if plant_seed is not None:  # the same robot and users in every session (identify --seed S)
        r_plant = plant_rng(plant_seed)
    params: PlantParams = true_parameters(prof, user_id, r_plant, identification_error)
    if not foot_attached:  # unloaded robot (friction identification): no foot, no gravity, no patient
        params = dc_replace(
            params, foot_inertia=0.0, impedance={m: (0.0, 0.0) for m in Mode}, gravity_mgx=0.0
        )
    plant = Plant(
        params,
        prof.emulator.substeps,
        theta0=theta0,
        mode=mode,
        friction=friction,
        gravity=gravity,
        end_stops=end_stops,
    )
    pp = patient_params if patient_params is not None else PatientParams.from_profile(prof)
    if not foot_attached:
        pp = dc_replace(pp, effort_noise_nm=0.0)
    patient = Patient(pp, params, dt, r_patient, mode=mode)
    sensors = Sensors(prof, r_sensors)
    return Robot(params, plant, patient, sensors)


def physics_step(
    plant: Plant, patient: Patient, sensors: Sensors, tau_cmd: float, theta_ref: float, mode: int
) -> PlantState:
    """One period: the patient's torque from what it sees, then the plant with the torque the drive applies
    for the command ``tau_cmd`` (torque-gain error)."""
    s = plant.state
    tau_a = patient.update(s.theta, s.dtheta, theta_ref, mode)
    plant.foot_damping = patient.damping
    plant.foot_stiffness = patient.stiffness
    return plant.step(sensors.applied_torque(tau_cmd), tau_a, patient.dt)


class Firmware:
    """Emulated ankle-robot firmware node (see the module docstring for the behaviour).

    ``Firmware(profile, user_id, bus, sim_bus=None, seed=0, rate_hz=DEFAULT_RATE_HZ, faults=None)``;
    ``tick()`` once per period (lockstep) or ``run_realtime(stop_event)``. ``truth`` gives the plant's
    ground truth. ``seed`` draws the true plant (the seeded identification error), the patient's effort
    and the sensor noise; ``plant_seed``, when given, draws the true plant instead, so that sessions with
    different ``seed`` share one robot and user (a study on the robot ``identify --seed S`` measured).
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
        mode: Mode = Mode.PASSIVE,
        identification_error: float | None = None,
        theta0: float = 0.0,
        patient_params: PatientParams | None = None,
        protocol: Protocol | None = None,
        friction: bool = True,
        gravity: bool = True,
        end_stops: bool = True,
        foot_attached: bool = True,
        plant_seed: int | None = None,
        sim_link: SimLinkEnd | None = None,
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
        if faults is None:
            faults = FaultPlan((), seed=seed)
        elif not isinstance(faults, FaultPlan):
            faults = FaultPlan(faults, seed=seed)
        self.faults = faults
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
        s = self.plant.state
        return Truth(
            self.t,
            (self.tick_count - 1) & 0xFF,
            s.theta,
            s.dtheta,
            s.ddtheta,
            s.tau_int,
            s.tau_a,
            s.tau_motor,
            s.tau_friction,
            int(self.patient.mode),
            s.stuck,
        )

    def truth_sample(self) -> tuple[float, float, float, float]:
        """``(theta, dtheta, tau_int, tau_a)`` of :attr:`truth` without building it (the daemon's
        in-process :class:`~anklebot_hil.loop.ports.SimLink`, every cycle)."""
        s = self.plant.state
        return s.theta, s.dtheta, s.tau_int, s.tau_a

    def stats(self) -> dict[str, object]:
        """Counters (rx/malformed/fault/watchdog/tx errors), state and the true parameter factors."""
        return {
            "ticks": self.total_ticks,
            "t_s": self.t,
            "state": self.state.name,
            "fault_word": int(self.fault_word),
            "counters": dict(self.counters),
            "faults": self.faults.specs(),
            "true_parameter_factors": dict(self.params.factors),
            "torque_gain": self.sensors.torque_gain,
        }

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
            if af.drop_rx:
                p = af.drop_rx.get(name)
                if p is not None and (p >= 1.0 or self.faults.uniform() < p):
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
            if bus is None:
                continue
            n = 0
            while True:
                try:
                    m = bus.recv(timeout=0.0)
                except (can.CanError, OSError, ValueError):
                    break
                if m is None:
                    break
                n += 1
            if n:
                self._count("rx_lost_in_reboot", n)

    def _on_faults_changed(self, af: ActiveFaults) -> None:
        old = set(self._active.faults)
        self._active = af
        for f in af.faults:
            if f in old:
                continue
            self._count(f"fault_{f.kind}")
            if f.kind == "reboot" and f not in self._handled_reboots:
                self._handled_reboots.add(f)
                self._reboot_until = self.total_ticks + max(1, round(f.duration_s * self.rate_hz))
                self.enabled = False
                self.tau_cmd = 0.0
            elif f.kind == "freeze":
                self._frozen[f] = self._sensor_value(f.target)
        self._estop_pressed = af.estop
        for f in list(self._frozen):
            if f not in af.faults:
                del self._frozen[f]

    def _sensor_value(self, target: str) -> float:
        """Last value (rad, A, N) put on the wire for a sensor (what a freeze holds)."""
        return self._last_values[target]

    # ------------------------------------------------------------------------------------------- tx
    def _apply_sensor_fault(self, target: str, value: float, af: ActiveFaults) -> float | None:
        """Faulted physical value (rad, A, N); None = send a raw out-of-DBC-range value."""
        f = af.sensor.get(target)
        if f is None:
            return value
        kind = f.kind
        if kind == "freeze":
            return self._frozen.get(f, value)
        if kind == "stuck":
            return f.params["value"]
        if kind == "noise":
            return value + f.params["sigma"] * self.faults.gauss.next()
        return None  # range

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
            theta_f = self._apply_sensor_fault("encoder", theta, af)
            current_f = self._apply_sensor_fault("current", current, af)
            force_f = self._apply_sensor_fault("load_cell", force, af)
            motor_f = self._apply_sensor_fault("motor_encoder", theta, af)
            mc = sens.motor_counts(theta if motor_f is None else motor_f)
            enc = (
                b"\xff\x7f" + bytes((seq,))
                if theta_f is None
                else pk["ENCODER"](sens.encoder_counts(theta_f), seq)
            )
            cur = (
                b"\xff\x7f" + bytes((en | fault_bit << 1 | estop << 2 | wd << 3, seq, mc & 0xFF, mc >> 8))
                if current_f is None
                else pk["MOTOR_CURRENT"](_clip(current_f, 20.0), en, fault_bit, estop, wd, seq, mc)
            )
            lc = (
                b"\xff\x7f" + bytes((1, seq))
                if force_f is None
                else pk["LOAD_CELL"](
                    _clip(force_f, 100.0), 1 if sat or abs(force_f) >= sens.range_n else 0, seq
                )
            )
        else:
            enc = pk["ENCODER"](sens.encoder_counts(theta), seq)
            cur = pk["MOTOR_CURRENT"](
                _clip(current, 20.0), en, fault_bit, estop, wd, seq, sens.motor_counts(theta)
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
            send(
                "SIM_TRUTH_A", pk["SIM_TRUTH_A"](_clip(theta, 100.0), _clip(st.dtheta, 100.0), seq), af, True
            )
            send(
                "SIM_TRUTH_B",
                pk["SIM_TRUTH_B"](_clip(st.tau_int, 100.0), _clip(st.tau_a, 100.0), seq),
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
            p = af.drop_tx.get(name)
            if p is not None and (p >= 1.0 or self.faults.uniform() < p):
                self._count(f"fault_drop_tx_{name}")
                return
            dlc = af.dlc_tx.get(name)
            if dlc is not None:
                n = len(data) - 1 if dlc < 0 else dlc
                data = (data + bytes(8))[: max(0, min(8, n))]
            msg = to_message(self._ids[name], data)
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
        if bus is None:
            return
        try:
            bus.send(msg, timeout=0.0)
        except (can.CanError, OSError, ValueError):
            self._count("tx_error")

    # ------------------------------------------------------------------------------------ realtime
    def run_realtime(
        self,
        stop_event: _Stoppable,
        spin_s: float = 0.0,
        max_catchup_ticks: int = 20,
        wait_command: Callable[[float], bool] | None = None,
        pace_timeout_s: float = 1.0,
        pace_idle_s: float = 0.0,
    ) -> dict[str, float]:
        """Tick at ``rate_hz`` on absolute deadlines (sleep, then spin the last ``spin_s``) until
        ``stop_event`` is set. Late ticks are caught up back-to-back (emulator time stays ``k Ts``);
        beyond ``max_catchup_ticks`` behind, the schedule is re-based and the missed periods counted.
        The default ``spin_s=0`` (sleep only, ~0.1 ms jitter) suits a thread sharing the GIL with the daemon;
        a separate process (``python -m firmware_sim``) spins 0.2 ms. Returns timing statistics.

        ``wait_command`` (paced mode, ``--paced``): once the daemon has sent a MOTOR_CMD, each tick
        also waits (up to ``pace_timeout_s``) for the next one, and the schedule is re-anchored instead
        of caught up: emulator time never runs ahead of the wall clock and stretches when the daemon
        is slow, so a slow host changes how long a run takes, not its physics. Real firmware does not
        wait for its host; the watchdog still trips (in ticks) when the commands stop. Until the first
        command, a paced node ticks at most once per ``pace_idle_s`` of wall time (0: at its rate): the
        daemon's handshake needs one frame of each kind, and a daemon that decodes more slowly than the
        full-rate stream arrives (CI's emulated guest on a loaded host) drains in its first cycle until
        it catches up, if ever (seen: 50 s, then the command watchdog; docs/emulator.md)."""
        dt = self.dt
        perf = time.perf_counter
        t0 = perf()
        n = 0
        late_max = 0.0
        late_max_at = 0.0  # emulator time of that tick (s): when in a session the worst stall came
        overruns = 0
        rebased = 0
        paced = 0
        pace_timeouts = 0
        idle = 0  # paced ticks before the first command, slowed to pace_idle_s
        while not stop_event.is_set():
            if wait_command is not None and self.cmd_tick >= 0:
                if not wait_command(pace_timeout_s):
                    pace_timeouts += 1
                now = perf()
                if now > t0 + n * dt:  # the command came after this tick's deadline: re-anchor
                    t0 = now - n * dt
                    paced += 1
            elif wait_command is not None and pace_idle_s > 0.0 and n > 0:  # paced, not commanded yet
                time.sleep(pace_idle_s)
                t0 = perf() - n * dt  # re-anchored: no catch-up burst
                idle += 1
            deadline = t0 + n * dt
            now = perf()
            rem = deadline - now
            if rem > spin_s:
                time.sleep(rem - spin_s)
            while perf() < deadline:
                pass
            late = perf() - deadline
            if late > late_max:
                late_max = late
                late_max_at = n * dt
            if late > dt:
                overruns += 1
                if late > max_catchup_ticks * dt:
                    skip = int(late / dt)
                    t0 += skip * dt
                    rebased += skip
            self.tick()
            n += 1
        self._count("rt_overruns", overruns)
        self._count("rt_rebased_ticks", rebased)
        out = {
            "ticks": float(n),
            "late_max_s": late_max,
            "late_max_at_s": late_max_at,
            "overruns": float(overruns),
        }
        out["rebased"] = float(rebased)
        if wait_command is not None:
            out["paced_ticks"] = float(paced)
            out["pace_timeouts"] = float(pace_timeouts)
            out["idle_ticks"] = float(idle)
        return out


def _clip(x: float, lim: float) -> float:
    return lim if x > lim else (-lim if x < -lim else x)
