"""Who may talk to the dashboard, and who may command through it (pure checks; docs/dashboard.md).

- ``Host`` must name the socket the request came in on: ``localhost``, the local address of the
  connection, or the ``--listen`` host, with the local port. Anything else is a DNS-rebinding
  attempt (a foreign name resolving to this address) and gets 421.
- ``Origin``, when sent, must be the served origin ``http://<Host>``: on every WebSocket upgrade and
  every request other than GET/HEAD (403 otherwise). Browsers always send it on both. Without it,
  a WebSocket upgrade carrying ``Sec-Fetch-*`` headers (a browser) is refused; a client without
  them (a script: aiohttp, websockets) is not a browser page another site could drive, and it gets
  what its token gives it, like any page.
- The per-start token (``secrets``), compared with :func:`hmac.compare_digest`, is what makes a page
  an operator page: given once in the URL, then kept in an HttpOnly, SameSite=Strict cookie.
"""

from __future__ import annotations

import hmac
import ipaddress
import secrets
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

#: methods that never change anything here (no Origin needed)
SAFE_METHODS = frozenset({"GET", "HEAD"})


def new_token() -> str:
    """The per-start access token: 24 random URL-safe characters (144 bits)."""
    return secrets.token_urlsafe(18)


def token_ok(given: str | None, token: str | None) -> bool:
    """Constant-time comparison; False when either side is missing."""
    if not given or token is None:
        return False
    return hmac.compare_digest(given.encode(), token.encode())


def cookie_name(port: int) -> str:
    """One cookie per dashboard port (browsers share cookies across the ports of one host)."""
    return f"anklebot_dashboard_{port}"


def is_loopback(host: str) -> bool:
    """``localhost`` or a loopback address (127.0.0.0/8, ::1); a name is not resolved."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def host_literal(host: str) -> str:
    """``::1`` -> ``[::1]`` (how an IPv6 address appears in Host, Origin and URLs); names lower-cased."""
    try:
        ip = ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        return host.lower()
    return f"[{ip.compressed}]" if ip.version == 6 else ip.compressed


def split_host(value: str, default_port: int = 80) -> tuple[str, int] | None:
    """``HOST[:PORT]`` (``[v6]:PORT`` too) -> (host literal, port); None if malformed."""
    host, port = value.strip(), default_port
    if host.startswith("["):
        end = host.find("]")
        if end < 0:
            return None
        rest, host = host[end + 1 :], host[: end + 1]
        if rest:
            if not rest.startswith(":"):
                return None
            host_port = rest[1:]
            if not host_port.isdigit():
                return None
            port = int(host_port)
    elif ":" in host:
        host, _, p = host.rpartition(":")
        if not p.isdigit():
            return None
        port = int(p)
    if not host or not 0 < port < 65536:
        return None
    return host_literal(host), port


def host_allowed(host_header: str | None, local_ip: str, local_port: int, names: Iterable[str]) -> bool:
    """``Host`` names this socket: localhost, the connection's local address or a listen name, same port."""
    got = split_host(host_header or "")
    if got is None:
        return False
    allowed = {"localhost", host_literal(local_ip), *(host_literal(n) for n in names)}
    return got[1] == local_port and got[0] in allowed


def origin_allowed(origin: str, host_header: str) -> bool:
    """``Origin`` is the served origin ``http://<Host>`` (same host literal and port)."""
    scheme, sep, rest = origin.partition("://")
    if not sep or scheme.lower() != "http" or "/" in rest:
        return False
    a, b = split_host(rest), split_host(host_header)
    return a is not None and a == b


def is_browser(headers: Mapping[str, str]) -> bool:
    """A browser context: it sends ``Sec-Fetch-*`` metadata (every current browser does)."""
    return any(k.lower().startswith("sec-fetch-") for k in headers)


@dataclass(frozen=True)
class Access:
    """The dashboard's access policy for one start.

    ``token``: the per-start secret (None: no page can authenticate). ``operator``: authenticated pages
    get the controls (``--operator``); otherwise every page is read-only. ``private``: every request
    needs the token (a non-loopback ``--listen``). ``names``: the ``--listen`` host, accepted in Host."""

    token: str | None = None
    operator: bool = False
    private: bool = False
    names: tuple[str, ...] = ()

    def read_only_reason(self, authenticated: bool) -> str | None:
        """Why a page may not command (None: it may)."""
        if not self.operator:
            return "read-only dashboard: started without --operator, so it sends no commands"
        if not authenticated:
            return (
                "read-only page: open the operator URL printed at start (it carries ?token=) to send commands"
            )
        return None
