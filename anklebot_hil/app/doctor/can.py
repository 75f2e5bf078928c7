"""The CAN bus checks: SocketCAN in the kernel, the interface (up, bit rate, controller state,
bus-off recovery, FD, txqueuelen) and the socket receive buffers."""

from __future__ import annotations

import errno
import json
import socket
from typing import Any

from anklebot_hil.app.doctor.base import Check, Host
from anklebot_hil.app.doctor.settings import Settings

ARPHRD_CAN = 280
IFF_UP = 0x1
RCVBUF_WANTED = 4 << 20  # what the daemon requests with SO_RCVBUF (rt.tune_can_socket)


def check_socketcan(host: Host, s: Settings) -> Check:
    name = "SocketCAN (python-can socketcan)"
    if s.interface != "socketcan":
        return Check(name, "ok", f"bus interface is {s.interface!r}: SocketCAN not needed")
    if not hasattr(socket, "AF_CAN"):
        return Check(name, "fail", "this Python has no socket.AF_CAN", "use CPython on Linux")
    exc = host.af_can()
    if exc is None:
        return Check(name, "ok", "socket(AF_CAN, SOCK_RAW, CAN_RAW) works")
    if exc.errno == errno.EAFNOSUPPORT:
        return Check(
            name,
            "fail",
            "kernel has no SocketCAN: socket(AF_CAN) fails with EAFNOSUPPORT (CONFIG_CAN not set, or the "
            "can/can_raw modules are not loaded)",
            "`modprobe can_raw` (and vcan for development); if the kernel has no CAN at all use a kernel "
            "with CONFIG_CAN/CONFIG_CAN_RAW. Without SocketCAN: run in "
            '../shared/tools/vcan-vm/run-in-vcan-vm, or use interface = "virtual" with clock = "lockstep"',
        )
    return Check(name, "fail", f"socket(AF_CAN) failed: {exc}", "check RestrictAddressFamilies= / seccomp")


def _ip_details(host: Host, ifname: str) -> dict[str, Any] | None:
    rc, out = host.run(["ip", "-details", "-json", "link", "show", ifname])
    if rc != 0:
        return None
    try:
        data = json.loads(out)
    except ValueError:
        return None
    return data[0] if isinstance(data, list) and data else None


