"""``anklebot-hil doctor``: check that this host can run the daemon, and say what to fix.

Each check returns a :class:`Check` (ok / warn / fail + a fix hint). ``fail`` means the service would
not start or not work (no SocketCAN, interface missing or down, wrong bit rate, log dir not writable,
a client-mode Zenoh router unreachable); ``warn`` means it would run with worse timing or less
robustness. The checks are pure functions over a :class:`Host` of injectable readers, so the tests
fake ``/sys``, ``/proc``, ``ip`` and sockets.

Network rule: only loopback Zenoh endpoints are ever connected to; any other endpoint is reported,
never probed.
"""

from __future__ import annotations

import errno
import ipaddress
import json
import os
import re
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from pydantic import ValidationError

from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ

if TYPE_CHECKING:
    from anklebot_hil.device.protocol import Protocol

Status = Literal["ok", "warn", "fail"]
ARPHRD_CAN = 280
IFF_UP = 0x1
RCVBUF_WANTED = 4 << 20  # what the daemon requests with SO_RCVBUF (rt.tune_can_socket)


@dataclass(frozen=True)
class Check:
    name: str
    status: Status
    detail: str
    fix: str = ""

    def lines(self) -> list[str]:
        tag = {"ok": "[ OK ]", "warn": "[WARN]", "fail": "[FAIL]"}[self.status]
        out = [f"{tag} {self.name}: {self.detail}"]
        if self.fix and self.status != "ok":
            out.append(f"       fix: {self.fix}")
        return out


def _read(path: str) -> str | None:
    try:
        with open(path) as fh:
            return fh.read().strip()
    except OSError:
        return None


