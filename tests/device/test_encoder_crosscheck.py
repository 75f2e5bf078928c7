"""The motor-side encoder (``MOTOR_CURRENT.motor_counts``) and the supervisor's encoder cross-check
(safety/plausibility.py): the pure check, the dbc hardware's unwrapping, the emulator's count, the fault
kind and the profile's bounds."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest

from anklebot_hil.device.dbc_hardware import DbcHardware
from anklebot_hil.device.hardware import HardwareSetup
from anklebot_hil.device.profile import Profile, ProfileError, load_profile, load_toml
from anklebot_hil.device.protocol import Protocol
from anklebot_hil.device.resources import DEFAULT_PROFILE
from anklebot_hil.safety import MASK, Supervisor
from firmware_sim.faults import Fault, FaultSpecError
from firmware_sim.sensors import Sensors

PROFILE = load_profile()
TS = 1.0 / 2000.0
N = PROFILE.actuator.transmission_ratio
Q_J = 2 * math.pi / PROFILE.encoder.counts_per_rev
BOUND = PROFILE.motor_encoder.lost_motion_rad + Q_J + 2 * math.pi / (PROFILE.motor_encoder.counts_per_rev * N)
FROZEN, MISMATCH = MASK["ENC_FROZEN"], MASK["ENC_MISMATCH"]


class Feed:
    """Drives a Supervisor with one encoder and one current sample per tick (seq = tick mod 256)."""

    def __init__(self) -> None:
        self.sup = Supervisor(PROFILE, TS)
        self.inp = self.sup.input
        self.inp.motor_enabled_fw = True
        self.k = 0

    def tick(self, joint: float, motor_joint: float, skew: bool = False, reboots: int = 0) -> int:
        """One cycle: the joint sample of tick k and the motor sample (given at the joint, rad) of tick k,
        or of tick k - 1 with ``skew`` (the current frame one tick late). Returns the active bits."""
        i = self.inp
        i.theta = round(joint / Q_J) * Q_J
        i.age_encoder = i.age_current = 0
        i.seq_encoder = self.k & 0xFF
        i.seq_current = (self.k - 1) & 0xFF if skew else self.k & 0xFF
        i.motor_angle_rad = motor_joint * N
        i.motor_current_a = 0.001 * (self.k % 7)  # live current, no torque evidence (R ~ 0)
        i.load_cell_force_n = 0.01 * (self.k % 5)
        i.fw_reboots = reboots
        self.k += 1
        return self.sup.evaluate(i).active


def test_agreeing_encoders_raise_nothing_also_one_tick_apart() -> None:
    f = Feed()
    for k in range(400):  # 1 rad/s through both encoders, frames paired by seq
        th = 0.0005 * k
        assert not f.tick(th, th) & (FROZEN | MISMATCH), k
    prev = 0.0005 * 399
    for k in range(400, 800):  # the current frame one tick behind: paired with the encoder's earlier sample
        th = 0.0005 * k
        assert not f.tick(th, prev, skew=True) & (FROZEN | MISMATCH), k
        prev = th


def test_frozen_joint_encoder_is_flagged_at_the_bound_and_reset_refused_until_they_agree() -> None:
    f = Feed()
    for _ in range(20):
        f.tick(0.1, 0.1)
    frozen = 0.1
    k = 0
    while True:  # the joint encoder stays at 0.1 rad, the motor side creeps at 0.05 rad/s
        k += 1
        motor = 0.1 + 2.5e-5 * k
        if f.tick(frozen, motor) & FROZEN:
            break
        assert motor - 0.1 <= BOUND, k
    assert BOUND < motor - 0.1 <= BOUND + 2.5e-5 + Q_J  # on the first tick past the bound (+ quantization)
    d = f.sup.decision
    assert d.tau_out == 0.0 and not d.motor_enable and d.latched & FROZEN and not d.active & MISMATCH
    f.tick(frozen, motor)
    assert f.sup.request_reset()[0] is False  # the encoders still disagree
    f.tick(motor, motor)  # the joint encoder is back and agrees
    assert f.sup.request_reset()[0] is True


def test_frozen_motor_encoder_is_a_mismatch() -> None:
    f = Feed()
    for _ in range(20):
        f.tick(-0.2, -0.2)
    k = 0
    while not f.tick(-0.2 - 5e-4 * k, -0.2) & MISMATCH:
        k += 1
        assert k < 100
    assert not f.sup.decision.flags & FROZEN and f.sup.decision.tau_out == 0.0
    assert 5e-4 * k + Q_J > BOUND


def test_no_motor_encoder_no_cross_check_and_a_reboot_takes_a_new_origin() -> None:
    f = Feed()
    f.inp.motor_angle_rad = math.nan
    for k in range(200):  # a hardware without a motor encoder: NaN, the joint moves alone
        i = f.inp
        i.theta = 0.001 * k
        i.age_encoder = i.age_current = 0
        i.seq_encoder = i.seq_current = k & 0xFF
        i.motor_current_a = 0.001 * (k % 7)
        i.load_cell_force_n = 0.01 * (k % 5)
        assert not f.sup.evaluate(i).active & (FROZEN | MISMATCH)
    g = Feed()
    for _ in range(10):
        g.tick(0.0, 0.0)
    assert g.tick(0.0, 1.3, reboots=1) & MASK["FW_REBOOT"]  # the drive's count restarted elsewhere
    assert not g.tick(0.0, 1.3, reboots=1) & (FROZEN | MISMATCH)
    assert g.tick(0.0, 1.3 + 2 * BOUND, reboots=1) & FROZEN  # and is checked from the new origin


def test_dbc_hardware_unwraps_the_16_bit_motor_count() -> None:
    proto = Protocol()
    bus = can.Bus(interface="virtual", channel="crosscheck-unwrap", receive_own_messages=False)
    fw = can.Bus(interface="virtual", channel="crosscheck-unwrap")
    try:
        hw = DbcHardware(HardwareSetup(PROFILE, bus, 2000.0, options={"protocol": proto}))
        pack = proto.packer("MOTOR_CURRENT")
        seen = []
        for seq, counts in enumerate((65500, 65535, 4, 100, 65530, 30)):  # +35, +5, +96, -106, +36
            fw.send(
                can.Message(
                    arbitration_id=proto.id.MOTOR_CURRENT,
                    data=pack(0.5, 1, 0, 0, 0, seq, counts),
                    is_extended_id=False,
                )
            )
            seen.append(hw.read(0.0).motor_angle_rad)
        steps = np.round(np.diff(seen) / (2 * math.pi / PROFILE.motor_encoder.counts_per_rev))
        assert steps.tolist() == [35, 5, 96, -106, 36]
        assert hw.sensors.current_a == 0.5
    finally:
        bus.shutdown()
        fw.shutdown()


def test_emulated_motor_count_is_the_transmission_and_draws_no_random_number() -> None:
    a, b = Sensors(PROFILE, 7), Sensors(PROFILE, 7)
    off = PROFILE.emulator.sensors.motor_encoder_offset_counts
    per_rad = N * PROFILE.motor_encoder.counts_per_rev / (2 * math.pi)
    for th in (-0.7, -0.1, 0.0, 0.0411, 0.2, 0.5):
        assert a.motor_counts(th) == (round(th * per_rad) + off) % 65536
    assert a.motor_counts(0.05) < a.motor_counts(0.03)  # wrapped between them
    assert [a.motor_current(1.0) for _ in range(5)] == [b.motor_current(1.0) for _ in range(5)]


def test_motor_encoder_fault_kinds() -> None:
    f = Fault.parse("freeze:motor_encoder@4+1")
    assert (f.kind, f.target, f.start_s, f.duration_s) == ("freeze", "motor_encoder", 4.0, 1.0)
    assert Fault.parse("stuck:motor_encoder@1,value=0.2").params["value"] == 0.2
    with pytest.raises(FaultSpecError, match="target 'motor_encoder' not one of"):
        Fault.parse("range:motor_encoder@1")  # every 16-bit count is in range


@pytest.mark.parametrize(
    ("table", "key", "value", "msg"),
    [
        ("motor_encoder", "lost_motion_rad", 0.05,
         "motor_encoder.lost_motion_rad: 0.05 is outside the allowed range (0, 0.03] rad"),
        ("motor_encoder", "counts_per_rev", 16384,  # the joint's 1.3 rad > half the count's wrap
         "motor_encoder.counts_per_rev: 16384 is outside the allowed range [256, 7918] counts"),
        ("motor_encoder", "counts_per_rev", 100,
         "motor_encoder.counts_per_rev: 100 is outside the allowed range [256, 65536]"),
    ],
)  # fmt: skip
def test_motor_encoder_profile_fields_are_bounded(table: str, key: str, value: float, msg: str) -> None:
    data = load_toml(DEFAULT_PROFILE)
    data[table][key] = value
    with pytest.raises(ProfileError) as exc:
        _validate(data)
    assert msg in str(exc.value)


def _validate(data: dict) -> Profile:
    from pydantic import ValidationError

    from anklebot_hil.device.profile import format_validation_error

    try:
        return Profile.model_validate(data)
    except ValidationError as err:
        raise ProfileError(format_validation_error("anklebot.toml", err)) from None
