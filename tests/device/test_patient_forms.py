"""Patient forms (issue #41): each form's defining property in lockstep, and their validation."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import curve_fit

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.patient_forms import Bursts, Clonus, Fatigue, Spastic, Tremor
from anklebot_hil.device.profile import DEFAULT_PROFILE, ProfileError, load_profile, with_patient_form
from firmware_sim.firmware import build_robot, physics_step
from firmware_sim.patient import Patient, PatientParams
from firmware_sim.plant import true_parameters

DT = 5e-4
PROFILE = load_profile()
PARAMS = true_parameters(PROFILE, 1, seed=11)


def _patient(form: object, rng: int = 0, mode: Mode = Mode.PASSIVE) -> Patient:
    return Patient(PatientParams(effort_noise_nm=0.0, form=form), PARAMS, DT, rng=rng, mode=mode)


def _peak_hz(x: np.ndarray) -> float:
    x = x - x.mean()
    spec = np.abs(np.fft.rfft(x * np.hanning(x.size)))
    f = np.fft.rfftfreq(x.size, DT)
    return float(f[1 + np.argmax(spec[1:])])


def _stretch(form: Spastic, v: float, seconds: float = 0.6) -> np.ndarray:
    """Active torque of a relaxed spastic patient stretched (dorsiflexed) at a constant ``v`` rad/s."""
    pat = _patient(form)
    return np.array([pat.update(v * k * DT, v, 0.0, Mode.PASSIVE) for k in range(round(seconds / DT))])


def test_spastic_reflex_zero_below_threshold_and_grows_with_velocity_above() -> None:
    cfg = Spastic()
    for v in (0.05, 0.1, 0.19):  # below v_th = 0.2 rad/s: not one non-zero sample
        assert not _stretch(cfg, v).any()
    steady = [-_stretch(cfg, v)[-1] for v in (0.3, 0.6, 1.2)]
    assert steady[0] < steady[1] < steady[2]
    assert steady == pytest.approx([cfg.reflex_gain_nms_rad * (v - 0.2) for v in (0.3, 0.6, 1.2)], rel=1e-3)
    # reflex delay: nothing for the first 40 ms of a fast stretch, then a plantarflexing catch
    tau = _stretch(cfg, 1.2)
    assert not tau[: round(0.04 / DT)].any() and tau[round(0.06 / DT)] < -0.5 * steady[2]


def test_spastic_catch_releases_with_its_time_constant_when_the_stretch_stops() -> None:
    cfg = Spastic()
    pat = _patient(cfg)
    for k in range(round(0.5 / DT)):
        pat.update(k * DT, 1.0, 0.0, Mode.PASSIVE)
    caught = pat.update(0.5, 0.0, 0.0, Mode.PASSIVE)
    n_delay, n_rel = round(0.04 / DT), round(cfg.release_ms * 1e-3 / DT)
    tau = [pat.update(0.5, 0.0, 0.0, Mode.PASSIVE) for _ in range(n_delay + n_rel)]
    assert tau[n_delay - 2] == pytest.approx(caught, rel=1e-6)  # held over the reflex delay
    assert tau[-1] / tau[n_delay - 1] == pytest.approx(math.exp(-1.0), rel=0.02)  # then released


def test_clonus_on_the_emulator_peaks_at_its_frequency_after_a_brisk_stretch() -> None:
    prof = with_patient_form(PROFILE, "clonus")
    robot = build_robot(prof, 1, 3, DT, patient_params=PatientParams.from_profile(prof, effort_noise_nm=0.0))
    tau_a, vel = [], []
    for k in range(round(4.0 / DT)):  # a 6 N m dorsiflexion pulse of 0.15 s, then the motor off
        s = physics_step(robot.plant, robot.patient, robot.sensors, 6.0 if k * DT < 0.15 else 0.0, 0.0, 0)
        tau_a.append(s.tau_a)
        vel.append(s.dtheta)
    x = np.array(tau_a)
    assert max(vel) > Clonus().trigger_velocity_rad_s
    assert 5.5 <= _peak_hz(x) <= 6.5  # default 6 Hz; band 5-8 Hz
    onset = int(np.flatnonzero(x)[0])
    assert x[onset + 5] < 0 and x.min() < -1.5 and x.max() > 1.0  # plantarflexing first, A_0 = 2 N m
    beat = round(1.0 / 6.0 / DT)
    first, later = np.abs(x[: beat * 3]).max(), np.abs(x[round(2.5 / DT) : round(2.5 / DT) + beat * 3]).max()
    assert later < 0.25 * first  # decaying (tau_d = 1 s)


def test_clonus_frequency_follows_its_parameter() -> None:
    pat = _patient(Clonus(frequency_hz=7.5, decay_s=5.0))
    x = np.array([pat.update(0.0, 1.0 if k < 200 else 0.0, 0.0, Mode.PASSIVE) for k in range(round(4 / DT))])
    assert abs(_peak_hz(x) - 7.5) <= 0.3


def test_tremor_peaks_in_band_drifts_and_is_seeded() -> None:
    cfg = Tremor()
    a = _patient(cfg, rng=4)
    x = np.array([a.update(0.0, 0.0, 0.0, Mode.PASSIVE) for _ in range(round(120 / DT))])
    assert 4.0 <= _peak_hz(x) <= 6.0 and abs(_peak_hz(x) - 5.0) < 0.3
    rms = np.sqrt((x.reshape(-1, round(2 / DT)) ** 2).mean(axis=1))  # 2-s windows
    assert rms.mean() == pytest.approx(cfg.amplitude_nm / math.sqrt(2), rel=0.3)
    assert rms.std() / rms.mean() > 0.1  # amplitude drifts
    b, c = _patient(cfg, rng=4), _patient(cfg, rng=5)
    assert [b.update(0.0, 0.0, 0.0, Mode.PASSIVE) for _ in range(2000)] == x[:2000].tolist()
    assert [c.update(0.0, 0.0, 0.0, Mode.PASSIVE) for _ in range(2000)] != x[:2000].tolist()


def test_tremor_keeps_the_effort_noise_draws() -> None:
    """The form's stream is spawned off the patient's: the effort noise is the tracking patient's."""
    pp = PatientParams.from_profile(PROFILE)
    plain = Patient(pp, PARAMS, DT, rng=9)
    tremor = Patient(PatientParams.from_profile(PROFILE, form=Tremor(amplitude_nm=0.0)), PARAMS, DT, rng=9)
    assert [tremor.update(0.0, 0.0, 0.0, 0) for _ in range(5000)] == [
        plain.update(0.0, 0.0, 0.0, 0) for _ in range(5000)
    ]


