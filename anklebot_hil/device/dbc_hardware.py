"""The ``dbc`` hardware: our firmware's own frames (``anklebot.dbc``) behind
:class:`~anklebot_hil.device.hardware.Hardware`.

Reads ENCODER, MOTOR_CURRENT (with the motor-side encoder count, unwrapped here), LOAD_CELL,
FW_STATUS and FW_HEARTBEAT from the control bus (and the emulator's SIM_TRUTH_A/B from the sim bus,
if there is one) into the :class:`~anklebot_hil.device.hardware.Sensors`; writes MOTOR_CMD every
cycle, DAEMON_HEARTBEAT at 10 Hz and SIM_DISPLAY (docs/protocol.md). Unit conversion with
:mod:`anklebot_hil.device.units`, sequence numbers and freshness with :mod:`anklebot_hil.device.frames`.
Per cycle: no allocation besides the decoded signal dicts, no I/O besides the buses, never raises.
"""

from __future__ import annotations

import errno
import time
from collections.abc import Callable

import can

from anklebot_hil.device.frames import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED, UPTIME_WRAP_S
from anklebot_hil.device.hardware import HardwareSetup, Lifecycle, Sensors, receiver, register
from anklebot_hil.device.protocol import EncodeFailed, FaultBit, MalformedFrame, MessagePool, Protocol
from anklebot_hil.device.units import Units


