"""Issue #36 point 2, the acceptance bound for a frozen encoder: flagged (``ENC_FROZEN``, torque 0) before
the emulator's true angle departs 0.05 rad from the frozen reading, in every experiment and mode.

Not met today: with the joint encoder as the only position sensor, a frozen encoder on a joint that
creeps under kinetic friction is indistinguishable from a joint held by static friction within the
friction uncertainty and the patient's activity (docs/safety-plausibility.md, "Frozen encoder: what the
sensors can tell"). These cells are ``xfail(strict=True)``: the day a check meets the bound they XPASS,
which fails the run, and the marker must go. Lockstep, ~6-12 s of CPU per cell, hence ``slow``.
The full matrix with its figures: ``benchmarks/frozen_encoder_matrix.py matrix``.
"""

from __future__ import annotations

import numpy as np
import pytest

from anklebot_hil.app.session import run_emulated
from anklebot_hil.core.record import COL
from anklebot_hil.device.profile import load_profile
from anklebot_hil.safety import MASK

PROFILE = load_profile()
RATE = 2000.0
HARM_RAD = 0.05


def _stop_after(n: int):  # noqa: ANN202
    left = [n]

    def stop() -> bool:
        left[0] -= 1
        return left[0] < 0

    return stop


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue #36: slow creep under kinetic friction is not detectable")
@pytest.mark.parametrize(
    ("experiment", "user", "t0"),
    [(1, 1, 3.0), (1, 1, 25.0), (1, 1, 45.0), (2, 2, 8.0), (3, 3, 8.0)],
    ids=["exp1-passive-3s", "exp1-resistive-25s", "exp1-cooperative-45s", "exp2-gait-8s", "exp3-gait-8s"],
)
def test_frozen_encoder_flagged_before_harm(experiment: int, user: int, t0: float) -> None:
    k0 = int(round(t0 * RATE))
    res = run_emulated(
        PROFILE,
        experiment=experiment,
        user=user,
        seed=0,
        faults=[f"freeze:encoder@{t0}+10"],
        stop=_stop_after(k0 + int(4.0 * RATE)),
    )
    r = res.records
    ks = int(np.searchsorted(r[:, COL["cycle"]], k0))
    dep = np.abs(r[ks:, COL["true_theta_rad"]] - r[ks, COL["theta_rad"]])
    assert (dep > HARM_RAD).any()  # the joint does leave the frozen reading within 4 s
    k_harm = int(np.flatnonzero(dep > HARM_RAD)[0])
    hit = np.flatnonzero((r[ks:, COL["flags"]].astype(np.int64) & MASK["ENC_FROZEN"]) != 0)
    assert len(hit), f"no ENC_FROZEN; the true angle was 0.05 rad off after {k_harm} cycles"
    k_flag = int(hit[0])
    assert k_flag < k_harm, (k_flag, k_harm, float(dep[k_flag]))
    assert (r[ks + k_flag :, COL["tau_cmd_nm"]] == 0.0).all()
