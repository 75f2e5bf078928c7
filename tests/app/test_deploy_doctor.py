"""doctor checks over a faked host (/sys, /proc, ip -json, sockets)."""

from __future__ import annotations

import dataclasses
import errno
import json
import resource
from pathlib import Path

import pytest

from anklebot_hil.app import doctor
from anklebot_hil.app.doctor import Host, Settings, run_checks, run_doctor, zenoh_endpoints

REPO = Path(__file__).resolve().parents[2]

CAN0_IP_JSON = [
    {
        "ifname": "can0",
        "qdisc": "pfifo_fast",
        "txqlen": 32,
        "linkinfo": {
            "info_kind": "can",
            "info_data": {
                "ctrlmode": [],
                "state": "ERROR-ACTIVE",
                "restart_ms": 100,
                "bittiming": {"bitrate": 1000000, "sample_point": "0.875"},
            },
        },
    }
]


def fake_host(files: dict[str, str] | None = None, ip: object = CAN0_IP_JSON, **kw) -> Host:
    """A healthy lab PC by default; override files / callables per test."""
    fs = {
        "/sys/class/net/can0": "",
        "/sys/class/net/can0/type": "280",
        "/sys/class/net/can0/flags": "0x40081",
        "/sys/class/net/can0/tx_queue_len": "32",
        "/proc/sys/net/core/rmem_default": "1048576",
        "/proc/sys/net/core/rmem_max": "8388608",
        "/proc/sys/kernel/sched_rt_runtime_us": "950000",
        "/proc/self/status": "CapEff:\t0000000000804000\n",
        "/sys/kernel/realtime": "1",
        "/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor": "performance",
        "/sys/devices/system/cpu/isolated": "3",
        "/var/lib/anklebot-hil": "",
    }
    fs.update(files or {})
    fs = {k: v for k, v in fs.items() if v is not None}

    def run(cmd):
        if cmd[:2] == ["ip", "-details"] and ip is not None:
            return 0, json.dumps(ip)
        return 1, ""

    defaults = dict(
        read=lambda p: fs.get(p),
        run=run,
        exists=lambda p: p in fs,
        is_dir=lambda p: fs.get(p) == "",  # "" marks a directory in the fake file system
        glob=lambda pat: [k.lstrip("/") for k in fs if k.endswith("scaling_governor")],
        af_can=lambda: None,
        getrlimit=lambda r: (
            (resource.RLIM_INFINITY, resource.RLIM_INFINITY) if r == resource.RLIMIT_MEMLOCK else (90, 90)
        ),
        probe_fifo=lambda: (True, "SCHED_FIFO 1 permitted"),
        uname_version=lambda: "#1 SMP PREEMPT_RT Debian 6.1.0-rt",
        clock_res_ns=lambda: 1.0,
        sleep_overshoot_us=lambda: [10.0] * 99 + [40.0],
        tcp_connect=lambda h, p: None,
        writable=lambda p: None,
        disk_free=lambda p: 500 * 2**30,
        affinity=lambda: {2, 3},
    )
    defaults.update(kw)
    return Host(**defaults)


LAB = Settings(
    interface="socketcan",
    channel="can0",
    bitrate=1_000_000,
    cpu=3,
    zenoh_enabled=False,
    log_dir=Path("/var/lib/anklebot-hil"),
    source="lab.toml",
)


def by_name(checks):
    return {c.name: c for c in checks}


def test_healthy_lab_pc_is_all_ok():
    checks = run_checks(LAB, fake_host())
    bad = [c for c in checks if c.status != "ok"]
    assert bad == [], bad


def test_no_socketcan_kernel_is_reported_clearly():
    h = fake_host(af_can=lambda: OSError(errno.EAFNOSUPPORT, "Address family not supported by protocol"))
    c = by_name(run_checks(LAB, h))["SocketCAN (python-can socketcan)"]
    assert c.status == "fail"
    assert "kernel has no SocketCAN" in c.detail and "EAFNOSUPPORT" in c.detail
    assert "run-in-vcan-vm" in c.fix


def test_virtual_bus_needs_no_socketcan():
    s = Settings(interface="virtual", channel="anklebot0", zenoh_enabled=False)
    checks = run_checks(s, fake_host(af_can=lambda: OSError(errno.EAFNOSUPPORT, "x")))
    assert all(c.status != "fail" for c in checks)
    assert not any(c.name.startswith("CAN interface") for c in checks)