def test_bursts_are_uncorrelated_with_the_reference() -> None:
    w = 2 * math.pi * 0.25
    ref = [(0.1745 * math.sin(w * k * DT), 0.1745 * w * math.cos(w * k * DT)) for k in range(round(600 / DT))]

    def run(form: object) -> np.ndarray:
        pat = _patient(form, rng=3, mode=Mode.COOPERATIVE)
        return np.array([pat.update(r, dr, r, Mode.COOPERATIVE, dr) for r, dr in ref])

    x, tracking = run(Bursts()), run(None)
    r = np.array(ref)
    assert x.std() > 0.5 and np.abs(x).max() <= Bursts().max_amplitude_nm + 1e-9
    assert abs(np.corrcoef(x, r[:, 0])[0, 1]) < 0.05 and abs(np.corrcoef(x, r[:, 1])[0, 1]) < 0.05
    assert abs(np.corrcoef(tracking, r[:, 0])[0, 1]) > 0.9  # the tracking patient does follow it
    active = np.abs(x) > 0  # share of time pushing ~ mean duration / (interval + duration) = 0.9 / 3.9
    assert active.mean() == pytest.approx(0.9 / 3.9, rel=0.2)


def test_fatigue_effort_decays_with_its_time_constant() -> None:
    cfg = Fatigue(time_constant_s=40.0, residual_effort=0.25)
    fat, fresh = _patient(cfg, mode=Mode.RESISTIVE), _patient(None, mode=Mode.RESISTIVE)
    n, every = round(200 / DT), 200
    ratio = []
    for k in range(n):
        a, b = fat.update(0.1, 0.0, 0.0, Mode.RESISTIVE), fresh.update(0.1, 0.0, 0.0, Mode.RESISTIVE)
        if k % every == 0 and k * DT > 0.2:  # after the muscle delay
            ratio.append((k * DT, a / b))
    t, e = np.array(ratio).T

    def model(t: np.ndarray, tau: float, r: float, d: float) -> np.ndarray:
        return r + (1 - r) * np.exp(-(t - d) / tau)

    (tau, r, d), _ = curve_fit(model, t, e, p0=(20.0, 0.5, 0.0))
    assert tau == pytest.approx(40.0, rel=1e-3) and r == pytest.approx(0.25, abs=1e-3)
    assert d == pytest.approx(0.12, abs=2e-3)  # the effort is the one decided a muscle delay earlier


