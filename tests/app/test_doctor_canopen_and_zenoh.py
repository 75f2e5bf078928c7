"""doctor on a CANopen profile (scaling in rad / N m, PDO mapping and scaling against the EDS) and the
Zenoh config read as JSON5 (plain JSON, quoted keys, an unparsable file)."""

from __future__ import annotations

import shutil
from pathlib import Path

from anklebot_hil.app.doctor import Check, Host, Settings, load_settings, run_doctor, zenoh_endpoints
from anklebot_hil.app.doctor.canopen import check_canopen
from anklebot_hil.app.doctor.zenoh import check_zenoh
from anklebot_hil.device.resources import data_path

REPO = Path(__file__).resolve().parents[2]
CANOPEN = REPO / "device_profiles" / "anklebot_canopen.toml"


def _canopen_copy(tmp_path: Path, edit_drive_eds: dict[str, str] | None = None) -> Path:
    """The CANopen profile with its EDS files beside it (the loader prefers those); in the drive's EDS,
    the first ``DefaultValue=`` after each section header ``[SECTION]`` of ``edit_drive_eds`` is set."""
    prof = tmp_path / "canopen.toml"
    shutil.copy(CANOPEN, prof)
    for name in ("anklebot_drive.eds", "anklebot_force.eds"):
        shutil.copy(data_path(name), tmp_path / name)
    eds = tmp_path / "anklebot_drive.eds"
    text = eds.read_text()
    for section, value in (edit_drive_eds or {}).items():
        head, sep, tail = text.partition(f"[{section}]\n")
        assert sep, section
        before, key, rest = tail.partition("DefaultValue=")
        text = head + sep + before + key + value + rest[rest.index("\n") :]
    eds.write_text(text)
    return prof


def _canopen_checks(profile: Path) -> dict[str, Check]:
    return {c.name: c for c in check_canopen(Settings(profile=profile))}


def test_canopen_profile_scaling_in_rad_and_newton_metres() -> None:
    _, lines = run_doctor(None, profile=CANOPEN)  # this host: only the CANopen lines are asserted
    text = "\n".join(lines)
    # 2 pi / (4096 increments x 20) = 76.699 µrad; 250 mN m x 20 / 1000 = 0.005 N m; 2400 per mille = 12 N m
    assert (
        "[ OK ] CANopen drive scaling (node 1): 1 increment = 76.699 µrad at the joint (4096 increments/rev"
        " x gear 20 = 81920 per joint revolution); 1 per mille = 0.005 N m at the joint (rated 250 mN m x"
        " 20); max 2400 per mille = 12 N m"
    ) in text
    force = "[ OK ] CANopen force sensor scaling (node 2): 1 count = 0.001 N = 0.15 mN m at the 0.15 m lever"
    assert force in text
    assert "[ OK ] CANopen drive TPDO1 mapping: 0x6041, 0x6064, 0x6077 (8 bytes)" in text
    assert "[ OK ] CANopen drive RPDO1 mapping: 0x6040, 0x6071 (4 bytes)" in text
    assert "[ OK ] CANopen force TPDO1 mapping: 0x6130 sub 1, 0x6150 sub 1 (5 bytes)" in text
    assert "[ OK ] device profile: " in text and "(anklebot-canopen)" in text  # its own loader


def test_dbc_profile_has_no_canopen_checks() -> None:
    assert check_canopen(Settings()) == []  # the packaged DBC profile


def test_eds_without_torque_actual_in_the_tpdo_fails(tmp_path: Path) -> None:
    """The drive's EDS maps velocity actual where the daemon reads torque actual: named, exit 1."""
    checks = _canopen_checks(_canopen_copy(tmp_path, {"1A00sub3": "0x606C0020"}))
    c = checks["CANopen drive TPDO1 mapping"]
    assert (c.status, c.detail) == ("fail", "0x1A00 maps 0x6041, 0x6064, 0x606C: no torque actual 0x6077")
    assert checks["CANopen drive RPDO1 mapping"].status == "ok"


def test_eds_mapping_larger_than_the_bus_load_counts_fails(tmp_path: Path) -> None:
    """Modes of operation 0x6060 mapped into RPDO1 too: 5 bytes a cycle where the bus-load check counts 4."""
    prof = _canopen_copy(tmp_path, {"1600sub0": "3", "1600sub3": "0x60600008"})
    c = _canopen_checks(prof)["CANopen drive RPDO1 mapping"]
    assert (c.status, c.detail) == (
        "fail",
        "5 bytes mapped (0x6040, 0x6071, 0x6060), the bus-load check counts 4",
    )


def test_profile_scaling_that_differs_from_the_eds_fails(tmp_path: Path) -> None:
    """0x608F says 8192 increments per revolution, the profile 4096: doctor names both, exit 1."""
    prof = _canopen_copy(tmp_path, {"608Fsub1": "8192"})
    code, lines = run_doctor(None, profile=prof)
    line = next(ln for ln in lines if "CANopen drive scaling" in ln)
    assert line.startswith("[FAIL]")
    assert "increments per motor rev 4096 in the profile, 0x608F sub 1 = 8192 in the EDS" in line
    assert code == 1


ZENOH_JSON = '{"mode": "client", "connect": {"endpoints": ["tcp/127.0.0.1:7447"]}, "listen": {}}'


def test_plain_json_zenoh_config_is_read() -> None:
    """JSON is JSON5: quoted keys are read (a regex on ``mode:`` missed them and probed nothing)."""
    assert zenoh_endpoints(ZENOH_JSON) == ("client", ["tcp/127.0.0.1:7447"], [])
    probed: list[tuple[str, int]] = []

    def refuse(host: str, port: int) -> str:
        probed.append((host, port))
        return "Connection refused"

    s = Settings(zenoh_enabled=True, zenoh_config=Path("/etc/z.json"), log_dir=None)
    c = {x.name: x for x in check_zenoh(Host(read={"/etc/z.json": ZENOH_JSON}.get, tcp_connect=refuse), s)}
    assert probed == [("127.0.0.1", 7447)]
    assert c["Zenoh tcp/127.0.0.1:7447"].status == "fail"  # client mode: its router is down


def test_unparsable_zenoh_config_fails_in_one_line() -> None:
    s = Settings(zenoh_enabled=True, zenoh_config=Path("/etc/z.json5"), log_dir=None)
    (c,) = check_zenoh(Host(read={"/etc/z.json5": "{ mode: 'client', connect: { endpoints: [ }"}.get), s)
    assert c.status == "fail" and c.detail.startswith("config /etc/z.json5: not valid JSON5")


def test_config_naming_a_canopen_profile_loads_it_with_its_own_loader(tmp_path: Path) -> None:
    """A config whose profile is CANopen: the device-profile check passes (the profile loader, not a
    plain schema read refusing the [can.drive] keys) and [bus].bitrate unset takes the profile's."""
    prof = _canopen_copy(tmp_path)
    prof.write_text(prof.read_text().replace("bitrate = 1_000_000", "bitrate = 500_000", 1))
    cfg = tmp_path / "d.toml"
    cfg.write_text(f'profile = "{prof}"\n[bus]\ninterface = "virtual"\n[zenoh]\nenabled = false\n')
    s, check = load_settings(cfg)
    assert (s.bitrate, s.profile, s.channel, s.rate_hz) == (500_000, prof, "anklebot0", 2000.0)
    _, lines = run_doctor(cfg)
    assert f"[ OK ] device profile: {prof} (anklebot-canopen)" in lines
