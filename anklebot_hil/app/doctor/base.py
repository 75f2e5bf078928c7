"""What every check shares: the :class:`Check` result and the :class:`Host` readers the tests replace.

Each check returns a :class:`Check` (ok / warn / fail + a fix hint). ``fail`` means the service would
not start or not work; ``warn`` means it would run with worse timing or less robustness. The checks are
pure functions over a :class:`Host` of injectable readers, so the tests fake ``/sys``, ``/proc``, ``ip``
and sockets.
"""

from __future__ import annotations

import errno
import os
import resource
import shutil
import socket
import subprocess
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

Status = Literal["ok", "warn", "fail"]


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
