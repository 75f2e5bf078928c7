"""Identification experiments (paper Section 2.3 Eq. 5 and Section 2.3.1 Eq. 6) through the lab's own stack.

Each run is a normal lockstep session: firmware emulator <-> CAN protocol <-> daemon (controller, safety
supervisor) with one MCAP log per run; the experiment is a :mod:`~anklebot_hil.loop.command_sources`
source the daemon consults after its controller. The fits (:mod:`anklebot_hil.identification`) only see
what the daemon sees (encoder angle, motor current, its own commands); the emulator's truth
(``Firmware.params``, the patient model) is read here only for the report's "truth" columns.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from anklebot_hil.core.experiments import Experiment, Segment
from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.record import COL
from anklebot_hil.core.trajectory import SineComponent
from anklebot_hil.device.profile import Profile
from anklebot_hil.identification import foot_iv
from anklebot_hil.identification import frf as frfmod
from anklebot_hil.identification.foot_iv import fit_foot
from anklebot_hil.identification.frf import FitFailed
from anklebot_hil.identification.friction import direct_estimate, paper_estimate
from anklebot_hil.identification.plan import (
    AMPLITUDE,
    BANDWIDTH,
    BV,
    DEFAULT_SLOPES,
    FRICTION_EXP,
    IMPEDANCE_EXP,
    KV,
    MIN_FRF_DURATION_S,
    FrictionResult,
    IdentifyError,
    ImpedanceResult,
    Progress,
    Protocol,
    Run,
    check_impedance,
    check_slopes,
    effective_fit,
    friction_schedule,
    friction_wanted,
    impedance_truth,
    ramps_from_records,
    refuse_if_latched,
    relaxed_warning,
    theta_max_for,
)
from anklebot_hil.identification.robot_side import robot_side_ls
from anklebot_hil.loop.clock import LockstepClock
from anklebot_hil.loop.command_sources import RandomTorque, TorqueRamps
from anklebot_hil.loop.daemon import Daemon

if TYPE_CHECKING:
    from firmware_sim.canopen_devices import CanopenEmulator
    from firmware_sim.firmware import Firmware


def run_session(
    profile: Profile,
    source: TorqueRamps | RandomTorque,
    *,
    user: int | str,
    mode: Mode,
    kv: float,
    duration_s: float,
    name: str,
    seed: int = 0,
    foot_attached: bool = True,
    log_dir: Path | None = None,
    progress: Progress | None = None,
    rate_hz: float = DEFAULT_RATE_HZ,
    faults: list[str] | None = None,
) -> Run:
    """One identification run in lockstep; a stop-level safety flag aborts it (ramp to zero, log kept)."""
    from anklebot_hil.app.session import Collector, virtual_buses
    from anklebot_hil.io.outputs import Outputs
    from anklebot_hil.safety import STOP_MASK
    from firmware_sim.faults import FaultPlan
    from firmware_sim.firmware import Firmware

    exp = Experiment(
        FRICTION_EXP if isinstance(source, TorqueRamps) else IMPEDANCE_EXP,
        name,
        (SineComponent(0.0, 0.25),),
        duration_s,
        (Segment(0.0, mode, kv, BV),),
    )
    from anklebot_hil.io.mcap_log import build_session_metadata

    ramps = isinstance(source, TorqueRamps)
    meta = build_session_metadata(
        profile,
        user=user,
        experiment=exp.number,
        device_id=f"identify-{name}",
        friction_feedforward=not ramps,  # the perturbation's Coulomb compensation; none on the ramps
        gravity_feedforward=profile.controller.gravity_feedforward and not ramps,
        extra={"identification": name, "foot_attached": str(foot_attached)},
    )
    outputs = Outputs(device_id=f"identify-{name}", log_dir=log_dir, metadata=meta)
    d_bus, f_bus, d_sim, f_sim, _ = virtual_buses()
    buses = (d_bus, f_bus, d_sim, f_sim)
    try:
        fw: Firmware | CanopenEmulator
        kw: dict[str, Any] = {"seed": seed, "rate_hz": rate_hz, "mode": mode, "foot_attached": foot_attached}
        if profile.can.protocol == "canopen":  # the same robot behind a CiA 402 drive + force sensor
            from firmware_sim.canopen_devices import CanopenEmulator

            fw = CanopenEmulator(
                profile, profile.can.canopen, user, f_bus, faults=FaultPlan.parse(faults or []), **kw
            )
        else:
            fw = Firmware(profile, user, f_bus, faults=FaultPlan.parse(faults or []), **kw)
        daemon = Daemon(
            profile,
            d_bus,
            rate_hz=rate_hz,
            sim_link=fw,
            experiment=exp,
            user=int(user),
            ring=outputs.ring,
            can_log=outputs.can,
            command_source=source,
        )
    except BaseException:
        outputs.close()
        for b in buses:
            b.shutdown()
        raise
    tick = getattr(fw, "poll", None) or fw.tick  # a CANopen emulator ticks on the daemon's SYNC
    try:
        refuse_if_latched(daemon.supervisor.flag_names(daemon.supervisor.latched))
        if profile.can.protocol == "canopen":  # NMT, SDO start-up, NMT start before the first cycle
            daemon.hw.configure_lockstep(tick)  # type: ignore[attr-defined]
    except BaseException:  # a latched flag, or a CANopen start-up error (one line): nothing is left open
        daemon.close()
        outputs.close()
        for b in buses:
            b.shutdown()
        raise
    outputs.attach(daemon)
    collector = Collector(outputs.ring)
    clock = LockstepClock(daemon.ts)
    n = int(round(duration_s * rate_hz))
    run = Run(name, np.zeros((0, 0)), daemon, fw, source)
    wall0 = time.perf_counter()
    ramp_left = -1
    try:
        for k in range(n + int(2 * rate_hz)):
            tick()
            t, late = clock.wait_next()
            daemon.cycle(t, late)
            if k % 1000 == 999:
                collector.drain()
                outputs.wait_caught_up(outputs.ring.capacity // 2)
                if progress is not None:
                    progress(min(t, duration_s), duration_s)
            if ramp_left < 0:
                flags = daemon.supervisor.decision.flags
                if flags & STOP_MASK:
                    run.stopped = ", ".join(daemon.supervisor.flag_names(flags & STOP_MASK))
                    daemon.begin_shutdown()
                    ramp_left = int(rate_hz * (daemon.supervisor.config.shutdown_ramp_s + 0.2))
                elif getattr(source, "done", False) or k >= n:
                    break
            else:
                ramp_left -= 1
                if ramp_left == 0 or daemon.shutdown_done:
                    break
        if run.stopped:  # torque is held at zero by the finished ramp; try to clear, as an operator would
            ok, _ = daemon.reset_faults()
            for _ in range(int(0.5 * rate_hz)):  # firmware-latched flags clear once the firmware has reset
                tick()
                t, late = clock.wait_next()
                daemon.cycle(t, late)
            run.cleared = ok and not daemon.supervisor.latched
        run.records = collector.records()
        if progress is not None:  # the run is over (a ramp schedule ends before its duration bound)
            progress(duration_s, duration_s)
    finally:
        run.wall_s = time.perf_counter() - wall0
        daemon.close()
        res = outputs.close()
        run.mcap = res.get("mcap")
        from anklebot_hil.evaluation.catalogue import (
            register_session,  # the session catalogue, beside the logs
        )

        if (why := register_session(run.mcap)) is not None:
            logging.getLogger("anklebot_hil").warning("%s", why)
        for b in (d_bus, f_bus, d_sim, f_sim):
            b.shutdown()
    return run


def identify_friction(
    profile: Profile,
    *,
    slopes: list[float] | None = None,
    theta_max: float | None = None,
    seed: int = 0,
    user: int | str = 1,
    log_dir: Path | None = None,
    progress: Progress | None = None,
) -> FrictionResult:
    """Eq. 5 ramps on the unloaded robot (open-loop torque mode), both directions, each slope."""
    slopes = list(DEFAULT_SLOPES if slopes is None else slopes)
    th_max, note = theta_max_for(profile, theta_max)
    check_slopes(profile, slopes, th_max)
    sched = friction_schedule(slopes)
    lim = profile.actuator.torque_limit_nm
    src = TorqueRamps(sched, th_max, lim * 0.95)
    dur = TorqueRamps.duration_bound(sched, lim, src.hold_s)
    run = run_session(
        profile,
        src,
        user=user,
        mode=Mode.PASSIVE,
        kv=0.0,
        duration_s=dur,
        name="friction",
        seed=seed,
        foot_attached=False,
        log_dir=log_dir,
        progress=progress,
    )
    p = run.fw.params  # type: ignore[attr-defined]
    truth = {
        "static_nm": p.static_friction,
        "coulomb_nm": p.coulomb_friction,
        "viscous_nms_per_rad": p.viscous_friction,
        "robot_damping": p.robot_damping,
    }
    ramps = ramps_from_records(run.records, src.events, run.daemon.exp_t0)
    res = FrictionResult(None, None, ramps, th_max, note, run, truth)
    if run.stopped:
        res.error = f"friction run aborted by a safety stop ({run.stopped})"
        return res
    cpr = profile.encoder.counts_per_rev
    errs = []
    for kind in ("paper", "direct"):
        fn = paper_estimate if kind == "paper" else direct_estimate
        try:
            setattr(res, kind, fn(ramps, cpr, profile.robot.inertia_kgm2))
        except FitFailed as exc:
            errs.append(f"{kind}: {exc}")
    res.error = "; ".join(errs)
    return res


def identify_impedance(
    profile: Profile,
    user: int | str,
    mode: str,
    *,
    coulomb_nm: float | None = None,
    viscous_nms: float | None = None,
    duration_s: float = 60.0,
    amplitude: float = AMPLITUDE,
    seed: int = 0,
    log_dir: Path | None = None,
    progress: Progress | None = None,
    faults: list[str] | None = None,
) -> ImpedanceResult:
    """Random torque perturbation at theta_ref = 0 (K_v 5, B_v 0, gravity + Coulomb compensated), Eq. 6 fit.

    Departure from the paper (which fits Eq. 6 to theta/tau_rand): with the emulator's Eq. 4 friction
    (tau_s ~ tau_c ~ half the perturbation's peak) the joint sticks and slips at every velocity reversal
    and the closed-loop fit is off by tens of percent even with friction compensation (measured; kept in
    the report and Fig. 4). The identified values therefore come from the two sides of the AFO load
    cell: the foot side (no friction there) by filtered instrumental variables on ``-tau_lc`` with
    tau_rand as the instrument (:mod:`~anklebot_hil.identification.foot_iv`: stick-capture impulses and
    the held command modelled), and the robot's inertia from the robot-side equation by least squares;
    I_hr = both inertias, B_hr = foot damping + the input profile's B_r, K_hr = foot stiffness.

    ``coulomb_nm``/``viscous_nms``: the (identified) friction used for compensation and, for the viscous
    part (left uncompensated), subtracted from the fitted damping; default: the profile's.
    """
    m = check_impedance(profile, user, mode, amplitude)
    if duration_s < MIN_FRF_DURATION_S:
        raise IdentifyError(
            f"duration {duration_s} s too short for the FRF (need >= {MIN_FRF_DURATION_S:g} s)"
        )
    fc = profile.friction.coulomb_nm if coulomb_nm is None else coulomb_nm
    fv = profile.friction.viscous_nms_per_rad if viscous_nms is None else viscous_nms
    fs = DEFAULT_RATE_HZ  # run_session's rate
    rate_limit = 0.5 * profile.actuator.torque_rate_limit_nm_per_s
    u = frfmod.random_perturbation(
        duration_s, fs, amplitude, BANDWIDTH, seed + 1000 * int(user) + int(m), rate_limit
    )
    src = RandomTorque(u, fs, fc)
    run = run_session(
        profile,
        src,
        user=user,
        mode=m,
        kv=KV,
        duration_s=duration_s,
        name=f"user{user}-{mode}",
        seed=seed,
        log_dir=log_dir,
        progress=progress,
    )
    truth, effective = impedance_truth(run, m)
    res = ImpedanceResult(str(user), m, None, None, {}, {}, truth, effective, run)
    if run.stopped:
        res.error = f"run aborted by a safety stop ({run.stopped})"
        return res
    rec = run.records
    te = rec[:, COL["t_s"]] - run.daemon.exp_t0
    k = np.round(te * fs).astype(int)
    sel = (k >= int(0.5 * fs)) & (k < len(u))
    x, y = u[k[sel]], rec[sel, COL["theta_rad"]]
    tau_lc, tau_r = rec[sel, COL["tau_lc_nm"]], rec[sel, COL["tau_r_nm"]]
    try:
        # paper's Eq. 6 on the closed loop (kept for Fig. 4; the joint friction distorts it)
        frf, fit = frfmod.identify_eq6(x, y, fs, delay_s=0.5 / fs)
        res.frf, res.fit = frf, fit
        res.closed_loop = {"I_hr": fit.inertia, "B_hr": fit.damping - BV - fv, "K_hr": fit.stiffness - KV}
    except FitFailed as exc:
        res.closed_loop_error = str(exc)
    try:
        robot = robot_side_ls(y, tau_r, tau_lc, fs)
        foot = fit_foot(x, y, -tau_lc, fs, robot=(robot.inertia, robot.viscous_total))
    except FitFailed as exc:
        res.error = str(exc)
        return res
    res.foot_fit, res.robot = foot, robot
    if m == Mode.PASSIVE:
        res.warning = relaxed_warning(foot)
    # for Fig. 4: the foot's theta / torque through the instrument, stick-capture impulses taken out
    corrected = -tau_lc - foot.gamma * foot_iv.capture_impulses(y, fs)
    res.foot_frf = frfmod.instrumented_ratio(x, y, corrected, fs)
    br = profile.robot.damping_nms_per_rad
    res.values = {"I_hr": foot.inertia + robot.inertia, "B_hr": foot.damping + br, "K_hr": foot.stiffness}
    res.ci95 = {
        "I_hr": foot.ci95.get("inertia", float("nan")),
        "B_hr": foot.ci95.get("damping", float("nan")),
        "K_hr": foot.ci95.get("stiffness", float("nan")),
    }
    if effective is not None:
        effective.update(effective_fit(run, m, x, y, fs))
    return res


def identify_all(
    profile: Profile,
    out_dir: Path,
    *,
    users: list[str] | None = None,
    duration_s: float = 60.0,
    seed: int = 0,
    slopes: list[float] | None = None,
    friction: bool | None = None,
    progress: Callable[[str, float, float], None] | None = None,
) -> Protocol:
    """Friction (see :func:`friction_wanted`), then each named user (default: all) x passive, resistive;
    a stop that does not clear ends the protocol. The users not named are kept from ``profile``."""
    users = sorted(profile.users) if users is None else [str(u) for u in users]
    for u in users:
        check_impedance(profile, u, "passive", AMPLITUDE)
    logs = out_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    proto = Protocol(users=users)

    def prog(name: str) -> Progress | None:
        return None if progress is None else (lambda t, total: progress(name, t, total))

    halted, fc, fv = False, None, None
    if friction_wanted(profile, friction):
        fr = identify_friction(profile, slopes=slopes, seed=seed, log_dir=logs, progress=prog("friction"))
        proto.friction = fr
        halted = bool(fr.run.stopped) and not fr.run.cleared
        fc = fr.paper.coulomb_nm if fr.paper else None
        fv = fr.paper.viscous_total_nms - profile.robot.damping_nms_per_rad if fr.paper else None
    for u in users:
        for mode in ("passive", "resistive"):
            name = f"user{u}-{mode}"
            if halted:
                proto.skipped.append(f"{name}: skipped, an earlier safety stop did not clear")
                continue
            r = identify_impedance(
                profile,
                u,
                mode,
                coulomb_nm=fc,
                viscous_nms=fv,
                duration_s=duration_s,
                seed=seed,
                log_dir=logs,
                progress=prog(name),
            )
            proto.impedance.append(r)
            if r.run.stopped and not r.run.cleared:
                halted = True
    proto.wall_s = time.perf_counter() - t0
    return proto
