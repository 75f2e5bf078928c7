"""The daemon's CANopen hardware against a drive written in this test on ``canopen.LocalNode``
(python-canopen's own SDO server, NMT slave, heartbeat producer and PDO maps) from the shipped EDS, not
our emulator: the minimum CiA 402 behaviour is this file's object-dictionary callbacks. Wall clock on
python-can ``virtual`` (the package's notifier thread answers); each cycle waits, generously, for the
nodes to have answered its SYNC, so nothing is timed tightly."""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path

import canopen
import pytest

from anklebot_hil.device.canopen_hardware import CanopenHardware, ds402_state
from anklebot_hil.device.profile import load_profile
from anklebot_hil.loop.daemon import Daemon

CANOPEN = Path("device_profiles/anklebot_canopen.toml")
EDS = Path("device_profiles")
SW_ON_DISABLED, SW_READY, SW_SWITCHED_ON, SW_OP_ENABLED, SW_QUICK_STOP = 0x40, 0x21, 0x23, 0x27, 0x07


class SyncedNode:
    """A LocalNode that answers NMT reset with its boot-up (then PRE-OPERATIONAL: the package's heartbeat
    starts) and sends TPDO1 from its object dictionary on every SYNC."""

    def __init__(self, net: canopen.Network, node_id: int, eds: Path) -> None:
        self.node = canopen.LocalNode(node_id, str(eds))
        net.add_node(self.node)
        self.node.tpdo.read(from_od=True)
        self.node.rpdo.read(from_od=True)
        self.syncs = 0
        self.lock = threading.Lock()
        net.subscribe(0x000, self._on_nmt)
        net.subscribe(0x080, self._on_sync)

    def value(self, index: int, sub: int = 0) -> int:
        obj = self.node.object_dictionary[index]
        var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[sub]
        return var.decode_raw(self.node.get_data(index, sub))

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if data[0] in (0x81, 0x82) and data[1] in (0, self.node.id):
            self.node.nmt.send_command(0x82)  # INITIALISING: the boot-up message
            self.node.nmt.send_command(0x80)  # PRE-OPERATIONAL: heartbeat from 0x1017

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.node.nmt.state == "OPERATIONAL":
            tpdo = self.node.tpdo[1]
            for var in tpdo.map:
                var.set_data(self.node.get_data(var.index, var.subindex))
            tpdo.transmit()
        with self.lock:
            self.syncs += 1


class Drive402(SyncedNode):
    """CiA 402 minimum: 0x6040 written (by RPDO1 here) moves 0x6041 through the state machine; 0x6077
    torque actual reads 0x6071 while OPERATION ENABLED, else 0; 0x6064 a slow ramp (a joint moving)."""

    def __init__(self, net: canopen.Network, eds: Path) -> None:
        super().__init__(net, 1, eds)
        self.sw = SW_ON_DISABLED
        self.enabled_torques: list[int] = []
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self.node.rpdo[1].add_callback(self._on_rpdo)

    def _on_rpdo(self, pdo: canopen.pdo.PdoMap) -> None:
        for var in pdo.map:  # into the object dictionary: the write callback does the rest
            self.node.set_data(var.index, var.subindex, var.get_data())

    def _on_write(self, index: int, subindex: int, od: object, data: bytes) -> None:
        if index == 0x6040:
            cw = int.from_bytes(data, "little")
            sw = self.sw
            if cw & 0x82 == 0x00:
                sw = SW_ON_DISABLED  # disable voltage
            elif cw & 0x86 == 0x02:
                sw = SW_QUICK_STOP if sw == SW_OP_ENABLED else SW_ON_DISABLED
            elif cw & 0x87 == 0x06 and sw in (SW_ON_DISABLED, SW_SWITCHED_ON, SW_OP_ENABLED):
                sw = SW_READY  # shutdown
            elif cw & 0x8F == 0x07 and sw in (SW_READY, SW_OP_ENABLED):
                sw = SW_SWITCHED_ON
            elif cw & 0x8F == 0x0F and sw == SW_SWITCHED_ON:
                sw = SW_OP_ENABLED
            self.sw = sw
        elif index == 0x6071 and self.sw == SW_OP_ENABLED:
            self.enabled_torques.append(int.from_bytes(data, "little", signed=True))

    def _on_read(self, index: int, subindex: int, od: object) -> int | None:
        if index == 0x6041:
            return self.sw
        if index == 0x6077:
            return self.value(0x6071) if self.sw == SW_OP_ENABLED else 0
        if index == 0x6064:
            return self.syncs * 3  # increments
        return None


