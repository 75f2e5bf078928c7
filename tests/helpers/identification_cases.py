"""Identification through the lockstep stack (emulator <-> CAN <-> daemon <-> supervisor): the cases.

The accuracy tests run the paper's protocol for user 1 on two emulator seeds (friction, then 60 s
passive and resistive perturbations, as `identify all` does); the figures for every user are in the
identification report (docs/identification.md). The cases live here and are collected by
``test_identification_emulator_seed1.py`` (seed 1) and ``test_identification_emulator_seed2.py`` (seed 2), one
file per seed so that CI's two workers (``--dist loadfile``) share the minutes of simulation; each file
sets ``SEEDS`` and imports :func:`pytest_generate_tests`.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

from anklebot_hil.app import identify as ident
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.record import COL
from anklebot_hil.device.profile import load_profile
from anklebot_hil.identification import frf as F
from anklebot_hil.loop.command_sources import RandomTorque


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


@functools.cache
def _friction(seed: int) -> ident.FrictionResult:
    return ident.identify_friction(load_profile(), seed=seed)


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "seed" in metafunc.fixturenames:
        metafunc.parametrize("seed", metafunc.module.SEEDS)
    if "mode" in metafunc.fixturenames:
        metafunc.parametrize("mode", ["passive", "resistive"])


def check_friction(profile, fr: ident.FrictionResult) -> None:
    """Both friction estimates within 10 % of the emulator's true friction, the joint in its soft range."""
    assert not fr.error and not fr.run.stopped
    assert fr.paper is not None and fr.direct is not None
    br = profile.robot.damping_nms_per_rad
    for est in (fr.paper, fr.direct):
        assert est.static_nm == pytest.approx(fr.truth["static_nm"], rel=0.10)
        assert est.coulomb_nm == pytest.approx(fr.truth["coulomb_nm"], rel=0.10)
        assert est.viscous_total_nms - br == pytest.approx(fr.truth["viscous_nms_per_rad"], rel=0.10)
    assert len(fr.ramps) == 2 * len(ident.DEFAULT_SLOPES)
    assert np.max(np.abs(fr.run.records[:, COL["theta_rad"]])) < profile.range_of_motion.soft_max_rad


def check_impedance(profile, fr: ident.FrictionResult, seed: int, mode: str) -> None:
    """60 s perturbation: I_hr, B_hr, K_hr within 5 % of the emulator's (see the test below)."""
    assert fr.paper is not None
    r = ident.identify_impedance(
        profile,
        1,
        mode,
        coulomb_nm=fr.paper.coulomb_nm,
        viscous_nms=fr.paper.viscous_total_nms - profile.robot.damping_nms_per_rad,
        duration_s=60.0,
        seed=seed,
    )
    assert not r.error and not r.run.stopped
    ref = r.effective if mode == "resistive" else r.truth
    assert ref
    for key in ("I_hr", "B_hr", "K_hr"):
        assert r.values[key] == pytest.approx(ref[key], rel=0.05), key
    assert r.foot_fit is not None and r.foot_fit.captures > 20 * 60  # the joint stuck and slipped


def test_friction_ramps_recover_true_friction_within_10_percent(profile, seed):
    check_friction(profile, _friction(seed))


def test_impedance_recovers_the_emulators_truth_within_5_percent(profile, seed, mode):
    """Passive: the plant's I_hr, B_hr, K_hr (robot + foot). Resistive: the effective impedance (foot +
    the patient's delayed resistance, linearised), as the issue defines it. 15 % seeded parameter
    error and sensor noise on, friction compensated with the identified Coulomb level."""
    check_impedance(profile, _friction(seed), seed, mode)


def test_report_and_figures_of_one_short_run(profile, tmp_path):
    """report.md tabulates the run (CI n/a for a short record), Fig. 4 is drawn, and no identified.toml
    is written for an incomplete protocol, saying what is missing."""
    from anklebot_hil.identification.report import write_outputs

    r = ident.identify_impedance(profile, 1, "passive", duration_s=10.0, seed=3, log_dir=tmp_path / "logs")
    assert not r.error and r.foot_frf is not None
    written = write_outputs(ident.Protocol(impedance=[r]), profile, tmp_path, 10.0)
    text = (tmp_path / "report.md").read_text()
    assert "| 1 | passive | K_hr |" in text and "n/a (< 4 segments of 4 s)" in text
    assert "stick captures" in text
    assert "identified.toml not written" in text and "friction" in text
    assert "profile" not in written and not (tmp_path / "identified.toml").exists()
    assert (tmp_path / "fig4_frf.png").stat().st_size > 10_000
    assert list((tmp_path / "logs").glob("*.mcap"))
