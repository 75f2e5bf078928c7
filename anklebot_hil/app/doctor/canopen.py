"""The CANopen checks (``[can] protocol = "canopen"``): what one drive increment, one per mille of rated
torque and one force-sensor count mean at the joint, and the profile's scaling and PDO mapping against
the nodes' EDS files (read with the ``canopen`` package, as the daemon reads them at start-up).

CiA 402: position actual 0x6064 in increments of 0x608F (increments per motor revolution) through the
gear 0x6091; target/actual torque 0x6071/0x6077 in per mille of the motor's rated torque 0x6076.
CiA 404: the measuring value 0x6130 sub 1 in 10^-(0x6132 sub 1) of the unit 0x6131 sub 1.
"""

from __future__ import annotations

import math
from pathlib import Path

import canopen
from canopen.objectdictionary import ODVariable

from anklebot_hil.app.doctor.base import Check
from anklebot_hil.app.doctor.settings import Settings
from anklebot_hil.device.canopen_hardware import pdo_codec, pdo_mapping
from anklebot_hil.device.canopen_profile import CanopenSettings, canopen_schedule, eds_file
from anklebot_hil.device.profile import DEFAULT_PROFILE, Profile, ProfileError, load_profile

SI_NEWTON = 0x00210000  #: 0x6131 sub 1 (CiA 303-2 unit code 0x21, prefix 0)
FIX_EDS = "make [can.drive]/[can.force_sensor] of the profile and the node's EDS agree (docs/canopen.md)"
#: (name in the bus-load schedule, node, mapping object, objects the daemon reads or writes)
PDOS = (
    ("DRIVE_RPDO1", "drive", 0x1600, ((0x6040, 0, "controlword"), (0x6071, 0, "target torque"))),
    (
        "DRIVE_TPDO1",
        "drive",
        0x1A00,
        ((0x6041, 0, "statusword"), (0x6064, 0, "position actual"), (0x6077, 0, "torque actual")),
    ),
    ("FORCE_TPDO1", "force_sensor", 0x1A00, ((0x6130, 1, "AI process value"),)),
)


def _eds_value(od: canopen.ObjectDictionary, index: int, sub: int = 0) -> int | None:
    """The EDS default of an object (None if the EDS lacks it)."""
    try:
        obj = od[index]
        var = obj if isinstance(obj, ODVariable) else obj[sub]
    except KeyError:
        return None
    return None if var.default is None else int(var.default)


def _differs(what: str, profile_value: float, od: canopen.ObjectDictionary, index: int, sub: int) -> str:
    eds = _eds_value(od, index, sub)
    if eds is None or math.isclose(eds, profile_value):
        return ""
    return f"{what} {profile_value:g} in the profile, 0x{index:04X} sub {sub} = {eds} in the EDS"


def drive_scaling(profile: Profile, co: CanopenSettings, od: canopen.ObjectDictionary) -> Check:
    """One increment and one per mille at the joint; the profile's values against 0x608F/0x6091/0x6076/
    0x6072 of the drive's EDS."""
    d = co.drive
    per_rev = d.encoder_increments_per_rev * d.gear_ratio
    detail = (
        f"1 increment = {1e6 / d.increments_per_rad:.3f} µrad at the joint ({d.encoder_increments_per_rev} "
        f"increments/rev x gear {d.gear_ratio:g} = {per_rev:g} per joint revolution); 1 per mille = "
        f"{d.joint_nm_per_mille:.4g} N m at the joint (rated {d.rated_torque_mnm} mN m x {d.gear_ratio:g}); "
        f"max {d.max_torque_per_mille} per mille = {d.max_torque_per_mille * d.joint_nm_per_mille:.4g} N m"
    )
    motor_revs = _eds_value(od, 0x608F, 2) or 1
    shaft_revs = _eds_value(od, 0x6091, 2) or 1
    bad = [
        _differs("increments per motor rev", d.encoder_increments_per_rev * motor_revs, od, 0x608F, 1),
        _differs("gear ratio (motor revs)", d.gear_ratio * shaft_revs, od, 0x6091, 1),
        _differs("rated torque (mN m)", d.rated_torque_mnm, od, 0x6076, 0),
        _differs("max torque (per mille)", d.max_torque_per_mille, od, 0x6072, 0),
    ]
    bad = [b for b in bad if b]
    name = f"CANopen drive scaling (node {d.node_id})"
    if bad:
        return Check(name, "fail", f"{detail}; but {'; '.join(bad)}", FIX_EDS)
    return Check(name, "ok", detail)


