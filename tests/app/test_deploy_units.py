"""deploy/: units checked by systemd-analyze verify, networkd/sysctl/udev files, example config, CI script."""

from __future__ import annotations

import configparser
import os
import re
import shutil
import stat
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
UNITS = ["anklebot-hil.service", "anklebot-firmware-sim.service"]
VENV_BIN = "/opt/anklebot-hil/venv/bin/"
# Noise that systemd-analyze prints in a container without systemd as PID 1.
BENIGN = re.compile(r"Failed to read \$container|PR_SET_MM|Failed to connect to bus|Cannot stat .*transient")


def unit(path: Path) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    cp.optionxform = str  # case-sensitive keys
    cp.read_string(path.read_text())
    return cp


def directives(path: Path) -> dict[str, list[str]]:
    """All KEY=VALUE lines (repeated keys kept), comments skipped."""
    out: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", ";", "[")) and "=" in line:
            k, v = line.split("=", 1)
            out.setdefault(k.strip(), []).append(v.strip())
    return out


def _stage(tmp_path: Path, name: str, text: str | None = None) -> Path:
    """Copy a unit with the venv binaries replaced by executable stubs (they do not exist here)."""
    stub_bin = tmp_path / "bin"
    stub_bin.mkdir(exist_ok=True)
    for exe in ("anklebot-hil", "python"):
        p = stub_bin / exe
        p.write_text("#!/bin/sh\nexit 0\n")
        p.chmod(p.stat().st_mode | stat.S_IXUSR)
    text = (DEPLOY / name).read_text() if text is None else text
    out = tmp_path / name
    out.write_text(text.replace(VENV_BIN, f"{stub_bin}/"))
    return out


def _verify(path: Path) -> tuple[int, list[str]]:
    p = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", str(path)], capture_output=True, text=True, timeout=120
    )
    lines = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.strip() and not BENIGN.search(ln)]
    return p.returncode, lines


needs_analyze = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None, reason="systemd-analyze missing (apt-get install -y systemd)"
)


@needs_analyze
@pytest.mark.parametrize("name", UNITS)
def test_systemd_analyze_verify(tmp_path, name):
    rc, lines = _verify(_stage(tmp_path, name))
    assert rc == 0 and lines == [], "\n".join(lines)


@needs_analyze
def test_verify_catches_mistakes(tmp_path):
    """Control: the same check flags an unknown key, a bad value and a missing binary."""
    text = (DEPLOY / UNITS[0]).read_text().replace("WatchdogSec=1s", "WatchdogSec=soon\nWatchdogSecs=1")
    rc, lines = _verify(_stage(tmp_path, UNITS[0], text))
    joined = "\n".join(lines)
    assert "WatchdogSecs" in joined and "soon" in joined
    rc, lines = _verify(_stage(tmp_path, UNITS[0], text.replace(VENV_BIN, "/nonexistent/")))
    assert rc != 0 and "not executable" in "\n".join(lines)


def test_daemon_unit_contract():
    d = directives(DEPLOY / "anklebot-hil.service")
    assert d["Type"] == ["notify"] and d["NotifyAccess"] == ["main"]
    assert d["ExecStart"] == [f"{VENV_BIN}anklebot-hil run --config /etc/anklebot-hil/daemon.toml"]
    assert d["Restart"] == ["on-failure"] and d["WatchdogSec"]
    assert d["CPUSchedulingPolicy"] == ["fifo"] and d["CPUAffinity"]
    assert d["LimitMEMLOCK"] == ["infinity"] and int(d["LimitRTPRIO"][0]) >= 80
    assert d["User"] == ["anklebot"]
    caps = set(d["AmbientCapabilities"][0].split())
    assert caps == {"CAP_SYS_NICE", "CAP_IPC_LOCK"} == set(d["CapabilityBoundingSet"][0].split())
    assert d["StateDirectory"] == ["anklebot-hil"] and d["ConfigurationDirectory"] == ["anklebot-hil"]
    for key, val in [
        ("ProtectSystem", "strict"),
        ("NoNewPrivileges", "yes"),
        ("PrivateTmp", "yes"),
        ("ProtectHome", "yes"),
        ("RestrictRealtime", "no"),
        ("SyslogLevelPrefix", "yes"),
    ]:
        assert d[key] == [val], key
    assert set(d["RestrictAddressFamilies"][0].split()) == {
        "AF_CAN",
        "AF_UNIX",
        "AF_INET",
        "AF_INET6",
        "AF_NETLINK",
    }
    assert "sys-subsystem-net-devices-can0.device" in d["BindsTo"][0]


