"""Who sent a command: what Zenoh authenticated, never a value the sender writes (docs/security.md).

An operator sends ``verb`` to ``cmd/<verb>/<user>``. Zenoh's access control admits that key only
from a peer authenticated as ``<user>`` (usrpwd user name or certificate CN;
``io.security.credentials.bind_command_keys``), so the last key chunk *is* the authenticated
identity. The sender's Zenoh id comes from its attachment; when it claims one, it must be a peer
connected to the daemon (under mTLS: over a link authenticated as the same CN). Anything else is
refused with the reason (:attr:`Identity.refusal`). Without access control nobody is authenticated:
every sender is the one anonymous identity. The Zenoh side: io/streaming/command_server.py.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Identity:
    """Who sent a command (:func:`identify`): ``user`` as Zenoh authenticated it,
    the sender's Zenoh id, ``verified`` (both checked), or the ``refusal`` reason."""

    user: str | None  # authenticated (the ACL admitted the command's key only from this identity)
    zid: str | None  # the sender's session, from its attachment (checked: a connected peer)
    verified: bool
    claimed: str | None = None  # the user the command's key names (what the sender wrote)
    refusal: str | None = None  # why the identity is not verified: the command is refused

    def as_dict(self) -> dict:
        return {"user": self.user, "zid": self.zid, "verified": self.verified, "claimed": self.claimed}


def identify(
    key_user: str | None,
    zid: str | None,
    users: Iterable[str] | None,
    link: Callable[[str], tuple[bool, str | None]],
) -> Identity:
    """Who sent a command whose key names ``key_user`` and whose attachment names ``zid``.

    ``users``: the command identities the daemon's ACL binds to their keys (None: no access control,
    the anonymous identity); ``link(zid) -> (connected, auth_identifier)``."""
    if users is None:
        return Identity(user=None, zid=zid, verified=False, claimed=key_user)
    known = key_user is not None and key_user in set(users)
    refusal = None
    if key_user is None:
        refusal = "the key names no sender: send to cmd/<verb>/<your user name> (send_command does)"
    elif not known:
        refusal = f"{key_user!r} is not a command identity of the daemon's access control"
    elif zid is not None:  # no zid claimed: the user alone (e.g. a plain ``get``), audited zid null
        connected, auth = link(zid)
        if not connected:
            refusal = f"zid {zid} is not a peer connected to the daemon"
        elif auth is not None and auth != key_user:
            refusal = f"zid {zid} is connected over a link authenticated as {auth!r}, not {key_user!r}"
    return Identity(
        user=key_user if known else None,
        zid=zid,
        verified=refusal is None,
        claimed=key_user,
        refusal=refusal,
    )