def force_scaling(profile: Profile, co: CanopenSettings, od: canopen.ObjectDictionary) -> Check:
    """One force count in N and in N m at the load cell's lever; the profile against 0x6131/0x6132."""
    f, lever = co.force_sensor, profile.load_cell.lever_arm_m
    detail = (
        f"1 count = {f.newton_per_count:g} N = {f.newton_per_count * lever * 1e3:.4g} mN m at the "
        f"{lever:g} m lever; " + ("tared by SDO at start-up (0x6125)" if f.tare_at_start else "not tared")
    )
    bad = []
    digits = _eds_value(od, 0x6132, 1)
    if digits is not None and not math.isclose(10.0**-digits, f.newton_per_count):
        bad.append(f"newton_per_count {f.newton_per_count:g} in the profile, 0x6132 sub 1 = {digits} "
                   f"decimal digits ({10.0**-digits:g}) in the EDS")  # fmt: skip
    unit = _eds_value(od, 0x6131, 1)
    if unit is not None and unit != SI_NEWTON:
        bad.append(f"0x6131 sub 1 = 0x{unit:08X} in the EDS, not newton (0x{SI_NEWTON:08X})")
    name = f"CANopen force sensor scaling (node {f.node_id})"
    if bad:
        return Check(name, "fail", f"{detail}; but {'; '.join(bad)}", FIX_EDS)
    return Check(name, "ok", detail)


def pdo_checks(co: CanopenSettings, ods: dict[str, canopen.ObjectDictionary]) -> list[Check]:
    """Each PDO the daemon uses: the EDS maps the objects it needs, and its payload is the size the
    bus-load check counts (``canopen_schedule``)."""
    sizes = {e.name: e.dlc for e in canopen_schedule(co)}
    out = []
    for pdo, node, mapping, needed in PDOS:
        od = ods[node]
        who, which = pdo.split("_")
        name = f"CANopen {who.lower()} {which} mapping"
        try:
            st, keys = pdo_codec(od, pdo_mapping(od, mapping))
        except (KeyError, TypeError) as exc:
            out.append(Check(name, "fail", f"0x{mapping:04X} maps an object the EDS lacks ({exc})", FIX_EDS))
            continue
        mapped = ", ".join(f"0x{i:04X}" + (f" sub {s}" if s else "") for i, s in keys)
        missing = [f"{what} 0x{i:04X}" for i, s, what in needed if (i, s) not in keys]
        if missing:
            out.append(
                Check(name, "fail", f"0x{mapping:04X} maps {mapped}: no {', '.join(missing)}", FIX_EDS)
            )
        elif st.size != sizes[pdo]:
            why = f"{st.size} bytes mapped ({mapped}), the bus-load check counts {sizes[pdo]}"
            out.append(Check(name, "fail", why, "map what canopen_profile.canopen_schedule counts"))
        else:
            out.append(Check(name, "ok", f"{mapped} ({st.size} bytes), as the EDS defines"))
    return out


def check_canopen(s: Settings) -> list[Check]:
    """The CANopen checks of the profile the daemon would use (none for a DBC profile, or one that does
    not load: the device-profile check says why)."""
    path = s.profile or DEFAULT_PROFILE
    try:
        profile = load_profile(path)
    except (ProfileError, OSError):
        return []
    co = profile.can.canopen
    if profile.can.protocol != "canopen" or not isinstance(co, CanopenSettings):
        return []
    ods = {}
    for key in ("drive", "force_sensor"):
        node = getattr(co, key)
        f = eds_file(node, Path(path))
        try:
            ods[key] = canopen.import_od(str(f), node.node_id)
        except (OSError, ValueError, KeyError) as exc:
            return [Check(f"CANopen {key} EDS", "fail", f"{f}: cannot read ({exc})", FIX_EDS)]
    return [
        drive_scaling(profile, co, ods["drive"]),
        force_scaling(profile, co, ods["force_sensor"]),
    ] + pdo_checks(co, ods)