def test_daemon_brings_up_a_localnode_drive_to_operation_enabled_and_its_torque_arrives_in_0x6071(
    tmp_path: Path,
) -> None:
    # heartbeats come on the wall clock, cycles in simulated time: a consumer time no cycle count reaches
    text = CANOPEN.read_text().replace("heartbeat_consumer_ms = 150", "heartbeat_consumer_ms = 60000")
    for name in ("anklebot_drive.eds", "anklebot_force.eds"):
        (tmp_path / name).write_bytes((EDS / name).read_bytes())
    (tmp_path / "co.toml").write_text(text)
    prof = load_profile(tmp_path / "co.toml")
    ch = f"ln-{uuid.uuid4().hex[:8]}"
    net = canopen.Network()
    net.connect(interface="virtual", channel=ch)
    d_bus = None
    try:
        drive = Drive402(net, tmp_path / "anklebot_drive.eds")
        force = SyncedNode(net, 2, tmp_path / "anklebot_force.eds")
        # the AI process value (0x6130 sub 1, mN) wanders as a live sensor does (a constant one is frozen)
        force.node.add_read_callback(
            lambda index, subindex, od: (
                (force.syncs * 37) % 200 - 100 if (index, subindex) == (0x6130, 1) else None
            )
        )
        import can

        d_bus = can.Bus(interface="virtual", channel=ch)
        daemon = Daemon(prof, d_bus, rate_hz=2000.0, duration_s=5.0)
        hw = daemon.hw
        assert isinstance(hw, CanopenHardware)
        assert daemon.wait_for_firmware(timeout_s=30.0, poll_s=0.001)
        assert drive.node.nmt.state == force.node.nmt.state == "OPERATIONAL"
        assert drive.value(0x6060) == 10  # cyclic synchronous torque, written by SDO
        assert drive.value(0x1017) == force.value(0x1017) == 100  # producer heartbeat, by SDO
        assert force.value(0x6125, 1) == 0x6F72657A  # "zero": the tare
        enabled_at = None
        for k in range(120):
            daemon.cycle(k * daemon.ts)
            deadline = time.monotonic() + 10.0  # the nodes answer this SYNC (generous)
            while min(drive.syncs, force.syncs) < hw.syncs and time.monotonic() < deadline:
                time.sleep(0.0002)
            if enabled_at is None and ds402_state(hw.drive_sw) == "OPERATION_ENABLED":
                enabled_at = k
        sup = daemon.supervisor
        assert not sup.latched, sup.flag_names(sup.latched)
        assert enabled_at is not None and enabled_at < 10  # shutdown, switch on, enable operation
        assert drive.sw == SW_OP_ENABLED
        # the daemon's torque, in per mille of rated torque, is what the drive stored in 0x6071
        assert hw.torque_pm != 0 and drive.value(0x6071) == hw.torque_pm
        assert abs(hw.torque_pm * prof.can.canopen.drive.joint_nm_per_mille - daemon.tau_cmd) <= 0.0025
        assert len(drive.enabled_torques) > 100 and any(drive.enabled_torques)
        assert hw.sensors.tau_motor_nm != 0.0  # 0x6077 came back in the drive's TPDO1
    finally:
        if d_bus is not None:
            d_bus.shutdown()
        net.disconnect()


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
