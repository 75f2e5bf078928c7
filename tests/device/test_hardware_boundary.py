"""The hardware boundary (device/hardware.py): the cycle talks to a ``Hardware`` chosen by the profile's
``[can] protocol``; a new implementation is one module (here: this file) plus the profile entry."""

from __future__ import annotations

import ast
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from anklebot_hil.core.record import COL, RecordRing
from anklebot_hil.device import hardware
from anklebot_hil.device.frames import SENSORS
from anklebot_hil.device.hardware import HardwareSetup, HwState, Lifecycle, Sensors
from anklebot_hil.device.profile import ProfileError, load_profile, load_toml
from anklebot_hil.device.protocol import FRAMES, FwState
from anklebot_hil.device.resources import DEFAULT_PROFILE
from anklebot_hil.device.units import Units
from anklebot_hil.loop.daemon import Daemon

ROOT = Path(__file__).resolve().parents[2] / "anklebot_hil"


class LoopbackHardware:
    """An in-memory robot: the torque written is the motor torque read back one cycle later, and the
    joint follows it through a damper (theta' = tau / B); the load cell reads a small dither (a
    constant would be a frozen sensor). No bus, no frames."""

    B = 2.0  # N m s/rad

    def __init__(self, setup: HardwareSetup) -> None:
        self.name = "loopback"
        self.sensors = Sensors()
        self.resets = 0
        self.lifecycle = Lifecycle(on_reset=self._on_reset)
        self.ts = 1.0 / setup.rate_hz
        self.nm_per_a = setup.profile.actuator.joint_nm_per_a
        self.units = Units.of(setup.profile)
        self.tau = 0.0
        self.enabled = False
        self.estop = False  # the test presses the E-stop
        self.k = 0

    def _on_reset(self) -> None:
        self.resets += 1

    def read(self, t: float) -> Sensors:
        s = self.sensors
        s.freshness.begin_cycle()
        for name in SENSORS:
            s.freshness.accept(name, self.k & 0xFF)
        s.freshness.end_drain()
        s.theta += self.ts * self.tau / self.B
        s.tau_motor_nm = self.tau
        s.current_a = self.tau / self.nm_per_a
        s.force_n = 0.05 * (self.k % 5 - 2)
        s.tau_lc_nm = self.units.tau_of_force(s.force_n)
        s.drive_enabled = self.enabled
        s.estop = self.estop
        s.state = FwState.ENABLED if self.enabled else FwState.READY
        s.status_age = 0
        self.k += 1
        return s

    def write(self, t: float, tau_cmd: float, enable: bool, theta_ref: float, mode: int) -> None:
        self.tau = tau_cmd if enable else 0.0
        self.enabled = enable
        self.sensors.cmd_seq = (self.sensors.cmd_seq + 1) & 0xFF

    def configure(self, timeout_s: float, poll_s: float, stop: Callable[[], bool] | None) -> bool:
        self.lifecycle.configured()
        return True


def profile_file(tmp_path: Path, protocol: str) -> Path:
    """The package's profile with ``[can] protocol`` set."""
    data = load_toml(DEFAULT_PROFILE)
    data["can"]["protocol"] = protocol
    path = tmp_path / f"{protocol}.toml"
    path.write_text(tomli_w.dumps(data))
    return path


@pytest.fixture
def loopback_profile(tmp_path: Path):  # noqa: ANN201
    hardware.register("loopback", LoopbackHardware)
    yield load_profile(profile_file(tmp_path, "loopback"))
    hardware._REGISTRY.pop("loopback", None)


