"""``anklebot-hil doctor``: check that this host can run the daemon, and say what to fix.

One module per group of checks, each a pure function of a :class:`Host` (injectable readers) and the
:class:`Settings` of the one validated daemon config: ``can`` (SocketCAN, the interface, receive
buffers), ``realtime`` (SCHED_FIFO, memory lock, CPUs, preemption, timers), ``zenoh`` (the JSON5
config's endpoints; only loopback ones are probed), ``files`` (log directory, python-can, DBC, profile,
hot-path build) and ``canopen`` (a CANopen profile's scaling and PDO mapping against its EDS). Exit 1
if any check fails.
"""

from __future__ import annotations

import sys
from pathlib import Path

from anklebot_hil.app.dashboard.access import is_loopback
from anklebot_hil.app.doctor.base import Check, Host, Status, measure_sleep_overshoot_us
from anklebot_hil.app.doctor.can import RCVBUF_WANTED, check_interface, check_rcvbuf, check_socketcan
from anklebot_hil.app.doctor.canopen import check_canopen
from anklebot_hil.app.doctor.files import check_device_files, check_hot_path, check_log_dir, check_python_can
from anklebot_hil.app.doctor.realtime import (
    check_cpu,
    check_memlock,
    check_preempt,
    check_sched,
    check_timers,
)
from anklebot_hil.app.doctor.settings import Settings, load_settings
from anklebot_hil.app.doctor.zenoh import check_zenoh, zenoh_endpoints

__all__ = [
    "RCVBUF_WANTED",
    "Check",
    "Host",
    "Settings",
    "Status",
    "is_loopback",
    "load_settings",
    "main",
    "measure_sleep_overshoot_us",
    "run_checks",
    "run_doctor",
    "zenoh_endpoints",
    "check_device_files",
    "check_hot_path",
]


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
    out += check_canopen(settings)
    out.append(check_hot_path())
    return out


def run_doctor(
    config_path: str | Path | None = None, host: Host | None = None, profile: str | Path | None = None
) -> tuple[int, list[str]]:
    """Check this host for the daemon: (exit code, report lines). Exit 1 if any check fails.
    ``profile`` replaces the config's device profile (``doctor --profile``)."""
    settings, cfg_check = load_settings(config_path)
    if profile is not None:
        settings.profile = Path(profile)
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
    """``python -m anklebot_hil.app.doctor [--config FILE] [--profile FILE]``."""
    import argparse

    ap = argparse.ArgumentParser(prog="anklebot-hil doctor", description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--config", "-c", default=None, help="daemon config (TOML)")
    ap.add_argument("--profile", default=None, help="device profile (TOML; default: the config's)")
    args = ap.parse_args(argv)
    code, lines = run_doctor(args.config, profile=args.profile)
    print("\n".join(lines))
    return code


if __name__ == "__main__":
    sys.exit(main())
