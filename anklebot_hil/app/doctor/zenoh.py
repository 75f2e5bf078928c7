"""The Zenoh check: the endpoints of the daemon's JSON5 config (read with ``json5``).

Network rule: only loopback Zenoh endpoints are ever connected to; any other endpoint is reported,
never probed.
"""

from __future__ import annotations

from typing import Any

import json5

from anklebot_hil.app.dashboard.access import is_loopback
from anklebot_hil.app.doctor.base import Check, Host, Status
from anklebot_hil.app.doctor.settings import Settings


def _endpoints(cfg: dict[str, Any], key: str) -> list[str]:
    section = cfg.get(key)
    eps = section.get("endpoints", []) if isinstance(section, dict) else []
    if isinstance(eps, dict):  # zenoh 1.x: per-mode lists, e.g. {router: [...], peer: [...]}
        eps = [e for v in eps.values() if isinstance(v, list) for e in v]
    return [e for e in eps if isinstance(e, str)] if isinstance(eps, list) else []


def zenoh_endpoints(text: str) -> tuple[str, list[str], list[str]]:
    """(mode, connect endpoints, listen endpoints) of a Zenoh JSON5 config; ``ValueError`` if it is
    not JSON5."""
    cfg = json5.loads(text)
    if not isinstance(cfg, dict):
        raise ValueError("not a JSON5 object")
    mode = cfg.get("mode", "peer")
    return (mode if isinstance(mode, str) else "peer"), _endpoints(cfg, "connect"), _endpoints(cfg, "listen")


def _split_endpoint(ep: str) -> tuple[str, str, int | None]:
    proto, _, rest = ep.partition("/")
    rest = rest.split("#", 1)[0].split("?", 1)[0]
    hostpart, _, port = rest.rpartition(":")
    hostpart = hostpart.strip("[]")
    return proto, hostpart, int(port) if port.isdigit() else None


def check_zenoh(host: Host, s: Settings) -> list[Check]:
    if not s.zenoh_enabled:
        return [Check("Zenoh", "ok", "disabled in the config")]
    if s.zenoh_config is None:
        return [Check("Zenoh", "ok", "built-in default session (loopback peer)")]
    text = host.read(str(s.zenoh_config))
    if text is None:
        return [Check("Zenoh", "fail", f"config {s.zenoh_config} not readable", "fix [zenoh].config")]
    try:
        mode, connect, listen = zenoh_endpoints(text)
    except ValueError as exc:
        return [
            Check("Zenoh", "fail", f"config {s.zenoh_config}: not valid JSON5: {exc}", "fix [zenoh].config")
        ]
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
