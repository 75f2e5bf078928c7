"""The emulated robot as CANopen nodes on one python-can bus: the bus side (dispatch of SYNC, NMT, RPDO
and SDO frames), the tick (package docstring, steps 1-5), fault injection and the run loops."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import can
import canopen

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.canopen_profile import CanopenSettings, eds_file, load_canopen_profile
from anklebot_hil.device.profile import Profile
from anklebot_hil.device.protocol import MessagePool, Protocol, to_message
from firmware_sim import robot
from firmware_sim.bus_io import send
from firmware_sim.canopen_devices.drive import DRIVE_FAULT_CODES, Cia402Drive
from firmware_sim.canopen_devices.force_sensor import ForceSensor
from firmware_sim.canopen_devices.node import (
    NMT_RESET_NODE,
    NMT_STOPPED,
    NO_FAULTS,
    SYNC_ID,
    Node,
    Pdo,
)
from firmware_sim.faults import ActiveFaults, Fault, FaultPlan, check_protocol
from firmware_sim.patient import PatientParams
from firmware_sim.robot import SimLinkEnd, Stoppable, Truth, clip


class CanopenEmulator:
    """The emulated robot as CANopen nodes on one python-can bus (see the module docstring).

    ``CanopenEmulator(profile, settings, user_id, bus, sim_bus=None, seed=0, rate_hz=None, faults=None)``
    with the :mod:`~anklebot_hil.device.canopen_profile` settings; the keyword arguments are
    :class:`~firmware_sim.firmware.Firmware`'s. ``start()`` sends the boot-ups; then ``poll()`` (lockstep)
    or ``run(stop)``.
    """

    def __init__(
        self,
        profile: Profile,
        settings: CanopenSettings,
        user_id: int | str,
        bus: can.BusABC,
        sim_bus: can.BusABC | None = None,
        seed: int | None = 0,
        rate_hz: float | None = None,
        faults: FaultPlan | Iterable[Fault] | None = None,
        *,
        profile_path: Path | str | None = None,
        mode: Mode = Mode.PASSIVE,
        identification_error: float | None = None,
        theta0: float = 0.0,
        patient_params: PatientParams | None = None,
        plant_seed: int | None = None,
        foot_attached: bool = True,
        sim_link: SimLinkEnd | None = None,
    ) -> None:
        rate = settings.default_rate_hz if rate_hz is None else float(rate_hz)
        if not (rate > 0 and math.isfinite(rate)):
            raise ValueError("rate_hz must be a positive finite number")
        if sim_bus is not None and sim_link is not None:
            raise ValueError("CanopenEmulator: a sim channel is sim_bus or sim_link, not both")
        self.profile = profile
        self.settings = settings
        self.rate_hz = rate
        self.dt = 1.0 / rate
        self.bus = bus
        self.sim_bus = sim_bus
        self.sim_link = sim_link
        plan = faults if isinstance(faults, FaultPlan) else FaultPlan(faults or (), seed=seed)
        check_protocol(plan.faults, "canopen")
        self.faults = plan
        self.params, self.plant, self.patient, self.sensors = robot.build_robot(
            profile, user_id, seed, self.dt, mode=mode, identification_error=identification_error,
            theta0=theta0, patient_params=patient_params, plant_seed=plant_seed, foot_attached=foot_attached,
        )  # fmt: skip
        self.theta_ref = 0.0
        self.instructed_mode = int(mode)
        self.total_ticks = 0
        self.sync_count = 0
        self.counters: dict[str, int] = {}
        self.started = False
        self._deferred: list[Callable[[], None]] = []
        self._routes: dict[int, tuple[Node, Pdo]] = {}
        self._pool = MessagePool({})
        # a Network that is never connect()ed: no notifier thread, the tick dispatches (send_message works)
        self.network = canopen.Network(bus)
        self.drive = Cia402Drive(self, settings.drive, eds_file(settings.drive, profile_path))
        self.force = ForceSensor(self, settings.force_sensor, eds_file(settings.force_sensor, profile_path))
        self.nodes: tuple[Node, ...] = (self.drive, self.force)
        self._sdo: dict[int, Node] = {0x600 + n.id: n for n in self.nodes}
        self._active: ActiveFaults = NO_FAULTS
        self._handled: set[Fault] = set()
        self.proto = Protocol() if sim_bus is not None else None
        if self.proto is not None:
            self._pk_a = self.proto.packer("SIM_TRUTH_A")
            self._pk_b = self.proto.packer("SIM_TRUTH_B")
            self._id_a, self._id_b = self.proto.ids["SIM_TRUTH_A"], self.proto.ids["SIM_TRUTH_B"]

    # ------------------------------------------------------------------------------------ API
    @property
    def t(self) -> float:
        return self.total_ticks * self.dt

    def start(self) -> None:
        """Power on: both nodes send their boot-up and enter PRE-OPERATIONAL."""
        self.started = True
        for n in self.nodes:
            n.boot()

    def display(self, theta_ref: float, mode: int) -> None:
        """Set what the simulated patient sees (in-process alternative to SIM_DISPLAY)."""
        self.theta_ref = float(theta_ref)
        self.instructed_mode = int(mode)

    @property
    def truth(self) -> Truth:
        return robot.robot_truth(self.plant, self.patient, self.t, (self.total_ticks - 1) & 0xFF)

    def truth_sample(self) -> tuple[float, float, float, float]:
        return robot.truth_sample(self.plant)

    def stats(self) -> dict[str, object]:
        counters = {
            **self.counters,
            **{f"{n.name}_{k}": v for n in self.nodes for k, v in n.counters.items()},
        }
        return robot.robot_stats(
            self.total_ticks, self.faults, self.params, self.sensors, syncs=self.sync_count, t_s=self.t,
            drive_state=self.drive.state.name, nmt={n.name: n.nmt for n in self.nodes}, counters=counters,
        )  # fmt: skip

    def poll(self) -> int:
        """Lockstep: handle every frame waiting, in order, one tick per SYNC among them; returns the ticks."""
        if not self.started:
            self.start()
        n = 0
        recv = self.bus.recv
        while True:
            try:
                msg = recv(timeout=0.0)
            except (can.CanError, OSError, ValueError):
                self._count("rx_bus_error")
                return n
            if msg is None:
                return n
            if self.dispatch(msg):
                self.tick(True)
                n += 1

    def run(
        self, stop: Stoppable, sync_wait_s: float = 0.1, idle_hz: float | None = None
    ) -> dict[str, float]:
        """Tick on every SYNC as it arrives; after ``sync_wait_s`` without one, free-run at ``idle_hz``
        (default ``rate_hz``) until the next SYNC. Returns tick counts."""
        if not self.started:
            self.start()
        perf = time.perf_counter
        idle_dt = 1.0 / (idle_hz or self.rate_hz)
        next_free = perf() + sync_wait_s
        synced = free = 0
        recv = self.bus.recv
        while not stop.is_set():
            wait = next_free - perf()
            try:
                msg = recv(timeout=min(max(wait, 0.0), 0.05))
            except (can.CanError, OSError, ValueError):
                self._count("rx_bus_error")
                msg = None
                time.sleep(0.001)
            if msg is not None:
                if self.dispatch(msg):
                    self.tick(True)
                    synced += 1
                    next_free = perf() + sync_wait_s
                continue
            now = perf()
            if now >= next_free:
                self.tick(False)
                free += 1
                next_free = max(next_free + idle_dt, now)
        return {"sync_ticks": float(synced), "free_ticks": float(free)}

    def run_realtime(self, stop: Stoppable) -> dict[str, float]:
        """The realtime demo's emulator thread: :meth:`run`, ticking on the daemon's SYNC (the drive's
        watchdog is the SYNC/RPDO deadline), free-running at 200 Hz while no SYNC comes (start-up)."""
        return self.run(stop, sync_wait_s=0.05, idle_hz=200.0)

    # ------------------------------------------------------------------------------------ rx
    def routes_changed(self) -> None:
        self._routes = {p.cob_id: (n, p) for n in getattr(self, "nodes", ()) for p in n.rpdos}
        lengths = {p.cob_id: p.codec.size for n in getattr(self, "nodes", ()) for p in n.tpdos}
        self._pool = MessagePool(lengths)

    def after_write(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` once the SDO write in progress is stored (LocalNode stores after the callbacks)."""
        self._deferred.append(fn)

    def dispatch(self, msg: can.Message) -> bool:
        """Handle one frame; True for a SYNC (the caller ticks)."""
        if msg.is_error_frame or msg.is_remote_frame:
            self._count("rx_error_or_remote_frame")
            return False
        cid = msg.arbitration_id
        if cid == SYNC_ID:
            self._count("rx_sync")
            return True
        data = msg.data
        if cid == 0:
            if len(data) < 2:
                self._count("rx_nmt_malformed")
            else:
                for n in self.nodes:
                    if data[1] in (0, n.id):
                        n.on_nmt(data[0])
            return False
        route = self._routes.get(cid)
        if route is not None:
            af = self._active
            if af.faults and self.faults.hits(af.drop_rx.get("MOTOR_CMD")):
                self._count("fault_drop_rx_rpdo")
                return False
            route[0].on_rpdo(route[1], data)
            return False
        node = self._sdo.get(cid)
        if node is not None:
            if node.nmt == NMT_STOPPED:
                self._count("rx_sdo_in_stopped")
                return False
            try:
                self.network.notify(cid, data, msg.timestamp)
            except (can.CanError, OSError, ValueError):
                self._count("tx_error")
            for fn in self._deferred:
                fn()
            self._deferred.clear()
            for n in self.nodes:
                n.compile_pdos()
            return False
        self._count("rx_ignored")
        return False

    def _drain_sim(self) -> None:
        if self.sim_bus is not None and self.proto is not None:
            while True:
                try:
                    msg = self.sim_bus.recv(timeout=0.0)
                except (can.CanError, OSError, ValueError):
                    self._count("rx_sim_bus_error")
                    return
                if msg is None:
                    return
                try:
                    name, sig = self.proto.decode(msg)
                except Exception:  # MalformedFrame or worse: a malformed frame must never crash the node
                    self._count("rx_sim_malformed")
                    continue
                if name == "SIM_DISPLAY":
                    self._count("rx_sim_display")
                    self.theta_ref = float(sig["theta_ref_rad"])
                    self.instructed_mode = int(sig["mode"])
        elif self.sim_link is not None:
            shown = self.sim_link.read_display()
            if shown is not None:
                self.theta_ref, self.instructed_mode = shown[0], shown[1]

    # ------------------------------------------------------------------------------------ tick
    def tick(self, synced: bool = False) -> None:
        """One period (``synced``: started by a SYNC, so the TPDOs go out)."""
        if not self.started:
            self.start()
        k = self.total_ticks
        af = self.faults.at(k * self.dt + 1e-9) if self.faults else NO_FAULTS
        if af is not self._active:
            self._on_faults_changed(af)
        if synced:
            self.sync_count += 1
        self._drain_sim()
        drive, force = self.drive, self.force
        drive.before_physics(k, synced)
        force.before_physics(k, synced)
        st = robot.physics_step(
            self.plant, self.patient, self.sensors, drive.tau_cmd, self.theta_ref, self.instructed_mode
        )
        drive.sample(st)
        force.sample(st)
        if not (af.faults and af.silence):
            drive.send_tpdos(synced, k, af)
            force.send_tpdos(synced, k, af)
            drive.heartbeat(k)
            force.heartbeat(k)
        if self.proto is not None and self.sim_bus is not None:
            seq = k & 0xFF
            self._tx(
                self.sim_bus,
                to_message(self._id_a, self._pk_a(clip(st.theta, 100.0), clip(st.dtheta, 100.0), seq)),
            )
            self._tx(
                self.sim_bus,
                to_message(self._id_b, self._pk_b(clip(st.tau_int, 100.0), clip(st.tau_a, 100.0), seq)),
            )
        elif self.sim_link is not None:
            self.sim_link.write_truth(st.theta, st.dtheta, st.tau_int, st.tau_a)
        self.total_ticks = k + 1

    def _on_faults_changed(self, af: ActiveFaults) -> None:
        new = af.newly_active(self._active)
        self._active = af
        for f in new:
            self._count(f"fault_{f.kind}")
            node = self.force if f.target == "force" else self.drive
            if f.kind == "nmtreset" and f not in self._handled:
                self._handled.add(f)
                node.on_nmt(NMT_RESET_NODE)
            elif f.kind == "emcy" and f not in self._handled:
                self._handled.add(f)
                node.emcy(int(f.params["code"]))
        for n in self.nodes:
            n.hb_stopped = any(f.kind == "hbstop" and f.target == n.name for f in af.faults)
        causes = [DRIVE_FAULT_CODES[f.target] for f in af.faults if f.kind == "drivefault"]
        self.drive.cause = causes[0] if causes else None

    # ------------------------------------------------------------------------------------ tx
    def send_pdo(self, name: str, cob_id: int, data: bytes, af: ActiveFaults) -> None:
        if af.faults:
            if self.faults.hits(af.drop_tx.get(name)):
                self._count(f"fault_drop_tx_{name}")
                return
            data = af.truncated(name, data)
            for _ in range(1 + af.dup_tx.get(name, 0)):
                self._tx(self.bus, to_message(cob_id, data))
            return
        self._tx(self.bus, self._pool.message(cob_id, data))

    def send_raw(self, cob_id: int, data: bytes) -> None:
        if self._active.faults and self._active.silence:
            return
        self._tx(self.bus, to_message(cob_id, data))

    def _tx(self, bus: can.BusABC, msg: can.Message) -> None:
        send(bus, msg, self.counters)

    def _count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n


def make_emulator(
    profile_path: Path | str, user_id: int | str, bus: can.BusABC, **kw: Any
) -> CanopenEmulator:
    """:class:`CanopenEmulator` of a CANopen device profile file."""
    prof, settings = load_canopen_profile(profile_path)
    return CanopenEmulator(prof, settings, user_id, bus, profile_path=profile_path, **kw)
