"""identified.toml: a complete device profile (same pydantic schema) with the identified values. Pure.

Mapping (design notes): the fits give robot + foot totals; the profile stores the foot's part, so
``foot_inertia = I_hr(passive) - I_r`` with the robot-side fit's I_r (median over the runs; the
input profile's when none is given) and ``damping = B_hr - B_r`` with the input profile's B_r (not
separable from tau_v; stated per field in the provenance). The foot's inertia is a body constant: it
comes from the passive runs, where the relaxed foot is the plant; the resistive I_hr is an effective
value (the patient's delayed resistance, linearised, lowers it by ~10 %). The ramp's total viscous
term ``c_v = tau_v + B_r`` gives ``tau_v = c_v - B_r`` the same way. Cooperative = mean of passive and
resistive (paper Section 2.3.1; the profile's default when ``cooperative`` is unset).

Only what was asked is replaced: the users not named and (when not re-identified) the friction are
kept from the input profile, and the provenance says so per field. The description carries
:data:`FRICTION_MARK` once friction has been identified, so a later ``identify`` of one user into that
profile knows not to repeat the ramps.
"""

from __future__ import annotations

from anklebot_hil.device.profile import Profile

FRICTION_MARK = "friction identified (anklebot-hil identify)"
KEPT = "kept from the input profile"


class IncompleteIdentification(ValueError):
    """Something that was asked for (friction, a named user's mode) was not fitted."""


def friction_identified(profile: Profile) -> bool:
    """Whether the profile's friction came from ``identify`` (its description says so)."""
    return FRICTION_MARK in profile.description


def identified_profile(
    base: Profile,
    friction: dict[str, float] | None,
    users: dict[str, dict[str, dict[str, float]]],
    robot_inertia: float | None = None,
    *,
    requested_users: list[str] | None = None,
    friction_requested: bool = True,
) -> tuple[Profile, dict[str, str]]:
    """(new profile, provenance ``field -> "identified ..." | "kept from the input profile ..."``).

    ``friction``: {static_nm, coulomb_nm, viscous_total_nms}; ``users``: user -> mode -> {I_hr, B_hr, K_hr}
    for "passive" and "resistive"; ``robot_inertia``: I_r from the robot-side fits (None: the input
    profile's). ``requested_users`` (default: all of the profile's) must all be fitted, and the friction
    when ``friction_requested``; the others are kept from ``base``. Raises
    :class:`IncompleteIdentification` naming what is missing.
    """
    wanted = sorted(base.users) if requested_users is None else [str(u) for u in requested_users]
    missing = ["friction"] if friction_requested and friction is None else []
    for u in wanted:
        for mode in ("passive", "resistive"):
            if not users.get(u, {}).get(mode):
                missing.append(f"users.{u}.{mode}")
    if missing:
        raise IncompleteIdentification("not identified: " + ", ".join(missing))
    d = base.model_dump(exclude={"source"})
    br = base.robot.damping_nms_per_rad
    if robot_inertia is not None and robot_inertia > 0:
        ir = robot_inertia
        d["robot"]["inertia_kgm2"] = ir
        ir_src = "identified (robot-side fit of the perturbation runs, median)"
    else:
        ir = base.robot.inertia_kgm2
        ir_src = "input profile (no robot-side fit)"
    prov: dict[str, str] = {
        "robot.inertia_kgm2": ir_src,
        "robot.damping_nms_per_rad": "input profile (B_r not separable from B_hr / tau_v)",
        "friction.stiction_velocity_rad_s": "input profile (below the encoder's velocity resolution)",
        "gravity": "input profile",
    }
    if friction is not None and friction_requested:
        d["friction"].update(
            static_nm=friction["static_nm"],
            coulomb_nm=min(friction["coulomb_nm"], friction["static_nm"]),
            viscous_nms_per_rad=max(friction["viscous_total_nms"] - br, 0.0),
        )
        fric_src = "identified (Eq. 5 ramps)"
    else:
        fric_src = KEPT + (" (identified earlier)" if friction_identified(base) else " (not re-identified)")
    for k in ("static_nm", "coulomb_nm", "viscous_nms_per_rad"):
        prov[f"friction.{k}"] = fric_src
    for u in sorted(base.users):
        if u not in wanted:
            prov[f"users.{u}.*"] = KEPT + " (user not named)"
            continue
        modes = users[u]
        du = d["users"][u]
        du["foot_inertia_kgm2"] = max(modes["passive"]["I_hr"] - ir, 1e-6)
        prov[f"users.{u}.foot_inertia_kgm2"] = "identified (passive I_hr - I_r)"
        for m in ("passive", "resistive"):
            du[m] = {
                "damping_nms_per_rad": max(modes[m]["B_hr"] - br, 0.0),
                "stiffness_nm_per_rad": modes[m]["K_hr"],
            }
            prov[f"users.{u}.{m}"] = "identified (load-cell fit); damping = B_hr - input B_r"
        du["cooperative"] = None
        prov[f"users.{u}.cooperative"] = "mean of passive and resistive (paper)"
        prov[f"users.{u}.mass_kg, com_m"] = "input profile"
    if not base.name.endswith("-identified"):
        d["name"] = base.name + "-identified"
    desc = base.description
    note = f"users {', '.join(wanted)} identified (anklebot-hil identify)"
    if friction is not None and friction_requested and not friction_identified(base):
        note += f"; {FRICTION_MARK}"
    d["description"] = f"{desc} | {note}" if desc else note
    return Profile.model_validate(d), prov


def to_toml(profile: Profile) -> str:
    """TOML text of a profile (None fields omitted); loads back with ``load_profile``."""
    import tomli_w

    def clean(x: object) -> object:
        if isinstance(x, dict):
            return {str(k): clean(v) for k, v in x.items() if v is not None}
        return x

    d = profile.model_dump(exclude={"source"})
    if d["emulator"]["patient"] == {"form": "tracking"}:  # the default form: no table, as before forms
        del d["emulator"]["patient"]
    return tomli_w.dumps(clean(d))  # type: ignore[arg-type]