@pytest.mark.parametrize("form", ["spastic", "clonus", "tremor", "bursts", "fatigue"])
def test_every_form_on_the_emulator_stays_within_max_torque(form: str) -> None:
    prof = with_patient_form(PROFILE, form)
    robot = build_robot(prof, 1, 5, DT, mode=Mode.COOPERATIVE)
    lim = robot.patient.pp.max_torque_nm
    noise = 4 * 1.5 * PROFILE.emulator.effort_noise_nm
    peak = 0.0
    for k in range(round(6.0 / DT)):  # the motor alternating +-8 N m at 2 Hz: fast stretches
        tau = 8.0 if (k * DT * 2) % 1 < 0.5 else -8.0
        s = physics_step(robot.plant, robot.patient, robot.sensors, tau, 0.2 * math.sin(k * DT), 2)
        peak = max(peak, abs(s.tau_a))
    assert 0.0 < peak <= lim + noise
    assert form == robot.patient.form.NAME


def _profile_with(tmp_path: Path, table: str) -> Path:
    p = tmp_path / "p.toml"
    src = Path(DEFAULT_PROFILE).read_text()
    p.write_text(src.replace("[emulator.sensors]", table + "\n[emulator.sensors]"))
    return p


@pytest.mark.parametrize(
    ("table", "expected"),
    [
        ('[emulator.patient]\nform = "spazz"\n', "emulator.patient: Input tag 'spazz'"),
        (
            '[emulator.patient]\nform = "spastic"\nreflex_delay_ms = 500.0\n',
            "emulator.patient.spastic.reflex_delay_ms: 500 is outside the allowed range [20, 100] ms",
        ),
        (
            '[emulator.patient]\nform = "clonus"\nfrequency_hz = 12.0\n',
            "emulator.patient.clonus.frequency_hz: 12 is outside the allowed range [5, 8] Hz",
        ),
        (
            '[emulator.patient]\nform = "bursts"\nmin_duration_s = 2.0\nmax_duration_s = 1.0\n',
            "emulator.patient.bursts.max_duration_s: 1 is outside the allowed range [2, 10] s",
        ),
    ],
)
def test_bad_form_or_parameter_is_one_line_naming_file_field_value_range(
    tmp_path: Path, table: str, expected: str
) -> None:
    path = _profile_with(tmp_path, table)
    with pytest.raises(ProfileError) as err:
        load_profile(path)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{path}: {expected}")


def test_form_from_the_profile_reaches_the_emulator(tmp_path: Path) -> None:
    prof = load_profile(_profile_with(tmp_path, '[emulator.patient]\nform = "tremor"\nfrequency_hz = 4.5\n'))
    robot = build_robot(prof, 1, 0, DT)
    assert robot.patient.form.NAME == "tremor" and prof.emulator.patient == Tremor(frequency_hz=4.5)
    with pytest.raises(ProfileError, match=r"^--patient-form: unknown form 'nope' \(one of tracking, "):
        with_patient_form(prof, "nope")


def test_emulator_cli_refuses_an_unknown_form_in_one_line() -> None:
    p = subprocess.run(
        [sys.executable, "-m", "firmware_sim", "--interface", "virtual", "--patient-form", "nope"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2
    assert "--patient-form: unknown form 'nope' (one of tracking, spastic, clonus" in p.stderr
    assert "Traceback" not in p.stderr


@pytest.mark.parametrize(
    ("form", "warns"),
    [("tracking", ""), ("spastic", "not a tremor"), ("tremor", "tremor-like")],
)
def test_identify_warns_when_the_passive_patient_was_not_relaxed(form: str, warns: str) -> None:
    from anklebot_hil.app.identify import identify_impedance

    r = identify_impedance(with_patient_form(PROFILE, form), 1, "passive", duration_s=12.0, seed=0)
    assert r.error == "" and r.foot_fit is not None
    if not warns:
        assert r.warning == "" and r.foot_fit.residual_share < 0.2
    else:
        assert r.warning.startswith("patient not relaxed during the passive trial") and warns in r.warning
        assert r.foot_fit.residual_share > 0.6
