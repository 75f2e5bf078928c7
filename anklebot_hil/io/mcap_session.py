"""A session log's identity: its file name, its compression and its ``session`` metadata record.

The metadata (profile, user, experiment, configuration, software versions, feed-forward on/off: the
design notes require the latter in every log) is written by :class:`~anklebot_hil.io.mcap_log.McapLogger`
and read back by ``analyze``, ``replay`` and ``recover`` (:func:`profile_of_log`).
"""

from __future__ import annotations

import platform
from collections.abc import Mapping
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import orjson
from mcap.writer import CompressionType

from anklebot_hil.core.record import record_fields

#: Keys every session log's metadata must carry (the design notes: feed-forward on/off).
REQUIRED_METADATA = ("friction_feedforward", "gravity_feedforward")


def pkg_version(name: str) -> str:
    try:
        return version(name)
    except PackageNotFoundError:
        return "unknown"


def pick_compression(name: str = "auto") -> CompressionType:
    """``auto``: zstd if the ``zstandard`` package is importable, else lz4 (``lz4``), else none."""
    name = name.lower()
    if name == "auto":
        try:
            import zstandard  # noqa: F401

            return CompressionType.ZSTD
        except ImportError:
            pass
        try:
            import lz4.frame  # noqa: F401

            return CompressionType.LZ4
        except ImportError:
            return CompressionType.NONE
    return {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[name]


def session_filename(device_id: str, when: datetime | None = None) -> str:
    """``<device_id>_<YYYYmmddTHHMMSSZ>.mcap`` (UTC)."""
    when = (when or datetime.now(UTC)).astimezone(UTC)
    return f"{device_id}_{when.strftime('%Y%m%dT%H%M%SZ')}.mcap"


def metadata_value(v: Any) -> str:
    """A metadata value as MCAP stores it: a string as is, a model or structure as JSON."""
    if isinstance(v, str):
        return v
    if hasattr(v, "model_dump"):
        return orjson.dumps(v.model_dump(mode="json")).decode()
    return orjson.dumps(v, default=str).decode()


def build_session_metadata(
    profile: Any = None,
    *,
    user: int | str | None = None,
    experiment: int | None = None,
    config: Any = None,
    device_id: str | None = None,
    friction_feedforward: bool | None = None,
    gravity_feedforward: bool | None = None,
    extra: Mapping[str, Any] | None = None,
) -> dict[str, str]:
    """The ``session`` metadata record (all values strings; JSON for structures).

    Feed-forward flags default to the profile's ``controller`` section; pass them explicitly if
    the daemon's configuration overrides the profile.
    """
    ctrl = getattr(profile, "controller", None)
    ff = (
        friction_feedforward
        if friction_feedforward is not None
        else getattr(ctrl, "friction_feedforward", None)
    )
    gf = (
        gravity_feedforward if gravity_feedforward is not None else getattr(ctrl, "gravity_feedforward", None)
    )
    md: dict[str, Any] = {
        "device_id": device_id or "",
        "profile_name": getattr(profile, "name", "") or "",
        "profile": profile if profile is not None else "",
        "user": "" if user is None else user,
        "experiment": "" if experiment is None else experiment,
        "configuration": config if config is not None else "",
        "friction_feedforward": "unknown" if ff is None else str(bool(ff)).lower(),
        "gravity_feedforward": "unknown" if gf is None else str(bool(gf)).lower(),
        "friction_feedforward_fraction": getattr(ctrl, "friction_feedforward_fraction", ""),
        "software_version": pkg_version("anklebot-hil"),
        "python": platform.python_version(),
        "mcap_version": pkg_version("mcap"),
        "zenoh_version": pkg_version("eclipse-zenoh"),
        "host": platform.node(),
        "record_fields": ",".join(record_fields()),
        "start_utc": datetime.now(UTC).isoformat(),
        "time_base": "log_time = controller time t_s in ns (simulated time in lockstep)",
    }
    if extra:
        md.update(extra)
    return {k: metadata_value(v) for k, v in md.items()}


def profile_of_log(md: Mapping[str, str]) -> str:
    """``NAME (embedded in the log; written from PATH)``: the profile a session log was recorded with."""
    path = md.get("profile_path") or ""
    if not path:
        try:
            cfg = orjson.loads(md.get("configuration") or "{}")
        except orjson.JSONDecodeError:
            cfg = {}
        path = (cfg.get("profile_path") or "") if isinstance(cfg, dict) else ""
    name = md.get("profile_name") or "?"
    return f"{name} (embedded in the log" + (f"; written from {path})" if path else ")")
