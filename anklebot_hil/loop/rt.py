"""Real-time host setup for the loop thread: SCHED_FIFO, CPU affinity, mlockall, CAN socket buffers.

Call :func:`setup_realtime` from the loop thread itself, at the start of the loop, after the helper
threads (Zenoh, MCAP writer, sd-notify watchdog) are started: Linux scheduling policy and affinity are
per thread, and with ``SCHED_RESET_ON_FORK`` threads this thread starts later fall back to SCHED_OTHER.
Nothing here raises when the host does not permit it (unprivileged developer machine, container):
each step logs one clear WARNING saying what is missing and how to fix it, and the loop runs on
with normal scheduling. ``strict=True`` turns the warnings into :class:`RealtimeError`.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import functools
import logging
import os
import resource
import socket
import threading
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

MCL_CURRENT = 1
MCL_FUTURE = 2
PR_SET_TIMERSLACK = 29
#: below this RLIMIT_MEMLOCK, MCL_FUTURE is not used (later allocations would fail with ENOMEM)
MIN_MEMLOCK_FOR_FUTURE = 1 << 30


class RealtimeError(RuntimeError):
    """A real-time setup step failed and ``strict=True`` was requested."""


@dataclass
class RtReport:
    """What :func:`setup_realtime` achieved; ``warnings`` lists each step that was not permitted."""

    sched: str = "SCHED_OTHER"
    priority: int = 0
    cpus: tuple[int, ...] = ()
    memory_locked: str = "no"  # "no", "current", "current+future"
    timer_slack_ns: int | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.warnings

    def summary(self) -> str:
        cpus = ",".join(map(str, self.cpus)) or "-"
        return f"{self.sched} prio {self.priority}, cpus {cpus}, mlock {self.memory_locked}"


@functools.cache
def libc() -> ctypes.CDLL:
    """The C library this process already has loaded (one handle, looked up once)."""
    return ctypes.CDLL(None, use_errno=True)


def _explain(exc: OSError) -> str:
    return f"{errno.errorcode.get(exc.errno or 0, exc.errno)}: {exc.strerror}"


def set_fifo(priority: int, reset_on_fork: bool = True) -> None:
    """SCHED_FIFO at ``priority`` for the calling thread (raises OSError, e.g. EPERM)."""
    policy = os.SCHED_FIFO | (os.SCHED_RESET_ON_FORK if reset_on_fork else 0)
    os.sched_setscheduler(0, policy, os.sched_param(priority))


def current_policy() -> tuple[str, int]:
    """(policy name, priority) of the calling thread."""
    pol = os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK
    names = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}
    return names.get(pol, f"policy {pol}"), os.sched_getparam(0).sched_priority


def pin_cpus(cpus: int | list[int] | tuple[int, ...]) -> tuple[int, ...]:
    """Pin the calling thread to ``cpus`` (raises OSError/ValueError for CPUs not allowed)."""
    wanted = {cpus} if isinstance(cpus, int) else set(cpus)
    allowed = os.sched_getaffinity(0)
    if not wanted <= allowed:
        raise ValueError(
            f"CPU(s) {sorted(wanted - allowed)} not in this process's affinity {sorted(allowed)}"
        )
    os.sched_setaffinity(0, wanted)
    return tuple(sorted(os.sched_getaffinity(0)))


def split_cpus(allowed: set[int] | frozenset[int]) -> tuple[frozenset[int], frozenset[int]] | None:
    """``(loop CPUs, emulator CPUs)`` for a loop that shares the host with an emulator process; None
    with fewer than two CPUs.

    The loop gets the last allowed CPU, and so must every thread of its process that takes the GIL
    (the record drainer): a helper holding the GIL on the emulator's CPU is preempted there by the
    emulator's SCHED_FIFO ticks, and the loop then waits for the GIL until the tick ends (a priority
    inversion through the GIL, seen in ftrace as 150-300 µs GIL waits at the deadline:
    docs/hot-path.md "The pieces"). On the loop's own CPU the loop preempts such a helper, which then
    runs on as soon as the loop blocks on the GIL, and hands it over at its next bytecode boundary.
    """
    if len(allowed) < 2:
        return None
    last = max(allowed)
    return frozenset({last}), frozenset(allowed) - {last}


def pin_python_threads(cpus: set[int] | frozenset[int]) -> dict[int, set[int]]:
    """Pin every running Python thread of this process (the caller too; threads started later inherit
    the mask of the thread that starts them) to ``cpus``; returns their masks for :func:`restore_affinity`."""
    old: dict[int, set[int]] = {}
    for t in threading.enumerate():
        tid = t.native_id
        if tid is None:
            continue
        with contextlib.suppress(OSError):  # the thread ended meanwhile
            old[tid] = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, cpus)
    return old


def restore_affinity(old: dict[int, set[int]]) -> None:
    """Undo :func:`pin_python_threads` for the threads still running."""
    for tid, mask in old.items():
        with contextlib.suppress(OSError):
            os.sched_setaffinity(tid, mask)


def lock_memory(future: bool | None = None) -> str:
    """mlockall: MCL_CURRENT, plus MCL_FUTURE when the memlock limit is unlimited (or ``future=True``).

    With a finite RLIMIT_MEMLOCK, MCL_FUTURE makes every later allocation beyond the limit fail with
    ENOMEM (a MemoryError in some unrelated thread), so by default it is only used when the limit is
    unlimited or >= 1 GiB. Returns "current" or "current+future"; raises OSError.
    """
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if future is None:
        future = soft == resource.RLIM_INFINITY or soft >= MIN_MEMLOCK_FOR_FUTURE or _has_cap(14)
    flags = MCL_CURRENT | (MCL_FUTURE if future else 0)
    if libc().mlockall(flags) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))
    return "current+future" if future else "current"


def set_timer_slack(ns: int = 1) -> int:
    """prctl(PR_SET_TIMERSLACK): SCHED_OTHER threads otherwise oversleep by up to 50 µs."""
    if libc().prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))
    return ns


def _has_cap(bit: int, status_path: str = "/proc/self/status") -> bool:
    try:
        with open(status_path) as fh:
            for line in fh:
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) >> bit & 1)
    except OSError:
        pass
    return False


CAP_IPC_LOCK = 14
CAP_SYS_NICE = 23


def setup_realtime(
    priority: int | None = 80,
    cpu: int | list[int] | None = None,
    lock: bool = True,
    strict: bool = False,
) -> RtReport:
    """Make the calling (loop) thread real-time; warn clearly, never fail, unless ``strict``.

    ``priority`` None skips SCHED_FIFO, ``cpu`` None skips pinning, ``lock`` False skips mlockall.
    """
    rep = RtReport()

    def warn(msg: str) -> None:
        rep.warnings.append(msg)
        log.warning("real-time setup: %s", msg)

    if priority is not None:
        try:
            set_fifo(priority)
        except OSError as exc:
            soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
            warn(
                f"SCHED_FIFO priority {priority} not permitted ({_explain(exc)}; RLIMIT_RTPRIO={soft}, "
                f"CAP_SYS_NICE={'yes' if _has_cap(CAP_SYS_NICE) else 'no'}): the loop runs SCHED_OTHER and "
                "will jitter under load. Fix: run as the systemd unit (LimitRTPRIO=90, "
                "AmbientCapabilities=CAP_SYS_NICE) or `ulimit -r 90` / setcap for a manual run"
            )
    rep.sched, rep.priority = current_policy()
    with contextlib.suppress(OSError):  # harmless: RT threads have no slack anyway
        rep.timer_slack_ns = set_timer_slack(1)
    if cpu is not None:
        try:
            rep.cpus = pin_cpus(cpu)
        except (OSError, ValueError) as exc:
            warn(
                f"cannot pin the loop to CPU {cpu}: {exc}. Fix: [loop].cpu must be in the unit's CPUAffinity="
            )
    if not rep.cpus:
        rep.cpus = tuple(sorted(os.sched_getaffinity(0)))
    if lock:
        try:
            rep.memory_locked = lock_memory()
        except OSError as exc:
            soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
            warn(
                f"mlockall not permitted ({_explain(exc)}; RLIMIT_MEMLOCK={soft}): page faults may stall "
                "the loop. Fix: LimitMEMLOCK=infinity + CAP_IPC_LOCK (the unit has both) "
                "or `ulimit -l unlimited`"
            )
        else:
            if rep.memory_locked == "current":
                soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
                warn(
                    f"RLIMIT_MEMLOCK={soft} is finite: locked current memory only (no MCL_FUTURE). "
                    "Fix: LimitMEMLOCK=infinity"
                )
    log.info("real-time setup (%s): %s", threading.current_thread().name, rep.summary())
    if strict and rep.warnings:
        raise RealtimeError("; ".join(rep.warnings))
    return rep


def probe_fifo(priority: int = 1) -> tuple[bool, str]:
    """Try SCHED_FIFO in a throw-away thread and revert: (permitted, detail). Leaves the caller alone."""
    result: list[tuple[bool, str]] = []

    def body() -> None:
        try:
            set_fifo(priority)
        except OSError as exc:
            result.append((False, _explain(exc)))
            return
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        finally:
            result.append((True, f"SCHED_FIFO {priority} permitted"))

    t = threading.Thread(target=body, name="rt-probe")
    t.start()
    t.join()
    return result[0] if result else (False, "probe thread failed")


# --- CAN socket receive buffer -------------------------------------------------------------------


def tune_can_socket(bus_or_socket: object, rcvbuf_bytes: int = 4 << 20) -> int:
    """Ask for an ``SO_RCVBUF`` of ``rcvbuf_bytes`` on a python-can SocketCAN bus (or raw socket).

    The kernel caps the request at ``net.core.rmem_max`` (deploy/sysctl.d/60-anklebot-hil.conf) and
    reports double the value (bookkeeping overhead). When a CAN_RAW socket's buffer is full, frames
    are dropped silently, so a too-small result is logged as a warning. Returns the effective size
    (as reported by the kernel); 0 when the bus has no socket (virtual bus, other interface).
    """
    sock = (
        bus_or_socket if isinstance(bus_or_socket, socket.socket) else getattr(bus_or_socket, "socket", None)
    )
    if not isinstance(sock, socket.socket):
        return 0
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
    except OSError as exc:
        log.warning("SO_RCVBUF %d on the CAN socket failed: %s", rcvbuf_bytes, exc)
    effective = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
    if effective < rcvbuf_bytes:
        log.warning(
            "CAN socket receive buffer is %d bytes, asked for %d: capped by net.core.rmem_max; frames are "
            "dropped silently when it overflows. Fix: install deploy/sysctl.d/60-anklebot-hil.conf",
            effective,
            rcvbuf_bytes,
        )
    return effective