class DbcHardware:
    """The anklebot firmware (or its emulator) on ``bus``, the emulator's sim channel on ``sim_bus``."""

    def __init__(self, setup: HardwareSetup) -> None:
        opts = setup.options or {}
        self.name = "dbc"
        if setup.bus is None:
            raise ValueError("the dbc hardware needs a CAN bus")
        self.bus: can.BusABC = setup.bus
        self.sim_bus = setup.sim_bus
        self._recv = receiver(self.bus)  # non-blocking receive, chosen once (hardware.receiver)
        self._sim_recv = receiver(self.sim_bus) if self.sim_bus is not None else None
        self.can_log = setup.can_log  # raw frames for the MCAP log (O(1) per frame, never blocks)
        proto: Protocol = opts.get("protocol") or Protocol()
        self.proto = proto
        self.units = Units.of(setup.profile)  # counts -> rad, A -> N m, N -> N m (the emulator: the inverse)
        self.sensors = Sensors()
        self.counters = self.sensors.counters
        self.lifecycle = Lifecycle(on_reset=self._request_fw_reset)
        self.reset_pending = False  # MOTOR_CMD.reset_faults goes out once, for the firmware's latches
        self._writes = 0  # cycles written so far (DAEMON_HEARTBEAT.counter)
        self._hb_every = max(1, int(round(setup.rate_hz / 10.0)))
        self._hb_counter = 0
        self._id_cmd, self._pack_cmd = proto.id.MOTOR_CMD, proto.packer("MOTOR_CMD")
        self._id_hb, self._pack_hb = proto.id.DAEMON_HEARTBEAT, proto.packer("DAEMON_HEARTBEAT")
        self._id_disp, self._pack_disp = proto.id.SIM_DISPLAY, proto.packer("SIM_DISPLAY")
        self._tx_pool = MessagePool(  # 4 reused can.Message per sent frame type
            {fid: proto.lengths[proto.names[fid]] for fid in (self._id_cmd, self._id_hb, self._id_disp)}
        )
        self._decoders: dict[int, Callable[[dict], None]] = {
            proto.id.ENCODER: self._on_encoder,
            proto.id.MOTOR_CURRENT: self._on_current,
            proto.id.LOAD_CELL: self._on_load_cell,
            proto.id.FW_STATUS: self._on_status,
            proto.id.FW_HEARTBEAT: self._on_fw_heartbeat,
        }
        self._sim_decoders: dict[int, Callable[[dict], None]] = {
            proto.id.SIM_TRUTH_A: self._on_truth_a,
            proto.id.SIM_TRUTH_B: self._on_truth_b,
        }
        self._fw_uptime = -1
        self._motor_raw = -1  # last MOTOR_CURRENT.motor_counts (-1: none yet)
        self._motor_acc = 0  # unwrapped motor count since the first frame

    # ----------------------------------------------------------------- Hardware
    def read(self, t: float) -> Sensors:
        """Drain both buses; then every sensor's freshness for this cycle and the torques."""
        s = self.sensors
        s.freshness.begin_cycle()
        self._drain(self._recv, self._decoders, t)
        if self._sim_recv is not None:
            self._drain(self._sim_recv, self._sim_decoders, t)
        s.status_age += 1
        s.freshness.end_drain()
        u = self.units
        s.tau_motor_nm = u.tau_of_current(s.current_a)
        s.tau_lc_nm = u.tau_of_force(s.force_n)
        return s

    def write(self, t: float, tau_cmd: float, enable: bool, theta_ref: float, mode: int) -> None:
        """MOTOR_CMD every cycle, DAEMON_HEARTBEAT at 10 Hz, SIM_DISPLAY on the sim bus."""
        s = self.sensors
        seq = s.cmd_seq = (s.cmd_seq + 1) & 0xFF
        reset = self.reset_pending
        self.reset_pending = False
        self._send(self.bus, self._id_cmd, self._pack_cmd, (tau_cmd, int(enable), int(reset), seq), t)
        self._hb_counter += 1
        if self._hb_counter >= self._hb_every:
            self._hb_counter = 0
            state = 2 if enable else 1
            self._send(self.bus, self._id_hb, self._pack_hb, (self._writes & 0xFF, state), t)
        if self.sim_bus is not None:
            self._send(self.sim_bus, self._id_disp, self._pack_disp, (theta_ref, mode, seq), t)
        self._writes += 1

    def configure(self, timeout_s: float, poll_s: float, stop: Callable[[], bool] | None) -> bool:
        """The handshake: drain the buses until every sensor frame type has arrived.

        Freshness ages restart from zero afterwards, so a slow firmware boot is not a missing frame.
        """
        deadline = time.monotonic() + timeout_s
        s = self.sensors
        while time.monotonic() < deadline and not (stop is not None and stop()):
            self._drain(self._recv, self._decoders, 0.0)
            if self._sim_recv is not None:
                self._drain(self._sim_recv, self._sim_decoders, 0.0)
            if s.freshness.all_seen():
                s.freshness.restart_ages()
                s.status_age = 0
                self.lifecycle.configured()
                return True
            time.sleep(poll_s)
        return False

    def _request_fw_reset(self) -> None:
        self.reset_pending = True

    # ----------------------------------------------------------------- frame handlers
    def _on_encoder(self, sig: dict) -> None:
        s = self.sensors
        if s.freshness.accept("encoder", sig["seq"]):
            s.theta = self.units.theta(sig["angle_counts"])

    def _on_current(self, sig: dict) -> None:
        s = self.sensors
        if s.freshness.accept("current", sig["seq"]):
            s.current_a = sig["current_a"]
            s.drive_enabled = bool(sig["enabled"])
            s.estop = bool(sig["estop"])
            s.watchdog = bool(sig["watchdog_tripped"])
            # the 16-bit count unwrapped by difference: the profile keeps the joint's whole range within
            # half a wrap (profile.MotorEncoder), so no loss of frames makes the step ambiguous
            raw = sig["motor_counts"]
            if self._motor_raw >= 0:
                self._motor_acc += ((raw - self._motor_raw + 0x8000) & 0xFFFF) - 0x8000
            else:
                self._motor_acc = raw
            self._motor_raw = raw
            s.motor_angle_rad = self.units.motor_angle(self._motor_acc)

    def _on_load_cell(self, sig: dict) -> None:
        s = self.sensors
        if s.freshness.accept("load_cell", sig["seq"]):
            s.force_n = sig["force_n"]
            s.force_saturated = bool(sig["saturated"])

    def _on_status(self, sig: dict) -> None:
        s = self.sensors
        s.status_age = -1  # becomes 0 at the end of this cycle's drain
        word = int(sig["fault_word"])
        # a reboot: uptime went backwards, or the firmware's REBOOT fault bit newly set (uptime_s has a 1 s
        # resolution, so a reboot within the first second of uptime does not show in it)
        new_reboot_bit = word & ~s.fault_word & FaultBit.REBOOT
        s.fault_word = word
        s.state = int(sig["state"])
        up = int(sig["uptime_s"])
        wrapped = self._fw_uptime >= UPTIME_WRAP_S - 600 and up < 600  # u16 seconds wrap after ~18 h
        if (0 <= up < self._fw_uptime and not wrapped) or new_reboot_bit:
            s.reboots += 1
        self._fw_uptime = up

    def _on_fw_heartbeat(self, sig: dict) -> None:
        self.sensors.state = int(sig["state"])

    def _on_truth_a(self, sig: dict) -> None:
        tr = self.sensors.truth
        tr[0] = sig["theta_rad"]
        tr[1] = sig["dtheta_rad_s"]

    def _on_truth_b(self, sig: dict) -> None:
        tr = self.sensors.truth
        tr[2] = sig["tau_int_nm"]
        tr[3] = sig["tau_a_nm"]

    # ----------------------------------------------------------------- bus I/O
    def _drain(
        self, recv: Callable[[], can.Message | None], handlers: dict[int, Callable[[dict], None]], t: float
    ) -> None:
        proto = self.proto
        s = self.sensors
        counters = self.counters
        log = self.can_log
        while True:
            msg = recv()
            if msg is None:
                return
            counters.received += 1
            if log is not None:
                log.log_rx(t, msg.arbitration_id, msg.data)
            if msg.is_error_frame:
                s.error_frames += 1
                if msg.arbitration_id & CAN_ERR_BUSOFF:
                    s.bus_off = True
                elif msg.arbitration_id & CAN_ERR_RESTARTED:
                    s.bus_off = False
                continue
            handler = handlers.get(msg.arbitration_id)
            if handler is None:
                counters.unknown += 1
                counters.malformed += 1
                s.malformed += 1
                continue
            try:  # the Message (not id + data): extended/remote frames aliasing a protocol ID are malformed
                _, signals = proto.decode(msg)
            except MalformedFrame:
                counters.malformed += 1
                s.malformed += 1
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
            s = self.sensors
            if getattr(exc, "error_code", None) == errno.ENOBUFS:
                s.tx_queue_full += 1
            # a full queue loses the frame too: it counts toward the CAN_TX_LOST streak
            s.send_failures += 1
            return False
        self.counters.sent += 1
        if self.can_log is not None:
            self.can_log.log_tx(t, frame_id, data)
        return True


register("dbc", DbcHardware)
