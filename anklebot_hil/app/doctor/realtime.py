"""The real-time checks: SCHED_FIFO, the memory lock limit, CPU governor and isolation, kernel
preemption, timer resolution."""

from __future__ import annotations

import re
import resource

from anklebot_hil.app.doctor.base import Check, Host
from anklebot_hil.app.doctor.settings import Settings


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
