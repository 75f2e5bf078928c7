"""identified.toml: a complete device profile (same pydantic schema) with the identified values. Pure.

Mapping (design notes): Eq. 6 gives robot + foot totals; the profile stores the foot's part, so
``foot_inertia = I_hr - I_r`` and ``damping = B_hr - B_r`` with the input profile's robot constants
(not separable from one FRF; stated per field in the provenance). The ramp's total viscous term
``c_v = tau_v + B_r`` gives ``tau_v = c_v - B_r`` the same way. Cooperative = mean of passive and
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
) -> tuple[Profile, dict[str, str]]:
    """(new profile, provenance ``field -> "identified" | "input profile: why"``).

    ``friction``: {static_nm, coulomb_nm, viscous_total_nms}; ``users``: user -> mode -> {I_hr, B_hr, K_hr}
    for "passive" and "resistive". Raises :class:`IncompleteIdentification` naming what is missing.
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
    ir, br = base.robot.inertia_kgm2, base.robot.damping_nms_per_rad
    prov: dict[str, str] = {
        "robot.inertia_kgm2": "input profile (I_r not separable from I_hr)",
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
        inertias = [modes[m]["I_hr"] for m in ("passive", "resistive")]
        du["foot_inertia_kgm2"] = max(sum(inertias) / 2.0 - ir, 1e-6)
        prov[f"users.{u}.foot_inertia_kgm2"] = "identified (mean I_hr of passive, resistive) - input I_r"
        for m in ("passive", "resistive"):
            du[m] = {
                "damping_nms_per_rad": max(modes[m]["B_hr"] - br, 0.0),
                "stiffness_nm_per_rad": modes[m]["K_hr"],
            }
            prov[f"users.{u}.{m}"] = "identified (Eq. 6 fit); damping = B_hr - input B_r"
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

    return tomli_w.dumps(clean(profile.model_dump(exclude={"source"})))  # type: ignore[arg-type]