def test_missing_and_down_interface():
    c = by_name(run_checks(LAB, fake_host({"/sys/class/net/can0": None})))["CAN interface can0"]
    assert c.status == "fail" and "does not exist" in c.detail
    c = by_name(run_checks(LAB, fake_host({"/sys/class/net/can0/flags": "0x40080"})))["CAN interface can0"]
    assert c.status == "fail" and "DOWN" in c.detail and "bitrate 1000000" in c.fix


def test_wrong_bitrate_bus_off_and_no_restart():
    ip = json.loads(json.dumps(CAN0_IP_JSON))
    info = ip[0]["linkinfo"]["info_data"]
    info["bittiming"]["bitrate"] = 500000
    info["state"] = "BUS-OFF"
    info["restart_ms"] = 0
    checks = by_name(run_checks(LAB, fake_host(ip=ip)))
    assert checks["can0 bit rate"].status == "fail" and "500000" in checks["can0 bit rate"].detail
    assert checks["can0 controller state"].status == "fail"
    assert checks["can0 bus-off recovery"].status == "warn"


def test_txqueuelen_too_short():
    c = by_name(run_checks(LAB, fake_host({"/sys/class/net/can0/tx_queue_len": "10"})))["can0 txqueuelen"]
    assert c.status == "warn" and "ENOBUFS" in c.detail


def test_vcan_has_no_bit_timing():
    s = Settings(channel="vcan0", bitrate=1_000_000, zenoh_enabled=False)
    files = {
        "/sys/class/net/vcan0": "",
        "/sys/class/net/vcan0/type": "280",
        "/sys/class/net/vcan0/flags": "0x40081",
        "/sys/class/net/vcan0/tx_queue_len": "1000",
    }
    ip = [{"ifname": "vcan0", "qdisc": "noqueue", "linkinfo": {"info_kind": "vcan"}}]
    checks = by_name(run_checks(s, fake_host(files, ip=ip)))
    assert checks["vcan0 bit rate"].status == "ok"
    assert checks["vcan0 txqueuelen"].status == "ok"


def test_small_receive_buffers_warn():
    h = fake_host({"/proc/sys/net/core/rmem_default": "212992", "/proc/sys/net/core/rmem_max": "212992"})
    c = by_name(run_checks(LAB, h))["socket receive buffers"]
    assert c.status == "warn" and "sysctl" in c.fix and "silently" in c.fix


def test_rt_permissions_warn_not_fail():
    h = fake_host(
        probe_fifo=lambda: (False, "EPERM: Operation not permitted"),
        getrlimit=lambda r: (65536, 65536) if r == resource.RLIMIT_MEMLOCK else (0, 0),
        files={"/proc/self/status": "CapEff:\t0000000000000000\n"},
    )
    checks = by_name(run_checks(LAB, h))
    assert checks["SCHED_FIFO"].status == "warn" and "LimitRTPRIO" in checks["SCHED_FIFO"].fix
    assert checks["memory lock limit"].status == "warn"


def test_governor_preempt_timers_cpu():
    h = fake_host(
        {
            "/sys/devices/system/cpu/cpu0/cpufreq/scaling_governor": "powersave",
            "/sys/kernel/realtime": None,
            "/sys/devices/system/cpu/isolated": "",
        },
        uname_version=lambda: "#1 SMP PREEMPT_DYNAMIC Debian",
        sleep_overshoot_us=lambda: [50.0] * 90 + [400.0] * 10,
    )
    checks = by_name(run_checks(LAB, h))
    assert checks["CPU frequency governor"].status == "warn"
    assert checks["kernel preemption"].status == "warn" and "PREEMPT_RT" in checks["kernel preemption"].fix
    assert checks["timer resolution"].status == "warn"
    assert checks["loop CPU"].status == "warn" and "isolcpus=3" in checks["loop CPU"].fix
    checks = by_name(run_checks(LAB, fake_host(affinity=lambda: {0, 1})))
    assert checks["loop CPU"].status == "fail"


def test_log_dir_checks():
    denied = fake_host(writable=lambda p: "Permission denied")
    assert by_name(run_checks(LAB, denied))["log directory"].status == "fail"
    assert by_name(run_checks(LAB, fake_host(disk_free=lambda p: 2**20)))["log directory"].status == "fail"


