"""Checks before anything is started: files that must exist, output directories that must be usable,
a user that must be in the profile. Each failure is one ``FILE: field: reason`` line
(:class:`~anklebot_hil.device.profile.ProfileError`); ``run``, ``demo`` and ``doctor`` share them, so
the service refuses to start (exit 2) with the same message ``doctor --config`` prints.
"""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path

from anklebot_hil.app.config import DaemonConfig
from anklebot_hil.device.profile import Profile, ProfileError
from anklebot_hil.device.protocol import DEFAULT_DBC, ProtocolError, load_dbc


def check_user(profile: Profile, user: int, source: Path | str, field: str) -> None:
    """``user`` must be one of the profile's users."""
    if str(user) not in profile.users:
        have = ", ".join(sorted(profile.users, key=lambda k: (len(k), k)))
        raise ProfileError(
            f"{source}: {field}: user {user} is not in profile {profile.name!r} (users: {have})"
        )


def check_file(path: Path | str, source: Path | str, field: str) -> None:
    """An input file that must exist and be readable."""
    p = Path(path)
    if not p.exists():
        raise ProfileError(f"{source}: {field}: {p}: file not found")
    if not p.is_file():
        raise ProfileError(f"{source}: {field}: {p}: not a file")
    if not os.access(p, os.R_OK):
        raise ProfileError(f"{source}: {field}: {p}: not readable")


def check_dbc(
    path: Path = DEFAULT_DBC, source: Path | str = "installation", field: str = "protocol DBC"
) -> None:
    """A DBC that must exist and load: the packaged one (missing or broken means a damaged install) or
    the config's ``[bus].dbc``."""
    check_file(path, source, field)
    try:
        load_dbc(path)
    except ProtocolError as exc:
        raise ProfileError(f"{source}: {field}: {exc}") from None


def check_output_dir(path: Path | str, source: Path | str, field: str) -> None:
    """Create ``path`` if needed and prove a file can be written there (a file, a path under a file,
    /proc, a read-only mount are all refused here, not by a traceback later)."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ProfileError(f"{source}: {field}: {p}: exists and is not a directory") from None
    except NotADirectoryError:
        raise ProfileError(f"{source}: {field}: {p}: a parent is a file, not a directory") from None
    except OSError as exc:
        raise ProfileError(f"{source}: {field}: {p}: cannot create: {_reason(exc)}") from None
    if not p.is_dir():
        raise ProfileError(f"{source}: {field}: {p}: not a directory")
    try:
        with tempfile.TemporaryFile(dir=p):
            pass
    except OSError as exc:
        raise ProfileError(f"{source}: {field}: {p}: not writable: {_reason(exc)}") from None


def _reason(exc: OSError) -> str:
    return exc.strerror or errno.errorcode.get(exc.errno or 0, str(exc))


def check_not_unsafe(profile: Profile, profile_path: Path | str) -> None:
    """The service never runs a profile whose safety bounds are lifted (device/bounds.py)."""
    if profile.unsafe_for_testing:
        raise ProfileError(
            f"{profile_path}: unsafe_for_testing: true is outside the allowed range [false] (lifts the "
            "safety bounds: tests and demo only, the service refuses to start with it)"
        )


def preflight_config(
    cfg: DaemonConfig, profile: Profile, source: Path | str, check_dirs: bool = True
) -> None:
    """Everything ``run --config`` needs that validation of the file alone cannot see (``doctor``
    passes ``check_dirs=False``: it must not create the log directory)."""
    check_not_unsafe(profile, cfg.profile)
    check_dbc()
    if cfg.bus.dbc is not None:
        check_dbc(cfg.bus.dbc, source, "bus.dbc")
    check_user(profile, cfg.experiment.user, source, "experiment.user")
    if cfg.zenoh.enabled:
        check_file(cfg.zenoh.config, source, "zenoh.config")
    if cfg.log.enabled and check_dirs:
        check_output_dir(cfg.log.dir, source, "log.dir")


def preflight_demo(
    profile: Profile,
    profile_path: Path | str,
    user: int,
    output: Path,
    zenoh: bool,
    zenoh_config: Path | None,
) -> None:
    """What ``demo`` needs before the I/O process and the emulator start."""
    check_dbc()
    check_user(profile, user, profile_path, "--user")
    if zenoh and zenoh_config is not None:
        check_file(zenoh_config, "command line", "--zenoh-config")
    check_output_dir(output, "command line", "--output")
