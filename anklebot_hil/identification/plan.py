"""The identification protocol's steps that need no command line and no emulator: its constants, the
refusals before a run (range of motion, ramp slopes, impedance amplitude, latched flags), the results of
a run (:class:`Run`, :class:`FrictionResult`, :class:`ImpedanceResult`, :class:`Protocol`) and what is
read from their records (the Eq. 5 ramps, the passive trial's relaxed-patient warning, the emulator's
truth for the report). ``app/identify.py`` runs the sessions; ``identification/report.py`` writes them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.record import COL
from anklebot_hil.device.profile import Profile
from anklebot_hil.identification import foot_iv
from anklebot_hil.identification import frf as frfmod
from anklebot_hil.identification.foot_iv import fit_foot
from anklebot_hil.identification.friction import FrictionEstimate, Ramp
from anklebot_hil.identification.profile_writer import friction_identified
from anklebot_hil.identification.robot_side import RobotSide
from anklebot_hil.loop.daemon import Daemon

PAPER_THETA_MAX = 0.5236  # rad (30 deg), paper Section 2.3
SOFT_MARGIN = 0.05  # rad inside the soft range when that is smaller
DEFAULT_SLOPES = (1.0, 2.0)  # N m/s; each direction well under 60 s
AMPLITUDE = 7.7  # N m, paper Section 2.3.1
BANDWIDTH = 100.0  # Hz
KV, BV = 5.0, 0.0
FRICTION_EXP, IMPEDANCE_EXP = 90, 91  # experiment numbers in the record/log
Progress = Callable[[float, float], None]
MIN_FRF_DURATION_S = 8.0  # the shortest perturbation record the FRF fit accepts


class IdentifyError(ValueError):
    """A request refused before anything moved; the message says why."""


def theta_max_for(profile: Profile, requested: float | None = None) -> tuple[float, str]:
    """The ramp's end angle and a sentence saying where it came from."""
    rom = profile.range_of_motion
    if requested is not None and not (0.0 < requested < min(rom.hard_max_rad, -rom.hard_min_rad)):
        raise IdentifyError(
            f"theta_max {requested} rad outside the hard range ({rom.hard_min_rad}, {rom.hard_max_rad}) rad"
        )
    want = PAPER_THETA_MAX if requested is None else requested
    soft = min(rom.soft_max_rad, -rom.soft_min_rad) - SOFT_MARGIN
    if want > soft:
        return soft, (
            f"theta_max = {soft:.4f} rad: the profile's soft range "
            f"[{rom.soft_min_rad}, {rom.soft_max_rad}] rad "
            f"minus a {SOFT_MARGIN} rad margin (requested {want:.4f} rad); the supervisor stays on"
        )
    return want, f"theta_max = {want:.4f} rad" + (" (paper Section 2.3)" if requested is None else "")


def predicted_ramp_end(profile: Profile, slope: float, distance: float) -> tuple[float, float]:
    """(torque, velocity) when a ramp of ``slope`` has moved ``distance``.

    Nominal Eq. 4, inertia neglected."""
    f = profile.friction
    cv = f.viscous_nms_per_rad + profile.robot.damping_nms_per_rad
    tb = f.static_nm / slope
    # (h / 2cv)(t^2 - tb^2) - (tau_c / cv)(t - tb) = D
    a, b = slope / (2 * cv), -f.coulomb_nm / cv
    c = -(a * tb * tb + b * tb) - distance
    t = (-b + math.sqrt(b * b - 4 * a * c)) / (2 * a)
    return slope * t, (slope * t - f.coulomb_nm) / cv


def check_slopes(profile: Profile, slopes: list[float], theta_max: float) -> None:
    lim = profile.actuator.torque_limit_nm
    vlim = profile.range_of_motion.velocity_limit_rad_s
    if profile.friction.static_nm >= lim:
        raise IdentifyError(
            f"nominal static friction {profile.friction.static_nm} N m >= torque limit {lim} N m"
        )
    for h in slopes:
        if not (h > 0 and math.isfinite(h)):
            raise IdentifyError(f"ramp slope {h} N m/s must be > 0")
        tau, v = predicted_ramp_end(profile, h, 2 * theta_max)
        if tau >= lim:
            raise IdentifyError(
                f"ramp slope {h} N m/s too steep: torque limit {lim} N m reached before theta_max"
            )
        if v >= 0.8 * vlim:
            raise IdentifyError(
                f"ramp slope {h} N m/s too steep: predicted {v:.2f} rad/s at theta_max, over 80 % of the "
                f"velocity limit {vlim} rad/s"
            )


def check_impedance(profile: Profile, user: int | str, mode: str, amplitude: float) -> Mode:
    if str(user) not in profile.users:
        raise IdentifyError(
            f"unknown user {str(user)!r} (profile {profile.name!r} has {sorted(profile.users)})"
        )
    if mode not in ("passive", "resistive"):
        raise IdentifyError(
            f"mode {mode!r}: impedance identification runs passive or resistive (cooperative = their mean)"
        )
    lim = profile.actuator.torque_limit_nm
    if not (0 < amplitude <= lim):
        raise IdentifyError(f"perturbation amplitude {amplitude} N m must be in (0, torque limit {lim}] N m")
    return Mode.PASSIVE if mode == "passive" else Mode.RESISTIVE


