"""Zenoh session configuration: from a JSON5 file (``zenoh.Config.from_file``) plus overrides."""

from __future__ import annotations

import socket
from collections.abc import Sequence
from pathlib import Path

import orjson
import zenoh

from anklebot_hil.device.resources import DEFAULT_ZENOH_CONFIG as DEFAULT_CONFIG_PATH

#: Same content as config/zenoh-default.json5 (used when the package is installed without it).
DEFAULT_CONFIG_JSON5 = """{
  mode: "peer",
  listen: { endpoints: ["tcp/127.0.0.1:7447"] },
  connect: { endpoints: [] },
  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },
}"""


def load_config(
    path: str | Path | None = None,
    *,
    mode: str | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
) -> zenoh.Config:
    """Config from ``path`` (default: config/zenoh-default.json5), then explicit overrides."""
    if path is None and not DEFAULT_CONFIG_PATH.exists():
        cfg = zenoh.Config.from_json5(DEFAULT_CONFIG_JSON5)
    else:
        p = Path(path) if path is not None else DEFAULT_CONFIG_PATH
        if not p.exists():
            raise FileNotFoundError(f"{p}: zenoh config not found")
        cfg = zenoh.Config.from_file(str(p))
    if mode is not None:
        cfg.insert_json5("mode", orjson.dumps(mode).decode())
    if listen is not None:
        cfg.insert_json5("listen/endpoints", orjson.dumps(list(listen)).decode())
    if connect is not None:
        cfg.insert_json5("connect/endpoints", orjson.dumps(list(connect)).decode())
    return cfg


def client_config(connect: str | Sequence[str]) -> zenoh.Config:
    """A client session (listens nowhere, no multicast) connecting to ``connect``: monitors, tests."""
    eps = [connect] if isinstance(connect, str) else list(connect)
    return zenoh.Config.from_json5(
        orjson.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": eps},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        ).decode()
    )


def as_config(config: str | Path | zenoh.Config | None) -> zenoh.Config:
    return config if isinstance(config, zenoh.Config) else load_config(config)


def endpoint_listening(endpoint: str, timeout_s: float = 1.0) -> bool | None:
    """Whether something accepts connections at a Zenoh endpoint (``tcp/``, ``tls/``, ``ws/``: a TCP
    connect; ``unixsock-stream/``: a Unix socket connect); None for protocols it cannot probe (QUIC, UDP).

    Tells a refused Zenoh login (a listener that closed the handshake) from no listener at all."""
    proto, _, addr = endpoint.partition("/")
    addr = addr.split("#", 1)[0].split("?", 1)[0]
    try:
        if proto in ("tcp", "tls", "ws"):
            host, _, port = addr.rpartition(":")
            with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
                return True
        if proto == "unixsock-stream":
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.settimeout(timeout_s)
                s.connect(addr)
                return True
    except (OSError, ValueError):
        return False
    return None


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 right now (tests, benchmarks, demos on one machine)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_loopback_config(path: Path, port: int) -> Path:
    """A peer config listening on tcp/127.0.0.1:PORT only, multicast and gossip scouting off."""
    path.write_text(
        orjson.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                "connect": {"endpoints": []},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        ).decode()
    )
    return path


def write_peer_config(path: Path, connect: str) -> Path:
    """A peer that listens nowhere and connects to ``connect``, scouting off, no credentials: a
    dashboard (``--zenoh-config``) on a daemon whose config has no access control (tests, benchmarks)."""
    path.write_text(
        orjson.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": []},
                "connect": {"endpoints": [connect]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        ).decode()
    )
    return path
