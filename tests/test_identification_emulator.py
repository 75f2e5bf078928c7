"""Identification through the lockstep stack (emulator <-> CAN <-> daemon <-> supervisor).

Kept short (the emulator costs several times real time on a busy machine): the accuracy figures of the
full protocol are in the identification report (docs/identification.md).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from anklebot_hil.app import identify as ident
from anklebot_hil.core.record import COL
from anklebot_hil.device.profile import Mode, load_profile
from anklebot_hil.identification import frf as F
from anklebot_hil.loop.command_sources import RandomTorque


@pytest.fixture(scope="module")
def profile():
    return load_profile()


def test_safety_stop_aborts_the_run_ramps_to_zero_and_keeps_the_log(profile, tmp_path):
    u = F.random_perturbation(3.0, 2000.0, 7.7, 100.0, seed=1, rate_limit_nm_per_s=1000.0)
    run = ident.run_session(
        profile,
        RandomTorque(u, 2000.0, 3.6),
        user=1,
        mode=Mode.PASSIVE,
        kv=ident.KV,
        duration_s=3.0,
        name="estop",
        faults=["estop@1.0+0.2"],
        log_dir=tmp_path,
    )
    assert "ESTOP" in run.stopped
    t = run.records[:, COL["t_s"]] - run.daemon.exp_t0
    after = run.records[t > 1.1]
    assert len(after) and np.all(after[:, COL["tau_cmd_nm"]] == 0.0)  # torque held at zero after the stop
    assert t[-1] < 3.0  # aborted before the end of the perturbation
    assert run.mcap is not None and Path(run.mcap).exists() and Path(run.mcap).parent == tmp_path
    assert run.cleared  # the e-stop was released: reset accepted, the protocol may go on


@pytest.mark.parametrize("seed", [1, 2])
def test_friction_ramps_recover_true_friction_within_10_percent(profile, seed):
    fr = ident.identify_friction(profile, seed=seed)
    assert not fr.error and not fr.run.stopped
    assert fr.paper is not None and fr.direct is not None
    br = profile.robot.damping_nms_per_rad
    for est in (fr.paper, fr.direct):
        assert est.static_nm == pytest.approx(fr.truth["static_nm"], rel=0.10)
        assert est.coulomb_nm == pytest.approx(fr.truth["coulomb_nm"], rel=0.10)
        assert est.viscous_total_nms - br == pytest.approx(fr.truth["viscous_nms_per_rad"], rel=0.10)
    assert len(fr.ramps) == 2 * len(ident.DEFAULT_SLOPES)
    assert np.max(np.abs(fr.run.records[:, COL["theta_rad"]])) < profile.range_of_motion.soft_max_rad
