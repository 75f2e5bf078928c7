"""The loop's rate and its period, owned in one place (paper: 2 kHz, T_s = 0.5 ms).

Every default rate of the package (``[loop].rate_hz``, ``--rate``, the daemon, the emulator, the study,
identification) is :data:`DEFAULT_RATE_HZ`; every period is :attr:`LoopRate.period_s` of the rate in
use, passed down (the observers, the velocity filter and the supervisor take it, none assumes one).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

#: the loop's default rate (Hz): the paper's 2 kHz
DEFAULT_RATE_HZ: Final = 2000.0


@dataclass(frozen=True, slots=True)
class LoopRate:
    """A loop rate (Hz) and its period ``period_s = 1 / rate_hz`` (s)."""

    rate_hz: float = DEFAULT_RATE_HZ

    def __post_init__(self) -> None:
        if not (self.rate_hz > 0.0 and math.isfinite(self.rate_hz)):
            raise ValueError(f"loop rate: must be a positive finite number of Hz, got {self.rate_hz!r}")

    @property
    def period_s(self) -> float:
        """T_s (s), the period every per-cycle computation of the loop integrates over."""
        return 1.0 / self.rate_hz
