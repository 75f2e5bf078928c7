"""The emulated CiA 402 servo drive in cyclic synchronous torque mode: the CiA 402 state machine
(:func:`ds402_next`), the RPDO and SYNC watchdogs, the torque it applies and the samples it reports
(package docstring, steps 1-2 and 4)."""

from __future__ import annotations

import math
from enum import IntEnum
from typing import TYPE_CHECKING

from canopen.sdo import SdoAbortedError

from anklebot_hil.device.canopen_profile import CanopenDrive
from firmware_sim.canopen_devices.node import (
    ABORT_VALUE_RANGE,
    EMCY_RPDO_TIMEOUT,
    EMCY_SYNC_TIMEOUT,
    NMT_OPERATIONAL,
    Node,
)
from firmware_sim.plant import PlantState
from firmware_sim.robot import clip_int

if TYPE_CHECKING:
    from pathlib import Path

    from firmware_sim.canopen_devices.emulator import CanopenEmulator

MODE_CST = 10  # cyclic synchronous torque
DRIVE_FAULT_CODES = {
    "drive": 0x1000,
    "overcurrent": 0x2310,
    "undervoltage": 0x3220,
    "following_error": 0x8611,
}


class DS402(IntEnum):
    """CiA 402 drive states."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


# statusword bits 0-6 of each state (bit 4 voltage enabled, bit 5 = 0 while quick stop is active)
STATUSWORD = {
    DS402.NOT_READY_TO_SWITCH_ON: 0x0000,
    DS402.SWITCH_ON_DISABLED: 0x0040,
    DS402.READY_TO_SWITCH_ON: 0x0031,
    DS402.SWITCHED_ON: 0x0033,
    DS402.OPERATION_ENABLED: 0x0037,
    DS402.QUICK_STOP_ACTIVE: 0x0017,
    DS402.FAULT_REACTION_ACTIVE: 0x001F,
    DS402.FAULT: 0x0008,
}
SW_REMOTE, SW_FOLLOWING = 0x0200, 0x1000  # bit 9 remote, bit 12 drive follows the target (CSx modes)
POWERED = (DS402.SWITCHED_ON, DS402.OPERATION_ENABLED, DS402.QUICK_STOP_ACTIVE)


def ds402_next(state: DS402, controlword: int, fault_reset_edge: bool) -> DS402:
    """The CiA 402 transition the controlword asks for (transition numbers of CiA 402-2, Fig. "state
    machine"); a fault's own cause is the caller's check. Quick stop option code 6 (stay in QUICK STOP)."""
    S = DS402
    if state == S.FAULT_REACTION_ACTIVE:
        return S.FAULT  # 14
    if state == S.FAULT:
        return S.SWITCH_ON_DISABLED if fault_reset_edge else S.FAULT  # 15
    if state == S.NOT_READY_TO_SWITCH_ON:
        return S.SWITCH_ON_DISABLED  # 1
    cw = controlword
    if not cw & 0x02:  # disable voltage: 7, 9, 10, 12
        return S.SWITCH_ON_DISABLED
    if not cw & 0x04:  # quick stop: 11 from OPERATION ENABLED, 7 / 10 otherwise
        if state == S.OPERATION_ENABLED:
            return S.QUICK_STOP_ACTIVE
        return state if state == S.QUICK_STOP_ACTIVE else S.SWITCH_ON_DISABLED
    if not cw & 0x01:  # shutdown: 2, 6, 8
        return (
            S.READY_TO_SWITCH_ON
            if state in (S.SWITCH_ON_DISABLED, S.SWITCHED_ON, S.OPERATION_ENABLED)
            else state
        )
    if not cw & 0x08:  # switch on / disable operation: 3, 5
        return S.SWITCHED_ON if state in (S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED) else state
    if state in (S.SWITCHED_ON, S.READY_TO_SWITCH_ON, S.QUICK_STOP_ACTIVE):  # enable operation: 4, 3+4, 16
        return S.OPERATION_ENABLED
    return state


class Cia402Drive(Node):
    """CiA 402 servo drive in cyclic synchronous torque mode (module docstring, steps 1-2 and 4)."""

    name = "drive"
    tx_fault = "DRIVE_TPDO"

    def __init__(self, emu: CanopenEmulator, cfg: CanopenDrive, eds: Path) -> None:
        super().__init__(emu, cfg.node_id, eds)
        self.cfg = cfg
        self.torque_limit = emu.profile.actuator.torque_limit_nm
        self.cause: int | None = None  # EMCY code of an injected fault still present
        self.reset_application()

    def reset_application(self) -> None:
        super().reset_application()
        self.state = DS402.NOT_READY_TO_SWITCH_ON
        self._cw_prev = 0
        self.tau_cmd = 0.0
        self.rpdo_tick = -1  # -1: RPDO deadline not armed
        self.last_sync_tick = -1
        self.values.update(
            {(i, 0): 0 for i in (0x6040, 0x6041, 0x603F, 0x6060, 0x6061, 0x6064, 0x606C, 0x6071, 0x6077)}
        )
        self._read_scaling()

    def _read_scaling(self) -> None:
        self.inc_per_rad = (
            self.value(0x608F, 1)
            * self.value(0x6091, 1)
            / (self.value(0x608F, 2) * self.value(0x6091, 2) * 2.0 * math.pi)
        )
        self.nm_per_mille = self.value(0x6076) * 1e-6 * self.value(0x6091, 1) / self.value(0x6091, 2)
        self.max_per_mille = self.value(0x6072)
        self.slew_per_tick = self.value(0x6087) * self.nm_per_mille / self.emu.rate_hz
        ms = self.value(0x1400, 5)
        self.deadline_ticks = max(1, round(ms * 1e-3 * self.emu.rate_hz)) if ms else 0
        us = self.value(0x1006)
        self.sync_timeout_ticks = max(1, round(3 * us * 1e-6 * self.emu.rate_hz)) if us else 0

    def boot(self) -> None:
        super().boot()
        self._read_scaling()  # after a reset communication: 0x1400 and 0x1006 are back to their defaults

    def write_object(self, index: int, subindex: int, value: int) -> None:
        if (index == 0x6060 and value not in (0, MODE_CST)) or (index == 0x605A and value != 6):
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # modes 0 and 10; quick stop option code 6 only
        if index in (0x608F, 0x6091, 0x6076) and value <= 0:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if index in (0x608F, 0x6091, 0x6076, 0x6072, 0x6087, 0x1400, 0x1006):
            self.emu.after_write(self._read_scaling)

    def on_rpdo_received(self) -> None:
        self.rpdo_tick = self.emu.total_ticks

    def on_nmt_change(self, old: int, new: int) -> None:
        if old == NMT_OPERATIONAL and self.state in POWERED and self.value(0x6007) != 0:
            self.fault(EMCY_SYNC_TIMEOUT, "abort_connection")  # 0x6007: NMT left OPERATIONAL
        if new != NMT_OPERATIONAL:
            self.rpdo_tick = -1
            self.last_sync_tick = -1

    def fault(self, code: int, why: str) -> None:
        """Fault reaction: torque off now, FAULT REACTION ACTIVE -> FAULT, 0x603F and EMCY."""
        if self.state in (DS402.FAULT, DS402.FAULT_REACTION_ACTIVE):
            return
        self.count(f"fault_{why}")
        self.state = DS402.FAULT_REACTION_ACTIVE
        self.tau_cmd = 0.0
        self.values[0x603F, 0] = code
        self.emcy(code)

    def before_physics(self, k: int, synced: bool) -> None:
        super().before_physics(k, synced)
        vals = self.values
        if synced and self.nmt == NMT_OPERATIONAL:
            self.last_sync_tick = k
        if self.state in POWERED:
            if self.deadline_ticks and self.rpdo_tick >= 0 and k - self.rpdo_tick >= self.deadline_ticks:
                self.fault(EMCY_RPDO_TIMEOUT, "rpdo_timeout")
            elif (
                self.sync_timeout_ticks
                and self.last_sync_tick >= 0
                and k - self.last_sync_tick >= self.sync_timeout_ticks
            ):
                self.fault(EMCY_SYNC_TIMEOUT, "sync_timeout")
        if self.cause is not None:
            self.fault(self.cause, "injected")
        cw = vals[0x6040, 0]
        edge = bool(cw & 0x80) and not self._cw_prev & 0x80
        self._cw_prev = cw
        state = self.state
        new = ds402_next(state, cw, edge and self.cause is None)
        if state == DS402.FAULT and edge and self.cause is not None:
            self.count("fault_reset_refused")
        if state == DS402.FAULT and new != DS402.FAULT:
            vals[0x603F, 0] = 0
            self.rpdo_tick = -1
            self.emcy_reset()
        self.state = new
        mode = vals[0x6060, 0]
        vals[0x6061, 0] = mode
        if new == DS402.OPERATION_ENABLED and mode == MODE_CST:
            pm = vals[0x6071, 0]
            lim = self.max_per_mille
            target = (lim if pm > lim else (-lim if pm < -lim else pm)) * self.nm_per_mille
            tl = self.torque_limit
            target = tl if target > tl else (-tl if target < -tl else target)
        elif new == DS402.QUICK_STOP_ACTIVE:
            target = 0.0
        else:
            self.tau_cmd = 0.0
            return
        d = target - self.tau_cmd
        sl = self.slew_per_tick
        self.tau_cmd += sl if d > sl else (-sl if d < -sl else d)

    def sample(self, st: PlantState) -> None:
        vals = self.values
        k = self.inc_per_rad
        vals[0x6064, 0] = clip_int(round(st.theta * k), 0x7FFFFFFF)
        vals[0x606C, 0] = clip_int(round(st.dtheta * k), 0x7FFFFFFF)
        sens = self.emu.sensors
        measured = sens.motor_current(self.tau_cmd) * sens.joint_nm_per_a
        vals[0x6077, 0] = clip_int(round(measured / self.nm_per_mille), 0x7FFF)
        sw = STATUSWORD[self.state] | (SW_REMOTE if self.nmt == NMT_OPERATIONAL else 0)
        if self.state == DS402.OPERATION_ENABLED and vals[0x6061, 0] == MODE_CST:
            sw |= SW_FOLLOWING
        vals[0x6041, 0] = sw
