"""The emulated CiA 404-style force sensor on the AFO load cell (package docstring, step 4)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from canopen.sdo import SdoAbortedError

from anklebot_hil.device.canopen_profile import CanopenForceSensor
from firmware_sim.canopen_devices.node import ABORT_CANNOT_STORE, Node
from firmware_sim.faults import ActiveFaults
from firmware_sim.plant import PlantState
from firmware_sim.robot import clip_int

if TYPE_CHECKING:
    from pathlib import Path

    from firmware_sim.canopen_devices.emulator import CanopenEmulator

AUTOZERO_SIGNATURE = 0x6F72657A  # ASCII "zero", little-endian (0x6125)


class ForceSensor(Node):
    """CiA 404-style force sensor on the AFO load cell: 0x6130 sub 1 = (field value - 0x6124) in counts
    of ``newton_per_count`` N; writing "zero" to 0x6125 sub 1 makes the present (50 ms averaged) field
    value the offset."""

    name = "force"
    tx_fault = "FORCE_TPDO"
    AVERAGE_S = 0.05

    def __init__(self, emu: CanopenEmulator, cfg: CanopenForceSensor, eds: Path) -> None:
        super().__init__(emu, cfg.node_id, eds)
        self.cfg = cfg
        self._alpha = 1.0 - math.exp(-1.0 / (self.AVERAGE_S * emu.rate_hz))
        self.reset_application()

    def reset_application(self) -> None:
        super().reset_application()
        self.values.update({(0x6130, 1): 0, (0x6150, 1): 0, (0x6124, 1): self.value(0x6124, 1)})
        self._fv_mean: float | None = None
        self.force_n = 0.0  # the load cell's last reading (N), before quantisation and offset
        self.sent_force_n = 0.0

    def write_object(self, index: int, subindex: int, value: int) -> None:
        if index == 0x6125:
            if value != AUTOZERO_SIGNATURE:
                raise SdoAbortedError(ABORT_CANNOT_STORE)
            self.values[0x6124, 1] = round(self._fv_mean or 0.0)
            self.count("autozero")

    def sample(self, st: PlantState) -> None:
        f, sat = self.emu.sensors.load_cell(st.tau_int)
        self.force_n = f
        fv = round(f / self.cfg.newton_per_count)
        m = self._fv_mean
        self._fv_mean = fv if m is None else m + self._alpha * (fv - m)
        vals = self.values
        vals[0x6130, 1] = clip_int(fv - vals[0x6124, 1], 0x7FFFFFFF)
        vals[0x6150, 1] = (0x02 if f > 0 else 0x04) if sat else 0

    def send_tpdos(self, synced: bool, k: int, af: ActiveFaults) -> None:
        if synced:
            self.sent_force_n = self.force_n
        super().send_tpdos(synced, k, af)