def test_a_registered_implementation_named_by_the_profile_runs_the_cycle(loopback_profile) -> None:
    """200 lockstep cycles of Experiment 1 on the loopback: the daemon built it from the profile, its
    command comes back as next cycle's tau_r, every sensor is fresh, nothing stops it."""
    ring = RecordRing(1 << 10)
    d = Daemon(loopback_profile, None, experiment=1, user=1, duration_s=10.0, ramp_s=0.0, ring=ring)
    try:
        assert isinstance(d.hw, LoopbackHardware)
        assert d.status()["hardware"] == {"protocol": "loopback", "state": "unconfigured"}
        assert d.wait_for_firmware(1.0)
        assert d.status()["hardware"]["state"] == "active"
        for k in range(200):
            d.cycle(k * d.ts)
        r = ring.buf[:200]
    finally:
        d.close()
    tau_cmd, tau_r = r[:, COL["tau_cmd_nm"]], r[:, COL["tau_r_nm"]]
    assert np.all(r[:, COL["motor_enabled"]] == 1.0)
    assert np.max(np.abs(tau_cmd)) > 0.05  # the controller tracked the reference through the loopback
    np.testing.assert_array_equal(tau_r[1:], tau_cmd[:-1])  # written at k, read back at k + 1
    assert tau_r[0] == 0.0
    np.testing.assert_array_equal(r[:, COL["seq_enc"]], np.arange(200) & 0xFF)
    np.testing.assert_array_equal(r[:, COL["seq_cmd"]], (np.arange(200) + 1) & 0xFF)
    assert r[:, COL["severity"]].max() < 3  # nothing stop-level (the first steps are rate-limited)
    assert np.all(np.isnan(r[:, COL["true_theta_rad"]]))  # no emulator: no ground truth


def test_commands_and_supervisor_drive_the_lifecycle(loopback_profile) -> None:
    """disable/enable_motor: INACTIVE/ACTIVE; the E-stop (a stop-level latch): FAULT, enable refused;
    reset_faults once released: the device's reset hook runs once and the hardware is ACTIVE again."""
    d = Daemon(loopback_profile, None, experiment=1, user=1, duration_s=10.0, ramp_s=0.0)
    hw = d.hw
    assert isinstance(hw, LoopbackHardware)
    k = 0

    def run(n: int) -> None:
        nonlocal k
        for _ in range(n):
            d.cycle(k * d.ts)
            k += 1

    try:
        assert hw.lifecycle.state == HwState.UNCONFIGURED
        d.disable_motor()  # remembered across configuration
        assert d.wait_for_firmware(1.0) and hw.lifecycle.state == HwState.INACTIVE
        run(5)
        assert not hw.enabled
        assert d.enable_motor()[0] and hw.lifecycle.state == HwState.ACTIVE
        run(5)
        assert hw.enabled
        hw.estop = True
        run(3)
        assert hw.lifecycle.state == HwState.FAULT and not hw.enabled and hw.tau == 0.0
        ok, why = d.enable_motor()
        assert not ok and "FW_ESTOP" in why
        hw.estop = False
        run(2)
        assert hw.resets == 0
        assert d.reset_faults()[0]
        assert hw.resets == 1 and hw.lifecycle.state == HwState.ACTIVE
        run(5)
        assert hw.enabled and hw.lifecycle.state == HwState.ACTIVE
    finally:
        d.close()


def test_an_unknown_protocol_is_a_one_line_error_naming_file_field_value_and_the_known_names(
    tmp_path: Path,
) -> None:
    path = profile_file(tmp_path, "canopn")
    with pytest.raises(ProfileError) as err:
        load_profile(path)
    assert str(err.value) == f"{path}: can.protocol: no such hardware (known: canopen, dbc), got 'canopn'"
    assert load_profile().can.protocol == "dbc"
    data = load_toml(DEFAULT_PROFILE)
    del data["can"]["protocol"]
    (tmp_path / "default.toml").write_text(tomli_w.dumps(data))
    assert load_profile(tmp_path / "default.toml").can.protocol == "dbc"  # the default


def test_the_cycle_and_its_consumers_know_no_frames() -> None:
    """loop/daemon.py names no frame of the DBC and imports no protocol module; nothing in the loop,
    observers, safety, io or the dashboard imports the dbc implementation."""
    daemon_src = (ROOT / "loop" / "daemon.py").read_text()
    named = [f for f in FRAMES if re.search(rf"\b{f}\b", daemon_src)]
    assert named == []
    imported: dict[str, list[str]] = {}
    for pkg in ("loop", "observers", "safety", "io", "app/dashboard"):
        for py in (ROOT / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(py.read_text())):
                if isinstance(node, ast.ImportFrom) and node.module:
                    imported.setdefault(node.module, []).append(str(py.relative_to(ROOT)))
    assert "anklebot_hil.device.dbc_hardware" not in imported
    users_of_protocol = imported.get("anklebot_hil.device.protocol", [])
    assert "loop/daemon.py" not in users_of_protocol