def test_log_dir_that_is_a_file_is_said_so():
    """A file where [log].dir should be: doctor says so and does not advise chown."""
    afile = fake_host({"/var/lib/anklebot-hil": "not a directory\n"}, writable=lambda p: "Not a directory")
    c = by_name(run_checks(LAB, afile))["log directory"]
    assert (c.status, c.detail) == ("fail", "/var/lib/anklebot-hil is a file, not a directory")
    assert "chown" not in c.fix and "[log].dir" in c.fix
    under = dataclasses.replace(LAB, log_dir=Path("/var/lib/anklebot-hil/logs"))
    c = by_name(run_checks(under, afile))["log directory"]
    assert c.status == "fail" and "a parent (/var/lib/anklebot-hil) is a file, not a directory" in c.detail


def test_doctor_on_a_real_log_dir_file(tmp_path):
    afile = tmp_path / "logs"
    afile.write_text("x")
    cfg = tmp_path / "daemon.toml"
    cfg.write_text(f'[bus]\ninterface = "virtual"\n[zenoh]\nenabled = false\n[log]\ndir = "{afile}"\n')
    code, lines = run_doctor(cfg)
    i = lines.index(f"[FAIL] log directory: {afile} is a file, not a directory")
    assert code != 0 and "chown" not in lines[i + 1], lines


ZENOH_JSON5 = """
// comment with "tcp/10.0.0.1:1" that must be ignored
{
  mode: "client",
  connect: { endpoints: [ "tcp/127.0.0.1:7447", "tls/lab-router.example:7447", /* "tcp/[::1]:9" */ ] },
  listen: { endpoints: ["tcp/127.0.0.1:7448"] },
}
"""


def test_zenoh_endpoint_parsing():
    mode, connect, listen = zenoh_endpoints(ZENOH_JSON5)
    assert mode == "client"
    assert connect == ["tcp/127.0.0.1:7447", "tls/lab-router.example:7447"]
    assert listen == ["tcp/127.0.0.1:7448"]


def test_zenoh_probes_only_loopback(tmp_path):
    probed: list[tuple[str, int]] = []

    def connect(host, port):
        probed.append((host, port))
        return "Connection refused"

    s = Settings(channel="can0", zenoh_enabled=True, zenoh_config=Path("/etc/z.json5"), log_dir=None)
    checks = by_name(run_checks(s, fake_host({"/etc/z.json5": ZENOH_JSON5}, tcp_connect=connect)))
    assert probed == [("127.0.0.1", 7447)]  # never the lab router
    assert checks["Zenoh tcp/127.0.0.1:7447"].status == "fail"  # client mode needs its router
    assert "not probed" in checks["Zenoh tls/lab-router.example:7447"].detail


def test_lab_zenoh_config_is_never_probed_off_host():
    path = REPO / "deploy" / "zenoh-lab.json5"
    if not path.exists():
        pytest.skip("deploy/zenoh-lab.json5 not there")
    probed = []
    s = Settings(zenoh_enabled=True, zenoh_config=path, log_dir=None)
    run_checks(s, fake_host({str(path): path.read_text()}, tcp_connect=lambda h, p: probed.append(h)))
    assert all(doctor.is_loopback(h) for h in probed)


def test_run_doctor_with_example_config_and_exit_code():
    zpath = REPO / "deploy" / "zenoh-lab.json5"
    zfiles = {str(zpath): zpath.read_text()} if zpath.exists() else {}
    zfiles[str(REPO / "deploy" / "anklebot.toml")] = (REPO / "device_profiles" / "anklebot.toml").read_text()
    code, lines = run_doctor(REPO / "deploy" / "daemon.toml", fake_host(zfiles))
    assert lines[0].startswith("anklebot-hil doctor")
    assert any("config: " in ln and "[ OK ]" in ln for ln in lines)
    assert code == 0, "\n".join(lines)
    no_can0 = fake_host({**zfiles, "/sys/class/net/can0": None})
    code, lines = run_doctor(REPO / "deploy" / "daemon.toml", no_can0)
    assert code == 1 and "would NOT work" in lines[-1]


def test_bad_config_fails(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[bus]\nnope = 1\n")
    code, lines = run_doctor(bad, fake_host())
    assert code == 1 and any("[FAIL] config" in ln for ln in lines)


def test_real_host_smoke():
    """On this host: runs, and if the kernel lacks SocketCAN the report says so."""
    code, lines = run_doctor(None)
    text = "\n".join(lines)
    assert "SocketCAN" in text
    try:
        import socket

        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        if exc.errno == errno.EAFNOSUPPORT:
            assert "kernel has no SocketCAN" in text and code == 1
