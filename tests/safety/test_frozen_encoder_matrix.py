"""Issue #36 point 2, the acceptance bound for a frozen encoder: flagged (``ENC_FROZEN``, torque 0) before
the emulator's true angle departs 0.05 rad from the frozen reading, in every experiment and mode, and no
false ``ENC_FROZEN`` / ``ENC_MISMATCH`` in healthy sessions (stick phases included).

The check that meets it is the motor-encoder cross-check (``safety/plausibility.py``): the joint encoder
against the drive's motor-side count / 20 of the same tick. Lockstep (simulated time). The full matrix
(3 experiments x every mode x 3 freeze moments, ~3-12 s of CPU per cell) is ``slow``; one cell per
experiment runs in the normal suite. Figures: ``benchmarks/frozen_encoder_matrix.py``.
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
XCHECK = MASK["ENC_FROZEN"] | MASK["ENC_MISMATCH"]

#: (experiment, user, freeze start s): Exp 1 passive 0-20 s, resistive 20-40 s, cooperative 40-60 s (the
#: sine's slow start, a reversal, mid-stroke); Exp 2 (passive gait) and Exp 3 (resistive gait) at three
#: points of the gait cycle. The same cells as the benchmark's matrix.
MATRIX = [
    (1, 1, 3.0), (1, 1, 7.3), (1, 1, 9.0),
    (1, 1, 25.0), (1, 1, 26.0), (1, 1, 27.3),
    (1, 1, 45.0), (1, 1, 46.0), (1, 1, 47.3),
    (2, 2, 2.0), (2, 2, 5.0), (2, 2, 8.0),
    (3, 3, 2.0), (3, 3, 5.0), (3, 3, 8.0),
]  # fmt: skip
FAST = [(1, 1, 3.0), (2, 2, 5.0), (3, 3, 2.0)]  # without the cross-check: none, 0.108 rad, none


def _stop_after(n: int):  # noqa: ANN202
    left = [n]

    def stop() -> bool:
        left[0] -= 1
        return left[0] < 0

    return stop


def _session(experiment: int, user: int, t0: float, faults: list[str], after_s: float, seed: int = 0):  # noqa: ANN202
    k0 = int(round(t0 * RATE))
    r = run_emulated(
        PROFILE,
        experiment=experiment,
        user=user,
        seed=seed,
        faults=faults,
        stop=_stop_after(k0 + int(after_s * RATE)),
    ).records
    return r, int(np.searchsorted(r[:, COL["cycle"]], k0))


def _flagged_before_harm(experiment: int, user: int, t0: float, after_s: float) -> None:
    r, ks = _session(experiment, user, t0, [f"freeze:encoder@{t0}+10"], after_s)
    assert (r[ks:, COL["theta_rad"]] == r[ks, COL["theta_rad"]]).all()  # the encoder did freeze
    dep = np.abs(r[ks:, COL["true_theta_rad"]] - r[ks, COL["theta_rad"]])
    hit = np.flatnonzero((r[ks:, COL["flags"]].astype(np.int64) & MASK["ENC_FROZEN"]) != 0)
    assert len(hit), f"no ENC_FROZEN; the true angle went {dep.max():.4f} rad off"
    k_flag = int(hit[0])
    assert dep[: k_flag + 1].max() < HARM_RAD, (k_flag, float(dep[k_flag]))
    # the cross-check's bound (lost motion 0.01 rad + one count of each encoder, 0.0102 rad) plus at most
    # one tick of motion (6 rad/s x 0.5 ms), far inside the 0.05 rad harm bound
    assert dep[k_flag] < 0.0102 + 0.003, float(dep[k_flag])
    assert (r[ks + k_flag :, COL["tau_cmd_nm"]] == 0.0).all()  # torque 0 from the flag on (latched)


@pytest.mark.parametrize(("experiment", "user", "t0"), FAST, ids=["exp1-passive-3s", "exp2-5s", "exp3-2s"])
def test_frozen_encoder_flagged_before_harm(experiment: int, user: int, t0: float) -> None:
    _flagged_before_harm(experiment, user, t0, after_s=1.5)


@pytest.mark.slow
@pytest.mark.parametrize(("experiment", "user", "t0"), MATRIX, ids=[f"exp{e}-{t:g}s" for e, _, t in MATRIX])
def test_frozen_encoder_matrix_flagged_before_harm(experiment: int, user: int, t0: float) -> None:
    _flagged_before_harm(experiment, user, t0, after_s=4.0)


def test_frozen_motor_encoder_is_a_mismatch_not_a_frozen_joint_encoder() -> None:
    """``freeze:motor_encoder`` in the gait (the joint keeps moving): ENC_MISMATCH, torque 0 within the
    cross-check's bound of joint motion, and no ENC_FROZEN (the joint encoder is the healthy one)."""
    r, ks = _session(2, 2, 2.0, ["freeze:motor_encoder@2+10"], after_s=1.0)
    fl = r[ks:, COL["flags"]].astype(np.int64)
    hit = np.flatnonzero((fl & MASK["ENC_MISMATCH"]) != 0)
    assert len(hit)
    k = int(hit[0])
    moved = abs(r[ks + k, COL["theta_rad"]] - r[ks, COL["theta_rad"]])
    assert 0.0099 < moved < 0.0103 + 0.003  # on the first tick past the bound (<= 6 rad/s x 0.5 ms)
    assert not (fl & MASK["ENC_FROZEN"]).any()
    assert (r[ks + k :, COL["tau_cmd_nm"]] == 0.0).all()


@pytest.mark.parametrize(
    ("experiment", "user", "seed", "duration_s"),
    [(1, 4, 1, 12.0), (2, 5, 2, 6.0), (3, 6, 0, 6.0)],
    ids=["exp1-user4-seed1", "exp2-user5-seed2", "exp3-user6-seed0"],
)
def test_no_false_alarm_in_healthy_sessions_with_stick_phases(
    experiment: int, user: int, seed: int, duration_s: float
) -> None:
    """A representative part of the study (the whole study on 3 seeds: the benchmark's ``study``): no
    ENC_FROZEN or ENC_MISMATCH, while the joint does stand still (count unchanged >= 10 frames) and
    the motor count wraps (its origin is near theta = 0.04 rad)."""
    r = run_emulated(PROFILE, experiment=experiment, user=user, seed=seed, duration_s=duration_s).records
    fl = r[:, COL["flags"]].astype(np.int64)
    assert not (fl & XCHECK).any(), [int(k) for k in np.flatnonzero(fl & XCHECK)[:5]]
    th = r[:, COL["theta_rad"]]
    same = np.concatenate([[0], (np.diff(th) == 0).astype(int)])
    runs = np.diff(np.flatnonzero(np.concatenate([[1], 1 - same, [1]]))) - 1
    assert runs.max() >= 10  # stick phases are in it
    wrap = PROFILE.emulator.sensors.motor_encoder_offset_counts
    per_rad = PROFILE.actuator.transmission_ratio * PROFILE.motor_encoder.counts_per_rev / (2 * np.pi)
    crossing = (65536 - wrap) / per_rad
    assert th.min() < crossing < th.max()  # the 16-bit motor count wrapped during the session
