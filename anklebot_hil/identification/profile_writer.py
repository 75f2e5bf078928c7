"""identified.toml: a complete device profile (same pydantic schema) with the identified values. Pure.

Mapping (design notes): the fits give robot + foot totals; the profile stores the foot's part, so
``foot_inertia = I_hr(passive) - I_r`` with the robot-side fit's I_r (median over the runs; the
input profile's when none is given) and ``damping = B_hr - B_r`` with the input profile's B_r (not
separable from tau_v; stated per field in the provenance). The foot's inertia is a body constant: it
comes from the passive runs, where the relaxed foot is the plant; the resistive I_hr is an effective
value (the patient's delayed resistance, linearised, lowers it by ~10 %). The ramp's total viscous
term ``c_v = tau_v + B_r`` gives ``tau_v = c_v - B_r`` the same way. Cooperative = mean of passive and
resistive (paper Section 2.3.1; the profile's default when ``cooperative`` is unset).
"""

from __future__ import annotations

from anklebot_hil.device.profile import Profile


class IncompleteIdentification(ValueError):
    """Not every field the profile claims was fitted or explicitly taken from the input."""


def identified_profile(
    base: Profile,
    friction: dict[str, float] | None,
    users: dict[str, dict[str, dict[str, float]]],
    robot_inertia: float | None = None,
) -> tuple[Profile, dict[str, str]]:
    """(new profile, provenance ``field -> "identified" | "input profile: why"``).

    ``friction``: {static_nm, coulomb_nm, viscous_total_nms}; ``users``: user -> mode -> {I_hr, B_hr, K_hr}
    for "passive" and "resistive"; ``robot_inertia``: I_r from the robot-side fits (None: the input
    profile's). Raises :class:`IncompleteIdentification` naming what is missing.
    """
    missing = []
    if friction is None:
        missing.append("friction")
    for u in base.users:
        for mode in ("passive", "resistive"):
            if not users.get(u, {}).get(mode):
                missing.append(f"users.{u}.{mode}")
    if missing:
        raise IncompleteIdentification(
            "not identified: " + ", ".join(missing) + " (no identified.toml written)"
        )
    assert friction is not None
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
    d["friction"].update(
        static_nm=friction["static_nm"],
        coulomb_nm=min(friction["coulomb_nm"], friction["static_nm"]),
        viscous_nms_per_rad=max(friction["viscous_total_nms"] - br, 0.0),
    )
    for k in ("static_nm", "coulomb_nm", "viscous_nms_per_rad"):
        prov[f"friction.{k}"] = "identified (Eq. 5 ramps)"
    for u, modes in users.items():
        if u not in d["users"]:
            continue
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
    d["name"] = base.name + "-identified"
    d["description"] = f"{base.description} | impedances and friction identified (anklebot-hil identify)"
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
