"""report.md, Fig. 3/4-like PNGs and identified.toml for ``anklebot-hil identify``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from anklebot_hil.device.profile import Profile
from anklebot_hil.identification.plan import FrictionResult, ImpedanceResult, Protocol
from anklebot_hil.identification.profile_writer import IncompleteIdentification, identified_profile, to_toml


def _rel(a: float, b: float) -> str:
    return f"{100.0 * (a - b) / b:+.1f} %" if b else "-"


def friction_section(fr: FrictionResult, profile: Profile) -> list[str]:
    br = profile.robot.damping_nms_per_rad
    out = ["## Friction (Section 2.3, Eq. 5 ramps on the unloaded robot)", "", fr.theta_note + ".", ""]
    if fr.run.stopped:
        out.append(f"**Run aborted by a safety stop ({fr.run.stopped})**; log kept: {fr.run.mcap}")
    if fr.error:
        out.append(f"Fit failures: {fr.error} (no value written).")
    out += [
        "| parameter | paper method | direct LS | emulator truth | error (paper) | error (direct) |",
        "|---|---|---|---|---|---|",
    ]
    rows = (
        ("tau_s (N m)", "static_nm", "static_nm"),
        ("tau_c (N m)", "coulomb_nm", "coulomb_nm"),
        ("tau_v (N m s/rad)", "viscous_total_nms", "viscous_nms_per_rad"),
    )
    for label, key, tkey in rows:
        vals = []
        for est in (fr.paper, fr.direct):
            if est is None:
                vals.append(float("nan"))
            else:
                v = getattr(est, key)
                vals.append(v - br if key == "viscous_total_nms" else v)
        t = fr.truth[tkey]
        out.append(
            f"| {label} | {vals[0]:.4f} | {vals[1]:.4f} | {t:.4f} | {_rel(vals[0], t)} | {_rel(vals[1], t)} |"
        )
    out += [
        "",
        f"tau_v = c_v - B_r with the input profile's B_r = {br} N m s/rad (not separable on a ramp); "
        "delta taken from the input profile (below the encoder's velocity resolution).",
        "",
    ]
    return out


def impedance_section(results: list[ImpedanceResult]) -> list[str]:
    out = [
        "## Impedance (Section 2.3.1, Eq. 6; Table 2-like)",
        "",
        "I_hr kg m^2, B_hr N m s/rad, K_hr N m/rad = robot + foot. Foot side by filtered instrumental "
        "variables on the load cell (stick captures and the held command modelled), robot inertia from "
        "the robot-side fit, B_r from the input profile. Resistive 'effective' truth = foot + the "
        "simulated patient's delayed resistance (k_r + b_r s) e^{-s tau}, linearised: what the same fit "
        "returns for that impedance applied to the measured angle.",
        "",
        "| user | mode | param | identified | 95 % CI | truth (plant) | error | effective truth "
        "| error vs effective |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        if r.error:
            out.append(f"| {r.user} | {r.mode.name.lower()} | - | **failed: {r.error}** | | | | | |")
            continue
        for p in ("I_hr", "B_hr", "K_hr"):
            v, t = r.values[p], r.truth[p]
            eff = r.effective.get(p) if r.effective else None
            e_s = f"{eff:.4g}" if eff is not None else "-"
            e_err = _rel(v, eff) if eff is not None else "-"
            ci = r.ci95[p]
            ci_s = f"±{ci:.2g}" if np.isfinite(ci) else "n/a (< 4 segments of 4 s)"
            out.append(
                f"| {r.user} | {r.mode.name.lower()} | {p} | {v:.4g} | {ci_s} | {t:.4g} | "
                f"{_rel(v, t)} | {e_s} | {e_err} |"
            )
    out += [
        "",
        "Paper's closed-loop Eq. 6 fit of theta/tau_rand (shown in Fig. 4; distorted by the joint's "
        "stick-slip friction, so not used for the profile):",
        "",
        "| user | mode | I_hr | B_hr | K_hr | errors vs reference |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        if not r.closed_loop:
            out.append(
                f"| {r.user} | {r.mode.name.lower()} | failed: {r.closed_loop_error or r.error} | | | |"
            )
            continue
        ref = r.effective if r.effective else r.truth
        c = r.closed_loop
        errs = ", ".join(f"{p} {_rel(c[p], ref[p])}" for p in ("I_hr", "B_hr", "K_hr"))
        out.append(
            f"| {r.user} | {r.mode.name.lower()} | {c['I_hr']:.4g} | {c['B_hr']:.4g} "
            f"| {c['K_hr']:.4g} | {errs} |"
        )
    out += [
        "",
        "Robot-side least squares (I_r, c_v, tau_c from tau_r + tau_int while sliding) and the foot fit's "
        "stick captures (gamma ~ I_h x mean speed at capture):",
        "",
    ]
    for r in results:
        if r.robot is not None:
            foot = (
                f"; foot: {r.foot_fit.captures} stick captures, gamma {r.foot_fit.gamma:.2e} N m s"
                if r.foot_fit is not None
                else ""
            )
            out.append(
                f"- user {r.user} {r.mode.name.lower()}: I_r {r.robot.inertia:.4g} kg m^2, "
                f"c_v {r.robot.viscous_total:.3g} N m s/rad, tau_c {r.robot.coulomb:.3g} N m "
                f"({r.robot.n_samples} samples){foot}"
            )
    return out + [""]


def fig3(fr: FrictionResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for r in fr.ramps:
        v = np.gradient(r.theta, r.t)
        lab = f"h={r.slope:g} N m/s, dir {r.direction:+d}"
        axes[0].plot(r.t, v, lw=0.7, label=lab)
        axes[1].plot(r.t, r.tau, lw=0.7)
    axes[0].set_ylabel("velocity (rad/s)")
    axes[1].set_ylabel("motor torque (N m)")
    axes[1].set_xlabel("time from ramp start (s)")
    axes[0].legend(fontsize=7)
    fig.suptitle("Friction ramps (Eq. 5), cf. paper Fig. 3")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig4(results: list[ImpedanceResult], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in results if r.frf is not None and r.fit is not None]
    if not ok:
        return
    fig, axes = plt.subplots(4, len(ok), figsize=(4 * len(ok), 10.5), squeeze=False)
    for j, r in enumerate(ok):
        assert r.frf is not None and r.fit is not None
        sel = (r.frf.f > 0.3) & (r.frf.f < 100)
        f = r.frf.f[sel]
        yinv = 1.0 / r.frf.h[sel]
        model = 1.0 / r.fit.model(f)
        axes[0, j].loglog(f, np.abs(yinv), lw=0.8, label="measured")
        axes[0, j].loglog(f, np.abs(model), "r", lw=1.0, label="Eq. 6 fit")
        axes[1, j].semilogx(f, np.degrees(np.angle(yinv)), lw=0.8)
        axes[1, j].semilogx(f, np.degrees(np.angle(model)), "r", lw=1.0)
        axes[2, j].semilogx(f, r.frf.coherence[sel], lw=0.8)
        for a in axes[:3, j]:
            a.axvspan(*r.fit.band_hz, color="0.9")
        if r.foot_frf is not None and r.foot_fit is not None:
            ff = r.foot_frf.f[sel]
            s = 2j * np.pi * ff
            ft = r.foot_fit
            axes[3, j].loglog(ff, np.abs(1.0 / r.foot_frf.h[sel]), lw=0.8, label="load cell")
            axes[3, j].loglog(
                ff, np.abs(ft.inertia * s**2 + ft.damping * s + ft.stiffness), "r", lw=1.0, label="foot fit"
            )
            axes[3, j].legend(fontsize=7)
        axes[3, j].set_xlabel("Hz")
        axes[0, j].set_title(f"user {r.user} {r.mode.name.lower()}")
        axes[0, j].legend(fontsize=7)
    axes[0, 0].set_ylabel("|Y^-1| (N m/rad)")
    axes[1, 0].set_ylabel("phase (deg)")
    axes[2, 0].set_ylabel("coherence")
    axes[3, 0].set_ylabel("foot |Z_h| (N m/rad)")
    fig.suptitle("cf. paper Fig. 4: Y^-1 (shaded: fit band)\nbottom: the foot side, identified", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _named(proto: Protocol) -> str:
    if proto.users is None:
        return ""
    return f"; users identified: {', '.join(proto.users) or 'none'} (the others kept from the input)"


def write_outputs(proto: Protocol, profile: Profile, out_dir: Path, duration_s: float) -> dict[str, str]:
    """report.md, fig3.png, fig4.png and (when everything asked for was fitted) identified.toml; returns
    what was written, and under ``"not_written"`` why identified.toml was not."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, str] = {}
    lines = [
        "# Identification report",
        "",
        f"Profile in: `{profile.name}`{_named(proto)}. "
        f"Perturbation runs: {duration_s:g} s each (paper: 60 s). "
        f"Protocol wall time: {proto.wall_s:.0f} s.",
        "",
    ]
    fr = proto.friction
    if fr is not None:
        lines += friction_section(fr, profile)
        fig3(fr, out_dir / "fig3_friction.png")
        written["fig3"] = str(out_dir / "fig3_friction.png")
    lines += impedance_section(proto.impedance)
    lines += [
        f"- **warning**, user {r.user} {r.mode.name.lower()}: {r.warning}"
        for r in proto.impedance
        if r.warning
    ]
    fig4(
        [r for r in proto.impedance if r.user == proto.impedance[0].user] if proto.impedance else [],
        out_dir / "fig4_frf.png",
    )
    for s in proto.skipped:
        lines.append(f"- {s}")
    runs = ([fr.run] if fr else []) + [r.run for r in proto.impedance]
    lines += ["", "## Runs", "", "| run | safety stop | cleared | MCAP |", "|---|---|---|---|"]
    lines += [f"| {r.name} | {r.stopped or '-'} | {r.cleared} | {r.mcap} |" for r in runs]
    fric = None
    if fr is not None and fr.paper is not None:
        fric = {
            "static_nm": fr.paper.static_nm,
            "coulomb_nm": fr.paper.coulomb_nm,
            "viscous_total_nms": fr.paper.viscous_total_nms,
        }
    users: dict[str, dict[str, dict[str, float]]] = {}
    for r in proto.impedance:
        if r.values:
            users.setdefault(r.user, {})[r.mode.name.lower()] = r.values
    try:
        inertias = [r.robot.inertia for r in proto.impedance if r.robot is not None and r.values]
        requested = proto.users if proto.users is not None else sorted({r.user for r in proto.impedance})
        prof, prov = identified_profile(
            profile,
            fric,
            users,
            float(np.median(inertias)) if inertias else None,
            requested_users=requested,
            friction_requested=fr is not None,
        )
    except IncompleteIdentification as exc:
        written["not_written"] = str(exc)
        lines += ["", f"**identified.toml not written**: {exc}"]
    else:
        (out_dir / "identified.toml").write_text(to_toml(prof))
        written["profile"] = str(out_dir / "identified.toml")
        lines += ["", "## identified.toml provenance", "", "| field | source |", "|---|---|"]
        lines += [f"| {k} | {v} |" for k, v in prov.items()]
    (out_dir / "report.md").write_text("\n".join(lines) + "\n")
    written["report"] = str(out_dir / "report.md")
    return written