def _run(cmd: Sequence[str]) -> tuple[int, str]:
    try:
        p = subprocess.run(list(cmd), capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return 127, str(exc)
    return p.returncode, p.stdout


def _probe_af_can() -> OSError | None:
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except (OSError, AttributeError) as exc:
        return exc if isinstance(exc, OSError) else OSError(errno.EAFNOSUPPORT, str(exc))
    s.close()
    return None


def _tcp_connect(host: str, port: int, timeout: float = 0.5) -> str | None:
    """None on success, else the error text. Callers guarantee ``host`` is loopback."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return None
    except OSError as exc:
        return str(exc)


def _probe_writable(path: str) -> str | None:
    try:
        with tempfile.NamedTemporaryFile(dir=path, prefix=".doctor-"):
            return None
    except OSError as exc:
        return str(exc)


def measure_sleep_overshoot_us(request_s: float = 1e-4, n: int = 200) -> list[float]:
    """Overshoot of ``time.sleep(request_s)`` in µs, n samples (sorted)."""
    out = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        time.sleep(request_s)
        out.append((time.perf_counter_ns() - t0) / 1e3 - request_s * 1e6)
    return sorted(out)


def _probe_fifo() -> tuple[bool, str]:
    from anklebot_hil.loop.rt import probe_fifo

    return probe_fifo(1)


@dataclass
class Host:
    """Everything the checks read from the machine; replace fields in tests."""

    read: Callable[[str], str | None] = _read
    run: Callable[[Sequence[str]], tuple[int, str]] = _run
    exists: Callable[[str], bool] = os.path.exists
    is_dir: Callable[[str], bool] = os.path.isdir
    glob: Callable[[str], list[str]] = field(
        default=lambda pattern: sorted(map(str, Path("/").glob(pattern)))
    )
    af_can: Callable[[], OSError | None] = _probe_af_can
    getrlimit: Callable[[int], tuple[int, int]] = resource.getrlimit
    probe_fifo: Callable[[], tuple[bool, str]] = _probe_fifo
    uname_version: Callable[[], str] = lambda: os.uname().version
    clock_res_ns: Callable[[], float] = lambda: time.clock_getres(time.CLOCK_MONOTONIC) * 1e9
    sleep_overshoot_us: Callable[[], list[float]] = measure_sleep_overshoot_us
    tcp_connect: Callable[[str, int], str | None] = _tcp_connect
    writable: Callable[[str], str | None] = _probe_writable
    disk_free: Callable[[str], int] = lambda p: shutil.disk_usage(p).free
    affinity: Callable[[], set[int]] = lambda: os.sched_getaffinity(0)


# --- config -------------------------------------------------------------------------------------


@dataclass
class Settings:
    """The few config values the checks need (from the daemon config, or defaults)."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int | None = 1_000_000
    fd: bool = False
    rate_hz: float = DEFAULT_RATE_HZ
    cpu: int | None = None
    sched_priority: int = 80
    lock_memory: bool = True
    zenoh_enabled: bool = True
    zenoh_config: Path | None = None
    log_dir: Path | None = None
    source: str = "defaults (no --config)"
    dbc: Path | None = None  # None: the packaged anklebot.dbc
    profile: Path | None = None  # None: the packaged anklebot.toml


def load_settings(config_path: str | Path | None) -> tuple[Settings, Check]:
    """Settings from the daemon config (validated by ``anklebot_hil.app.config`` when importable)."""
    if config_path is None:
        return Settings(), Check(
            "config",
            "warn",
            "no --config given: checking defaults (socketcan can0)",
            "pass --config /etc/anklebot-hil/daemon.toml",
        )
    path = Path(config_path)
    try:
        from anklebot_hil.app.config import load_config
    except ImportError:  # pragma: no cover - the lead's module is part of the package
        load_config = None  # type: ignore[assignment]
    s = Settings(source=str(path))  # the file's settings once loaded: later checks use them even if
    try:  # the preflight below refuses (e.g. a missing [bus].dbc)
        if load_config is not None:
            from anklebot_hil.app.preflight import preflight_config
            from anklebot_hil.device.profile import load_profile

            cfg = load_config(path)
            s = Settings(
                interface=cfg.bus.interface,
                channel=cfg.bus.channel,
                bitrate=cfg.bus.bitrate,
                fd=bool(cfg.bus.fd),
                rate_hz=cfg.loop.rate_hz,
                cpu=cfg.loop.cpu,
                sched_priority=cfg.loop.sched_priority,
                lock_memory=cfg.loop.lock_memory,
                zenoh_enabled=cfg.zenoh.enabled,
                zenoh_config=cfg.zenoh.config,
                log_dir=cfg.log.dir if cfg.log.enabled else None,
                source=str(path),
                dbc=cfg.bus.dbc,
                profile=cfg.profile,
            )
            if s.bitrate is None:
                s.bitrate = _profile_bitrate(cfg.profile)
            if Path(cfg.profile).exists():  # the same refusal as `run` (dirs: doctor's own checks)
                preflight_config(cfg, load_profile(cfg.profile), path, check_dirs=False)
        else:
            s = _settings_from_toml(path)
    except Exception as exc:  # ProfileError, OSError, TOMLDecodeError: all mean "fix the file"
        from anklebot_hil.device.profile import ProfileError

        msg = str(exc) if isinstance(exc, ProfileError) else f"{path}: {exc}"  # as `run` prints it
        return s, Check("config", "fail", msg, "fix the config file (schema: anklebot_hil/app/config.py)")
    return s, Check("config", "ok", f"{path} loaded ({s.interface} {s.channel}, {s.rate_hz:g} Hz)")


def _profile_bitrate(profile: Path) -> int | None:
    try:
        return int(tomllib.loads(Path(profile).read_text())["can"]["bitrate"])
    except (OSError, KeyError, ValueError, tomllib.TOMLDecodeError):
        return None


def _settings_from_toml(path: Path) -> Settings:
    d = tomllib.loads(path.read_text())
    bus, loop, zen, lg = (d.get(k, {}) for k in ("bus", "loop", "zenoh", "log"))
    base = path.resolve().parent
    zc = zen.get("config")
    return Settings(
        interface=bus.get("interface", "socketcan"),
        channel=bus.get("channel", "can0"),
        bitrate=bus.get("bitrate"),
        fd=bool(bus.get("fd", False)),
        rate_hz=float(loop.get("rate_hz", DEFAULT_RATE_HZ)),
        cpu=loop.get("cpu"),
        sched_priority=int(loop.get("sched_priority", 80)),
        zenoh_enabled=bool(zen.get("enabled", True)),
        zenoh_config=(base / zc) if zc else None,
        log_dir=(base / lg["dir"]) if "dir" in lg else None,
        source=str(path),
    )


# --- checks -------------------------------------------------------------------------------------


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


def check_sched(host: Host, s: Settings) -> Check:
    name = "SCHED_FIFO"
    ok, detail = host.probe_fifo()
    rt_soft, _ = host.getrlimit(resource.RLIMIT_RTPRIO)
    runtime = host.read("/proc/sys/kernel/sched_rt_runtime_us")
    extra = f"RLIMIT_RTPRIO={rt_soft}, sched_rt_runtime_us={runtime}"
    if ok:
        return Check(name, "ok", f"{detail} ({extra})")
    return Check(
        name,
        "warn",
        f"not permitted for this user ({detail}; {extra}): the loop would run SCHED_OTHER",
        f"the unit grants it (LimitRTPRIO=90, CAP_SYS_NICE); by hand: `ulimit -r 90` as root, or "
        f"/etc/security/limits.d: `anklebot - rtprio 90`; priority {s.sched_priority} must be <= the limit",
    )


def check_memlock(host: Host, s: Settings) -> Check:
    name = "memory lock limit"
    soft, _ = host.getrlimit(resource.RLIMIT_MEMLOCK)
    if not s.lock_memory:
        return Check(name, "ok", "lock_memory = false in the config")
    if soft == resource.RLIM_INFINITY:
        return Check(name, "ok", "RLIMIT_MEMLOCK unlimited")
    cap = _cap_eff(host) >> 14 & 1
    if cap:
        return Check(name, "ok", f"RLIMIT_MEMLOCK={soft} but CAP_IPC_LOCK is effective")
    return Check(
        name,
        "warn",
        f"RLIMIT_MEMLOCK={soft} bytes: mlockall of the daemon (~200 MiB) fails or is partial",
        "the unit sets LimitMEMLOCK=infinity; by hand: `ulimit -l unlimited`",
    )


def _cap_eff(host: Host) -> int:
    txt = host.read("/proc/self/status") or ""
    m = re.search(r"^CapEff:\s*([0-9a-fA-F]+)", txt, re.M)
    return int(m.group(1), 16) if m else 0


def check_cpu(host: Host, s: Settings) -> list[Check]:
    checks = []
    govs = host.glob("sys/devices/system/cpu/cpu*/cpufreq/scaling_governor")
    values = {g: (host.read("/" + g.lstrip("/")) or "?") for g in govs}
    if not values:
        checks.append(Check("CPU frequency governor", "ok", "not exposed (VM or fixed clock)"))
    else:
        bad = sorted({v for v in values.values() if v != "performance"})
        if bad:
            checks.append(
                Check(
                    "CPU frequency governor",
                    "warn",
                    f"{', '.join(bad)} on some CPUs: wake-up latency and clock changes add jitter",
                    "`cpupower frequency-set -g performance` (package "
                    "linux-cpupower) or the BIOS 'maximum performance' profile",
                )
            )
        else:
            checks.append(Check("CPU frequency governor", "ok", "performance"))
    if s.cpu is not None:
        allowed = host.affinity()
        iso = host.read("/sys/devices/system/cpu/isolated") or ""
        if s.cpu not in allowed:
            checks.append(
                Check(
                    "loop CPU",
                    "fail",
                    f"[loop].cpu = {s.cpu} is not available (allowed: {sorted(allowed)})",
                    "choose a CPU inside the unit's CPUAffinity=",
                )
            )
        elif str(s.cpu) not in _cpulist(iso):
            checks.append(
                Check(
                    "loop CPU",
                    "warn",
                    f"CPU {s.cpu} is not isolated (isolated: {iso or 'none'})",
                    f"kernel command line: isolcpus={s.cpu} nohz_full={s.cpu} rcu_nocbs={s.cpu}",
                )
            )
        else:
            checks.append(Check("loop CPU", "ok", f"CPU {s.cpu} isolated"))
    return checks


def _cpulist(text: str) -> set[str]:
    out: set[str] = set()
    for part in text.replace(" ", "").split(","):
        if "-" in part:
            a, b = part.split("-", 1)
            out.update(str(i) for i in range(int(a), int(b) + 1))
        elif part:
            out.add(part)
    return out


def check_preempt(host: Host, s: Settings) -> Check:
    name = "kernel preemption"
    version = host.uname_version()
    if (host.read("/sys/kernel/realtime") or "").strip() == "1" or "PREEMPT_RT" in version:
        return Check(name, "ok", f"PREEMPT_RT ({version})")
    fix = "install a PREEMPT_RT kernel (Debian: linux-image-rt-amd64) for < 100 µs worst-case latency"
    dyn = host.read("/sys/kernel/debug/sched/preempt")
    if "PREEMPT_DYNAMIC" in version:
        mode = re.search(r"\((\w+)\)", dyn or "")
        current = mode.group(1) if mode else "unknown"
        hint = fix + "; or at least boot with preempt=full" if current != "full" else fix
        return Check(name, "warn", f"PREEMPT_DYNAMIC (current: {current}), not PREEMPT_RT", hint)
    if "PREEMPT" in version:
        return Check(name, "warn", f"PREEMPT (low-latency desktop), not PREEMPT_RT: {version}", fix)
    return Check(name, "warn", f"no preemption (server kernel): {version}", fix)


def check_timers(host: Host, s: Settings) -> Check:
    name = "timer resolution"
    res = host.clock_res_ns()
    samples = host.sleep_overshoot_us()
    if not samples:
        return Check(name, "warn", f"clock_getres {res:.0f} ns; no sleep samples", "")
    n = len(samples)
    p50, p99, mx = samples[n // 2], samples[min(n - 1, int(n * 0.99))], samples[-1]
    period_us = 1e6 / s.rate_hz
    detail = (
        f"clock_getres {res:.0f} ns; sleep(100 µs) overshoot p50 {p50:.0f} µs, p99 {p99:.0f} µs, "
        f"max {mx:.0f} µs (loop period {period_us:.0f} µs)"
    )
    if res > 1000:
        return Check(
            name, "fail", detail + ": no high-resolution timers", "kernel with CONFIG_HIGH_RES_TIMERS"
        )
    if p99 > period_us / 2:
        return Check(
            name,
            "warn",
            detail + ": sleeps overshoot by more than half a period",
            "PREEMPT_RT kernel, performance governor, isolated CPU (the loop should sleep to an absolute "
            "deadline and spin the last ~50 µs)",
        )
    return Check(name, "ok", detail)


_ENDPOINT = re.compile(r"""["']((?:tcp|udp|tls|quic|ws)/([^"'\s]+))["']""")


def _strip_json5_comments(text: str) -> str:
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    return re.sub(r"(?m)(^|[^:\"'])//.*$", r"\1", text)


def _section(text: str, key: str) -> str:
    """The balanced ``{...}`` value of ``key:`` in JSON5 text ('' if absent)."""
    m = re.search(rf"\b{key}\s*:\s*\{{", text)
    if not m:
        return ""
    depth, i = 0, m.end() - 1
    for j in range(i, len(text)):
        depth += {"{": 1, "}": -1}.get(text[j], 0)
        if depth == 0:
            return text[i : j + 1]
    return text[i:]


def zenoh_endpoints(text: str) -> tuple[str, list[str], list[str]]:
    """(mode, connect endpoints, listen endpoints) from a Zenoh JSON5 config (comments ignored)."""
    t = _strip_json5_comments(text)
    mode = re.search(r"""\bmode\s*:\s*["'](\w+)["']""", t)
    connect = [m.group(1) for m in _ENDPOINT.finditer(_section(t, "connect"))]
    listen = [m.group(1) for m in _ENDPOINT.finditer(_section(t, "listen"))]
    return (mode.group(1) if mode else "peer"), connect, listen


def _split_endpoint(ep: str) -> tuple[str, str, int | None]:
    proto, _, rest = ep.partition("/")
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    hostpart, _, port = rest.rpartition(":")
    hostpart = hostpart.strip("[]")
    return proto, hostpart, int(port) if port.isdigit() else None


def is_loopback(hostname: str) -> bool:
    if hostname == "localhost":
        return True
    try:
        return ipaddress.ip_address(hostname).is_loopback
    except ValueError:
        return False


def check_zenoh(host: Host, s: Settings) -> list[Check]:
    if not s.zenoh_enabled:
        return [Check("Zenoh", "ok", "disabled in the config")]
    if s.zenoh_config is None:
        return [Check("Zenoh", "ok", "built-in default session (loopback peer)")]
    text = host.read(str(s.zenoh_config))
    if text is None:
        return [Check("Zenoh", "fail", f"config {s.zenoh_config} not readable", "fix [zenoh].config")]
    mode, connect, listen = zenoh_endpoints(text)
    out = []
    if listen:
        out.append(Check("Zenoh listen", "ok", f"will listen on {', '.join(listen)}"))
    if not connect:
        out.append(Check("Zenoh connect", "ok", f"mode {mode}, no connect endpoints (nothing to reach)"))
    for ep in connect:
        proto, hostname, port = _split_endpoint(ep)
        if not is_loopback(hostname) or proto not in ("tcp", "tls", "ws") or port is None:
            out.append(
                Check(
                    f"Zenoh {ep}",
                    "ok",
                    "not probed: only loopback endpoints are ever connected to by "
                    "doctor (check it from the lab network)",
                )
            )
            continue
        err = host.tcp_connect(hostname, port)
        if err is None:
            out.append(Check(f"Zenoh {ep}", "ok", "TCP connect succeeded"))
        else:
            status: Status = "fail" if mode == "client" else "warn"
            out.append(
                Check(
                    f"Zenoh {ep}",
                    status,
                    f"TCP connect failed: {err} (mode {mode})",
                    "start the router (zenohd) or fix connect.endpoints",
                )
            )
    return out


def check_log_dir(host: Host, s: Settings) -> Check:
    name = "log directory"
    if s.log_dir is None:
        return Check(
            name, "ok", "MCAP logging disabled" if s.source.endswith(".toml") else "no [log].dir to check"
        )
    d = str(s.log_dir)
    not_dir = "point [log].dir at a directory (or move the file away)"
    if host.exists(d) and not host.is_dir(d):
        return Check(name, "fail", f"{d} is a file, not a directory", not_dir)
    if not host.exists(d):
        parent = str(Path(d).parent)
        if host.exists(parent) and not host.is_dir(parent):
            return Check(name, "fail", f"{d}: a parent ({parent}) is a file, not a directory", not_dir)
        if host.exists(parent) and host.writable(parent) is None:
            return Check(name, "ok", f"{d} will be created (parent writable)")
        return Check(
            name,
            "fail",
            f"{d} does not exist",
            "the unit's StateDirectory= creates /var/lib/anklebot-hil; "
            "by hand: mkdir -p and chown to the daemon user",
        )
    err = host.writable(d)
    if err is not None:
        return Check(
            name, "fail", f"{d} not writable: {err}", "chown anklebot: the directory (or fix [log].dir)"
        )
    free = host.disk_free(d)
    try:
        from anklebot_hil.core.record import record_fields

        per_hour = len(record_fields()) * 8 * s.rate_hz * 3600
    except ImportError:  # pragma: no cover
        per_hour = 30 * 8 * s.rate_hz * 3600
    hours = free / per_hour
    detail = (
        f"{d} writable, {free / 2**30:.1f} GiB free (~{hours:.0f} h of uncompressed {s.rate_hz:g} Hz records)"
    )
    if hours < 1:
        return Check(name, "fail", detail, "free disk space or move [log].dir")
    if hours < 8:
        return Check(name, "warn", detail, "free disk space (a study day needs several hours)")
    return Check(name, "ok", detail)


def check_python_can(host: Host, s: Settings) -> Check:
    try:
        import can
    except ImportError as exc:
        return Check("python-can", "fail", f"not importable: {exc}", "install the package into the venv")
    return Check("python-can", "ok", f"version {can.__version__}, interface {s.interface!r}")


def check_device_files(host: Host, s: Settings) -> list[Check]:
    """Which DBC and device profile the daemon would use (read through ``host``), and whether they load."""
    import cantools

    from anklebot_hil.device.profile import DEFAULT_PROFILE, Profile, format_validation_error
    from anklebot_hil.device.protocol import DEFAULT_DBC, Protocol

    dbc, profile = s.dbc or DEFAULT_DBC, s.profile or DEFAULT_PROFILE
    out: list[Check] = []
    # configured files are read through ``host`` (faked in tests); the packaged defaults ship in the wheel
    text = host.read(str(dbc)) if s.dbc else _read(str(dbc))
    try:
        if text is None:
            raise FileNotFoundError("file not found")
        db = cantools.database.load_string(text, database_format="dbc", strict=True)
        assert isinstance(db, cantools.database.can.Database)
        proto = Protocol(db=db)
        n = len(proto.db.messages)
        out.append(Check("DBC", "ok", f"{dbc} ({n} messages)" + ("" if s.dbc else ", packaged default")))
        out += _check_codecs(proto)
    except Exception as exc:  # cantools / ProtocolError: several types, all mean "fix the DBC"
        out.append(Check("DBC", "fail", f"{dbc}: {exc}", "fix [bus].dbc in the config (or remove it)"))
    text = host.read(str(profile)) if s.profile else _read(str(profile))
    try:
        if text is None:
            raise FileNotFoundError("file not found")
        p = Profile.model_validate({**tomllib.loads(text), "source": "file"})
        out.append(Check("device profile", "ok", f"{profile} ({p.name})"))
    except ValidationError as err:
        out.append(Check("device profile", "fail", format_validation_error(profile, err), "fix the profile"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        out.append(Check("device profile", "fail", f"{profile}: {exc}", "fix 'profile =' in the config"))
    return out


def _check_codecs(proto: Protocol) -> list[Check]:
    """In a compiled build, the frames whose codecs are not the compiled ones of ``device/dbc_codecs.py``
    (the DBC differs from the package's there): correct, but interpreted (docs/protocol.md)."""
    from anklebot_hil.hot_path import build_kind

    fresh = sorted(name for name, c in proto.codecs.items() if c is not None and not c.prebuilt)
    if not fresh or build_kind() != "mypyc":
        return []
    detail = (f"{len(fresh)} of {len(proto.codecs)} frames differ from the package DBC ({', '.join(fresh)}): "
              "their codecs are generated at start-up and run interpreted, not compiled")  # fmt: skip
    fix = "in a checkout: python -m anklebot_hil.device.codegen, then rebuild the compiled install"
    return [Check("DBC codecs", "warn", detail, fix)]


def check_hot_path() -> Check:
    """Which build of the loop runs (anklebot_hil/hot_path.py): compiled by mypyc, pure Python, or a
    mix / a stale extension in a dev checkout (which would run old code)."""
    from anklebot_hil.hot_path import COMPILED_MODULES, hot_path_build

    b = hot_path_build()
    n = len(COMPILED_MODULES)
    how = "ANKLEBOT_HIL_MYPYC=1 pip install . (docs/hot-path.md, 'The compiled build')"
    if b.stale:
        stale = ", ".join(b.stale)
        return Check("hot path", "warn", f"compiled module(s) older than their source: {stale}",
                     f"rebuild ({how}) or delete the stale .so files")  # fmt: skip
    if b.unexpected:
        extra = ", ".join(b.unexpected)
        return Check("hot path", "warn", f"extension module(s) not in the compiled list: {extra}",
                     f"reinstall from a checkout without a stale build/ directory ({how})")  # fmt: skip
    if b.kind == "mypyc":
        return Check("hot path", "ok", f"compiled by mypyc ({n} modules)")
    if b.kind == "mixed":
        some = ", ".join(b.compiled)
        return Check("hot path", "warn", f"{len(b.compiled)} of {n} modules compiled: {some}",
                     f"reinstall: {how}, or without ANKLEBOT_HIL_MYPYC for pure Python")  # fmt: skip
    return Check("hot path", "ok", f"pure Python (compiled, the lockstep loop is ~1.7x faster: {how})")


def run_checks(settings: Settings, host: Host | None = None) -> list[Check]:
    host = host or Host()
    out: list[Check] = [check_python_can(host, settings), check_socketcan(host, settings)]
    out += check_interface(host, settings)
    out += [check_rcvbuf(host, settings), check_sched(host, settings), check_memlock(host, settings)]
    out += check_cpu(host, settings)
    out += [check_preempt(host, settings), check_timers(host, settings)]
    out += check_zenoh(host, settings)
    out.append(check_log_dir(host, settings))
    out += check_device_files(host, settings)
    out.append(check_hot_path())
    return out


def run_doctor(config_path: str | Path | None = None, host: Host | None = None) -> tuple[int, list[str]]:
    """Check this host for the daemon: (exit code, report lines). Exit 1 if any check fails."""
    settings, cfg_check = load_settings(config_path)
    checks = [cfg_check] + run_checks(settings, host)
    lines = [f"anklebot-hil doctor ({settings.source})"]
    for c in checks:
        lines += c.lines()
    n_fail = sum(c.status == "fail" for c in checks)
    n_warn = sum(c.status == "warn" for c in checks)
    lines.append(
        f"{len(checks) - n_fail - n_warn} ok, {n_warn} warnings, {n_fail} failures"
        + (": the service would NOT work on this host" if n_fail else "")
    )
    return (1 if n_fail else 0), lines


def main(argv: list[str] | None = None) -> int:
    """``python -m anklebot_hil.app.doctor [--config FILE]``."""
    import argparse

    ap = argparse.ArgumentParser(prog="anklebot-hil doctor", description=__doc__.splitlines()[0])
    ap.add_argument("--config", "-c", default=None, help="daemon config (TOML)")
    args = ap.parse_args(argv)
    code, lines = run_doctor(args.config)
    print("\n".join(lines))
    return code


if __name__ == "__main__":
    sys.exit(main())