def test_firmware_sim_unit_runs_emulator_on_vcan0():
    d = directives(DEPLOY / "anklebot-firmware-sim.service")
    assert "-m firmware_sim --interface socketcan --channel vcan0" in d["ExecStart"][0]


def test_networkd_files():
    vnet = unit(DEPLOY / "networkd" / "80-vcan0.netdev")
    assert vnet["NetDev"]["Kind"] == "vcan" and vnet["NetDev"]["Name"] == "vcan0"
    assert unit(DEPLOY / "networkd" / "80-vcan0.network")["Match"]["Name"] == "vcan0"
    can0 = unit(DEPLOY / "networkd" / "80-can0.network")
    assert can0["Match"]["Name"] == "can0"
    assert can0["CAN"]["BitRate"] == "1M" and can0["CAN"]["RestartSec"]
    link = unit(DEPLOY / "networkd" / "80-can0.link")
    assert 16 <= int(link["Link"]["TransmitQueueLength"]) <= 256
    rules = (DEPLOY / "udev" / "80-anklebot-can.rules").read_text()
    assert 'ATTR{tx_queue_len}="32"' in rules


def test_sysctl_receive_buffers_fit_daemon_request():
    from anklebot_hil.app.doctor import RCVBUF_WANTED

    text = (DEPLOY / "sysctl.d" / "60-anklebot-hil.conf").read_text()
    pairs = (ln.split("=") for ln in text.splitlines() if ln.strip() and not ln.startswith("#"))
    vals = {k.strip(): int(v) for k, v in pairs}
    assert vals["net.core.rmem_max"] >= RCVBUF_WANTED
    assert vals["net.core.rmem_default"] >= 1 << 20


def test_example_config_matches_schema():
    from anklebot_hil.app.config import load_config

    cfg = load_config(DEPLOY / "daemon.toml")
    assert (cfg.bus.interface, cfg.bus.channel, cfg.bus.bitrate) == ("socketcan", "can0", 1_000_000)
    assert cfg.loop.clock == "realtime" and cfg.loop.rate_hz == 2000
    assert str(cfg.log.dir) == "/var/lib/anklebot-hil"


def test_vcan_check_script_syntax():
    script = REPO / ".ci" / "vcan_check.sh"
    assert script.exists()
    subprocess.run(["bash", "-n", str(script)], check=True)
    if shutil.which("shellcheck"):
        subprocess.run(["shellcheck", "-S", "warning", str(script)], check=True)


def test_vcan_check_fails_loudly_when_vm_cannot_start(tmp_path):
    """A VM that does not boot is a non-zero exit with a banner, never a skip."""
    fake_vm = tmp_path / "run-in-vcan-vm"
    fake_vm.write_text("#!/bin/sh\necho 'qemu: could not boot' >&2\nexit 125\n")
    fake_vm.chmod(0o755)
    (tmp_path / "candump").write_text("#!/bin/sh\nexit 0\n")  # host can-utils not needed for this path
    (tmp_path / "candump").chmod(0o755)
    env = {**os.environ, "VCAN_VM_TOOL": str(fake_vm), "PATH": f"{tmp_path}:{os.environ['PATH']}"}
    p = subprocess.run(["bash", str(REPO / ".ci" / "vcan_check.sh")], capture_output=True, text=True, env=env,
                       timeout=60)  # fmt: skip
    assert p.returncode == 125
    assert "FAILED TO START" in p.stderr
    env["VCAN_VM_TOOL"] = str(tmp_path / "missing")
    p = subprocess.run(["bash", str(REPO / ".ci" / "vcan_check.sh")], capture_output=True, text=True, env=env,
                       timeout=60)  # fmt: skip
    assert p.returncode != 0 and "NOT FOUND" in p.stderr
