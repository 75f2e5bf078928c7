"""The checks of what the daemon reads and writes: the log directory, python-can, the DBC and device
profile, and which build of the hot path runs."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import TYPE_CHECKING

from pydantic import ValidationError

from anklebot_hil.app.doctor.base import Check, Host, _read
from anklebot_hil.app.doctor.settings import Settings

if TYPE_CHECKING:
    from anklebot_hil.device.protocol import Protocol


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

    from anklebot_hil.device.profile import (
        DEFAULT_PROFILE,
        Profile,
        ProfileError,
        format_validation_error,
        load_profile,
    )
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
        data = tomllib.loads(text)
        can = data.get("can")
        if isinstance(can, dict) and can.get("protocol", "dbc") != "dbc":  # its protocol's own loader
            p = load_profile(profile)
        else:
            p = Profile.model_validate({**data, "source": "file"})
        out.append(Check("device profile", "ok", f"{profile} ({p.name})"))
    except ValidationError as err:
        out.append(Check("device profile", "fail", format_validation_error(profile, err), "fix the profile"))
    except ProfileError as exc:
        out.append(Check("device profile", "fail", str(exc), "fix the profile"))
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