def refuse_if_latched(latched: list[str]) -> None:
    if latched:
        raise IdentifyError(f"safety flags latched ({', '.join(latched)}): reset them before identifying")


@dataclass
class Run:
    name: str
    records: np.ndarray
    daemon: Daemon
    fw: object
    source: object
    mcap: str | None = None
    stopped: str = ""  # names of the stop-level flags that aborted the run ("" = none)
    cleared: bool = True
    wall_s: float = 0.0


@dataclass
class FrictionResult:
    paper: FrictionEstimate | None
    direct: FrictionEstimate | None
    ramps: list[Ramp]
    theta_max: float
    theta_note: str
    run: Run
    truth: dict[str, float]
    error: str = ""


def friction_schedule(slopes: list[float]) -> list[tuple[float, int]]:
    return [(h, d) for h in slopes for d in (1, -1)]


def ramps_from_records(records: np.ndarray, events: list, t0: float) -> list[Ramp]:
    t = records[:, COL["t_s"]] - t0
    out = []
    for ta, tb, h, d in events:
        sel = (t >= ta) & (t < tb)
        if sel.sum() < 10:
            continue
        out.append(
            Ramp(
                t[sel] - ta, records[sel, COL["theta_rad"]].copy(), records[sel, COL["tau_r_nm"]].copy(), h, d
            )
        )
    return out


@dataclass
class ImpedanceResult:
    user: str
    mode: Mode
    fit: frfmod.SecondOrderFit | None
    frf: frfmod.Frf | None
    values: dict[str, float]  # I_hr, B_hr, K_hr (robot + foot) identified
    ci95: dict[str, float]
    truth: dict[str, float]  # plant constants of robot + foot
    effective: dict[str, float] | None  # resistive: foot + linearised delayed patient resistance
    run: Run
    error: str = ""
    closed_loop: dict[str, float] = field(default_factory=dict)  # paper's Eq. 6 on theta/tau_rand
    closed_loop_error: str = ""
    foot_fit: foot_iv.FootFit | None = None
    foot_frf: frfmod.Frf | None = None  # theta / foot torque (Fig. 4)
    robot: RobotSide | None = None
    warning: str = ""  # passive: the fit's residuals say the patient was not relaxed


def relaxed_warning(foot: foot_iv.FootFit) -> str:
    """A passive trial's warning when the linear foot leaves more than
    :data:`~anklebot_hil.identification.foot_iv.RELAXED_RESIDUAL_MAX` of the torque unexplained: the
    patient was not relaxed (spasticity, tremor), and the passive impedance written is biased."""
    if not foot.residual_share > foot_iv.RELAXED_RESIDUAL_MAX:
        return ""
    lo, hi = foot_iv.TREMOR_BAND_HZ
    kind = (
        f"tremor-like: {foot.tremor_band_share:.0%} of it in {lo:g}-{hi:g} Hz"
        if foot.tremor_band_share > 0.5
        else "not a tremor: a stretch reflex (spasticity) or voluntary effort"
    )
    return (
        f"patient not relaxed during the passive trial: the fit leaves {foot.residual_share:.0%} of the "
        f"foot torque's variance unexplained (relaxed: <= {foot_iv.RELAXED_RESIDUAL_MAX:.0%}; {kind}); "
        "the passive impedance is biased"
    )


def impedance_truth(run: Run, mode: Mode) -> tuple[dict[str, float], dict[str, float] | None]:
    p = run.fw.params  # type: ignore[attr-defined]
    b_h, k_h = p.impedance[mode]
    truth = {"I_hr": p.total_inertia, "B_hr": p.robot_damping + b_h, "K_hr": k_h}
    return truth, ({} if mode == Mode.RESISTIVE else None)


def effective_fit(run: Run, mode: Mode, x: np.ndarray, theta: np.ndarray, fs: float) -> dict[str, float]:
    """Foot + the patient's delayed resistance ``(k_r + b_r s) e^{-s tau}`` (+ the robot's true I_r, B_r):
    the second-order model the foot fit itself returns for a foot that is exactly that, i.e.
    :func:`fit_foot` on the torque those true constants give for the measured angle (report only)."""
    fw = run.fw
    p = fw.params  # type: ignore[attr-defined]
    pat = fw.patient  # type: ignore[attr-defined]
    b_h, k_h = p.impedance[mode]
    a, v = foot_iv.derivatives(theta, fs)
    n = pat.delay_samples
    kr, br = pat.resist_stiffness_nm_rad, pat.pp.resist_damping_nms
    delayed = np.zeros_like(theta)
    delayed[n:] = kr * theta[:-n] + br * v[:-n] if n else kr * theta + br * v
    y_eff = p.foot_inertia * a + b_h * v + k_h * theta + delayed
    fit = fit_foot(x, theta, y_eff, fs, n_split=0)
    return {
        "I_hr": fit.inertia + p.robot_inertia,
        "B_hr": fit.damping + p.robot_damping,
        "K_hr": fit.stiffness,
    }


@dataclass
class Protocol:
    friction: FrictionResult | None = None
    impedance: list[ImpedanceResult] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    users: list[str] | None = None  # the users asked for (None: those in ``impedance``)


def friction_wanted(profile: Profile, requested: bool | None) -> bool:
    """Run the Eq. 5 ramps when asked (``True``) or, by default (``None``), when the profile's friction
    has not been identified yet."""
    return (not friction_identified(profile)) if requested is None else requested
