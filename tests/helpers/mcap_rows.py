"""Synthetic record rows and session metadata for the MCAP logger tests."""

from __future__ import annotations

import numpy as np

from anklebot_hil.core.record import COL, N_FIELDS, RecordRing
from anklebot_hil.device.profile import load_profile
from anklebot_hil.io.mcap_log import build_session_metadata

DT = 5e-4


def fill(ring: RecordRing, k: int, truth: bool) -> np.ndarray:
    row = ring.slot()
    row[:] = np.cos(np.arange(N_FIELDS) * 0.3 + k * 0.001)
    row[COL["cycle"]] = k
    row[COL["t_s"]] = k * DT
    ints = (("experiment", 2), ("user", 4), ("mode", 1), ("motor_enabled", 1), ("severity", 0))
    for f, v in (*ints, ("emcy_code", 0), ("emcy_node", 0)):
        row[COL[f]] = v
    for f in ("seq_enc", "seq_cur", "seq_lc", "seq_cmd"):
        row[COL[f]] = k % 256
    row[COL["flags"]] = 4 if 500 <= k < 700 else 0
    if not truth:
        row[COL["true_theta_rad"] : COL["true_tau_a_nm"] + 1] = np.nan
    out = row.copy()
    ring.commit()
    return out


def metadata() -> dict[str, str]:
    return build_session_metadata(
        load_profile(), user=4, experiment=2, config={"period_s": DT}, device_id="dev"
    )
