"""The daemon config the checks read: the one validated by ``app/config.py`` (``load_config``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from anklebot_hil.app.config import DaemonConfig, LoopConfig, load_config
from anklebot_hil.app.doctor.base import Check
from anklebot_hil.device.profile import ProfileError, load_profile

_LOOP = LoopConfig()


@dataclass
class Settings:
    """The config values the checks need. Built from a :class:`DaemonConfig` (:meth:`of`); without
    ``--config`` the target is the lab service of ``deploy/daemon.toml`` (SocketCAN ``can0`` at
    1 Mbit/s, the schema's ``[loop]`` defaults, the built-in Zenoh session, no log directory)."""

    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int | None = 1_000_000
    fd: bool = False
    rate_hz: float = _LOOP.rate_hz
    cpu: int | None = _LOOP.cpu
    sched_priority: int = _LOOP.sched_priority
    lock_memory: bool = _LOOP.lock_memory
    zenoh_enabled: bool = True
    zenoh_config: Path | None = None
    log_dir: Path | None = None
    source: str = "defaults (no --config)"
    dbc: Path | None = None  # None: the packaged anklebot.dbc
    profile: Path | None = None  # None: the packaged anklebot.toml

    @classmethod
    def of(cls, cfg: DaemonConfig, source: str) -> Settings:
        """What ``cfg`` sets; the bit rate, if ``[bus]`` has none, is the (loadable) profile's."""
        return cls(
            interface=cfg.bus.interface,
            channel=cfg.bus.channel,
            bitrate=cfg.bus.bitrate if cfg.bus.bitrate is not None else _profile_bitrate(cfg.profile),
            fd=bool(cfg.bus.fd),
            rate_hz=cfg.loop.rate_hz,
            cpu=cfg.loop.cpu,
            sched_priority=cfg.loop.sched_priority,
            lock_memory=cfg.loop.lock_memory,
            zenoh_enabled=cfg.zenoh.enabled,
            zenoh_config=cfg.zenoh.config,
            log_dir=cfg.log.dir if cfg.log.enabled else None,
            source=source,
            dbc=cfg.bus.dbc,
            profile=cfg.profile,
        )


def _profile_bitrate(profile: Path) -> int | None:
    try:
        return load_profile(profile).can.bitrate
    except (ProfileError, OSError):
        return None


def load_settings(config_path: str | Path | None) -> tuple[Settings, Check]:
    """Settings from the daemon config, and the check saying whether it loads (and passes ``run``'s
    preflight: the same refusal, one line per problem)."""
    if config_path is None:
        return Settings(), Check(
            "config",
            "warn",
            "no --config given: checking defaults (socketcan can0)",
            "pass --config /etc/anklebot-hil/daemon.toml",
        )
    from anklebot_hil.app.preflight import preflight_config

    path = Path(config_path)
    s = Settings(source=str(path))  # the file's settings once loaded: later checks use them even if
    try:  # the preflight below refuses (e.g. a missing [bus].dbc)
        cfg = load_config(path)
        s = Settings.of(cfg, str(path))
        if Path(cfg.profile).exists():  # the same refusal as `run` (dirs: doctor's own checks)
            preflight_config(cfg, load_profile(cfg.profile), path, check_dirs=False)
    except (ProfileError, OSError) as exc:
        msg = str(exc) if isinstance(exc, ProfileError) else f"{path}: {exc}"  # as `run` prints it
        return s, Check("config", "fail", msg, "fix the config file (schema: anklebot_hil/app/config.py)")
    return s, Check("config", "ok", f"{path} loaded ({s.interface} {s.channel}, {s.rate_hz:g} Hz)")