def check_interface(host: Host, s: Settings) -> list[Check]:
    """Presence, up state, bit rate, controller state/restart-ms, txqueuelen of the CAN interface."""
    if s.interface != "socketcan":
        return []
    ifn = s.channel
    sysdir = f"/sys/class/net/{ifn}"
    virtual = ifn.startswith("vcan")
    if not host.exists(sysdir):
        fix = (
            "`ip link add dev vcan0 type vcan && ip link set vcan0 up` or deploy/networkd/80-vcan0.*"
            if virtual
            else "plug in / power the CAN adapter; install deploy/networkd/80-can0.network; "
            "`ip -br link` lists interfaces"
        )
        return [Check(f"CAN interface {ifn}", "fail", f"{ifn} does not exist ({sysdir} missing)", fix)]
    checks = []
    typ = host.read(f"{sysdir}/type")
    flags = host.read(f"{sysdir}/flags")
    if typ is not None and typ.strip() != str(ARPHRD_CAN):
        checks.append(
            Check(
                f"CAN interface {ifn}",
                "fail",
                f"{ifn} is not a CAN interface (type {typ})",
                "set [bus].channel to the CAN interface",
            )
        )
        return checks
    up = flags is not None and int(flags, 16) & IFF_UP
    if not up:
        checks.append(
            Check(
                f"CAN interface {ifn}",
                "fail",
                f"{ifn} exists but is DOWN",
                f"systemctl restart systemd-networkd (deploy/networkd/) or `ip link set {ifn} up`"
                + ("" if virtual else f" after `ip link set {ifn} type can bitrate {s.bitrate or 1000000}`"),
            )
        )
    else:
        checks.append(Check(f"CAN interface {ifn}", "ok", f"{ifn} present and UP"))
    det = _ip_details(host, ifn) or {}
    info = (det.get("linkinfo") or {}).get("info_data") or {}
    kind = (det.get("linkinfo") or {}).get("info_kind", "vcan" if virtual else "?")
    if kind == "vcan" or virtual:
        checks.append(Check(f"{ifn} bit rate", "ok", "virtual CAN: no bit timing"))
    else:
        br = (info.get("bittiming") or {}).get("bitrate")
        state = info.get("state", "?")
        restart = info.get("restart_ms")
        if br is None:
            checks.append(
                Check(
                    f"{ifn} bit rate",
                    "warn",
                    "bit rate unknown (`ip -details -json` gave none)",
                    f"`ip -details link show {ifn}`",
                )
            )
        elif s.bitrate and br != s.bitrate:
            checks.append(
                Check(
                    f"{ifn} bit rate",
                    "fail",
                    f"{br} bit/s, config/profile says {s.bitrate}",
                    f"BitRate= in deploy/networkd/80-can0.network, or `ip link set {ifn} down; ip link "
                    f"set {ifn} type can bitrate {s.bitrate}; ip link set {ifn} up`",
                )
            )
        else:
            checks.append(Check(f"{ifn} bit rate", "ok", f"{br} bit/s"))
        if state == "BUS-OFF":
            checks.append(
                Check(
                    f"{ifn} controller state",
                    "fail",
                    "BUS-OFF",
                    "check wiring/termination (120 Ω at both ends) and bit rate; restart-ms recovers",
                )
            )
        elif state in ("ERROR-PASSIVE", "ERROR-WARNING", "STOPPED"):
            checks.append(
                Check(
                    f"{ifn} controller state",
                    "warn",
                    state,
                    "error counters rising: wiring, termination, or nobody ACKs (firmware off?)",
                )
            )
        else:
            checks.append(Check(f"{ifn} controller state", "ok", state))
        if not restart:
            checks.append(
                Check(
                    f"{ifn} bus-off recovery",
                    "warn",
                    "restart-ms is 0: stays off after bus-off",
                    "RestartSec=100ms in [CAN] (deploy/networkd/80-can0.network)",
                )
            )
        if s.fd and "FD" not in (info.get("ctrlmode") or []):
            checks.append(
                Check(
                    f"{ifn} CAN FD",
                    "fail",
                    "config fd = true but the interface is not in FD mode",
                    "FDMode=yes + DataBitRate= in the .network file",
                )
            )
    qlen = host.read(f"{sysdir}/tx_queue_len")
    qdisc = det.get("qdisc")
    if qlen is not None:
        q = int(qlen)
        if virtual or qdisc == "noqueue":
            checks.append(
                Check(f"{ifn} txqueuelen", "ok", f"{q} (qdisc {qdisc or 'noqueue'}: no tx queueing)")
            )
        elif q < 16:
            checks.append(
                Check(
                    f"{ifn} txqueuelen",
                    "warn",
                    f"{q}: short bursts give ENOBUFS (dropped commands)",
                    "TransmitQueueLength=32 (deploy/networkd/80-can0.link or deploy/udev/)",
                )
            )
        elif q > 256:
            checks.append(
                Check(
                    f"{ifn} txqueuelen",
                    "warn",
                    f"{q}: queued commands can go stale by tens of ms",
                    "TransmitQueueLength=32 (deploy/networkd/80-can0.link)",
                )
            )
        else:
            checks.append(Check(f"{ifn} txqueuelen", "ok", str(q)))
    return checks


def check_rcvbuf(host: Host, s: Settings) -> Check:
    name = "socket receive buffers"
    rdef, rmax = host.read("/proc/sys/net/core/rmem_default"), host.read("/proc/sys/net/core/rmem_max")
    if rdef is None or rmax is None:
        return Check(name, "warn", "cannot read net.core.rmem_default/rmem_max", "")
    d, m = int(rdef), int(rmax)
    # Each queued CAN frame costs ~1 KiB of accounting; sensors arrive at 3 frames per firmware tick.
    frames = d // 1024
    ms = frames / (3 * s.rate_hz) * 1e3
    detail = f"rmem_default={d} (~{frames} frames, ~{ms:.0f} ms of sensor stream), rmem_max={m}"
    fix = (
        "install deploy/sysctl.d/60-anklebot-hil.conf (`sysctl --system`); "
        "overflowing sockets drop frames silently"
    )
    if m < RCVBUF_WANTED:
        return Check(name, "warn", detail + f": the daemon's SO_RCVBUF {RCVBUF_WANTED} gets capped", fix)
    if d < 1 << 20:
        return Check(name, "warn", detail + ": candump/emulator sockets can overflow", fix)
    return Check(name, "ok", detail)
