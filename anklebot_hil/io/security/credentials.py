"""Zenoh credentials for the two roles, and the session configs built from them.

Roles (enforced by Zenoh's ``access_control`` on the daemon's session, see ``config/zenoh-default.json5``):

- ``observer``: subscribe to state/estimates/safety, query ``status``, watch the ``alive`` token;
- ``operator``: additionally query ``cmd/<verb>/<its user name>`` (:func:`bind_command_keys`).

Only the daemon's own session puts, replies and declares the ``alive`` token and queryables.

Files in the credentials directory (``$ANKLEBOT_HIL_CREDENTIALS_DIR``, else
``$XDG_CONFIG_HOME/anklebot-hil``, else ``~/.config/anklebot-hil``), created by
``anklebot-hil credentials init`` or on the daemon's first start:

- ``zenoh-users.txt`` (0600): the daemon's usrpwd dictionary, ``user:password`` lines;
- ``operator.json`` (0600): ``{"user": "operator", "password": ...}``, read by operator tools;
- ``observer.json`` (0640): the observer's credential (group-readable for dashboards).
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path

import orjson
import zenoh

from anklebot_hil.io.atomic import write_atomic

OPERATOR_USER = "operator"
OBSERVER_USER = "observer"
USERS_FILE = "zenoh-users.txt"
MODES = {OPERATOR_USER: 0o600, OBSERVER_USER: 0o640}
_SCOUTING_OFF = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def credentials_dir(path: str | Path | None = None) -> Path:
    """The credentials directory: ``path``, else the environment / XDG default (see module doc)."""
    if path is not None:
        return Path(path)
    env = os.environ.get("ANKLEBOT_HIL_CREDENTIALS_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CONFIG_HOME")
    return (Path(xdg) if xdg else Path.home() / ".config") / "anklebot-hil"


def _write_private(path: Path, data: bytes, mode: int) -> None:
    """Create ``path`` with ``mode`` from the start (no window where it is world-readable), atomically."""
    write_atomic(path, data, mode)  # a temporary file created 0600, then ``mode``, renamed over ``path``


def init_credentials(directory: str | Path | None = None, *, force: bool = False) -> Path:
    """Create operator + observer credentials and the daemon's dictionary (idempotent unless ``force``).

    Returns the directory. Passwords are 32 random URL-safe characters (``secrets``)."""
    d = credentials_dir(directory)
    users = d / USERS_FILE
    if users.exists() and not force:
        return d
    d.mkdir(parents=True, exist_ok=True, mode=0o750)
    pw = {u: secrets.token_urlsafe(24) for u in MODES}
    for user, mode in MODES.items():
        _write_private(d / f"{user}.json", orjson.dumps({"user": user, "password": pw[user]}), mode)
    _write_private(users, "".join(f"{u}:{p}\n" for u, p in pw.items()).encode(), 0o600)
    return d


def check_private(path: Path, max_mode: int = 0o600) -> None:
    """Refuse a credential file others may read or that another user owns (like ssh does)."""
    st = path.stat()
    if st.st_mode & 0o777 & ~max_mode:
        raise PermissionError(f"{path}: mode {st.st_mode & 0o777:o} is too open (want {max_mode:o})")
    if st.st_uid != os.getuid():
        raise PermissionError(f"{path}: owned by uid {st.st_uid}, not by this user ({os.getuid()})")


def load_credential(role: str = OPERATOR_USER, directory: str | Path | None = None) -> dict:
    """``{"user", "password"}`` of ``role`` from the credentials directory (permissions checked)."""
    if role not in MODES:
        raise ValueError(f"role {role!r}: expected one of {sorted(MODES)}")
    path = credentials_dir(directory) / f"{role}.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no {role} credential (run `anklebot-hil credentials init`)")
    check_private(path, MODES[role])
    cred = orjson.loads(path.read_bytes())
    if not isinstance(cred, dict) or not {"user", "password"} <= cred.keys():
        raise ValueError(f"{path}: expected {{'user': ..., 'password': ...}}")
    return {"user": str(cred["user"]), "password": str(cred["password"])}


def role_zenoh_config(
    role: str, connect: str | list[str], directory: str | Path | None = None
) -> zenoh.Config:
    """A client session for ``role`` (usrpwd from the credential file), connecting to ``connect``."""
    cred = load_credential(role, directory)
    eps = [connect] if isinstance(connect, str) else list(connect)
    return zenoh.Config.from_json5(
        orjson.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": eps},
                "scouting": _SCOUTING_OFF,
                "transport": {"auth": {"usrpwd": cred}},
            }
        ).decode()
    )


def operator_zenoh_config(
    connect: str | list[str] = "tcp/127.0.0.1:7447", directory: str | Path | None = None
) -> zenoh.Config:
    """Operator session config from the credential file: for dashboards, examples, scripts."""
    return role_zenoh_config(OPERATOR_USER, connect, directory)


def observer_zenoh_config(
    connect: str | list[str] = "tcp/127.0.0.1:7447", directory: str | Path | None = None
) -> zenoh.Config:
    """Read-only session config (the daemon refuses commands from it)."""
    return role_zenoh_config(OBSERVER_USER, connect, directory)


def secure_daemon_config(cfg: zenoh.Config, directory: str | Path | None = None) -> zenoh.Config:
    """The daemon's session. With ``access_control`` enabled: (1) when its subjects use usrpwd and
    the config names no dictionary, point ``transport/auth/usrpwd/dictionary_file`` at the credentials
    (created on first start); (2) bind each command identity to its own key (:func:`bind_command_keys`).
    Configs without access control are left as they are."""
    acl = orjson.loads(cfg.get_json("access_control"))
    if not acl or not acl.get("enabled"):
        return cfg
    uses_usrpwd = any(s.get("usernames") for s in acl.get("subjects") or [])
    has_dict = orjson.loads(cfg.get_json("transport/auth/usrpwd/dictionary_file"))
    if uses_usrpwd and not has_dict:
        d = init_credentials(directory)
        users = d / USERS_FILE
        check_private(users)
        cfg.insert_json5("transport/auth/usrpwd/dictionary_file", orjson.dumps(str(users)).decode())
    cfg.insert_json5("access_control", orjson.dumps(bind_command_keys(acl)).decode())
    return cfg


def _command_identities(acl: dict) -> list[tuple[str, dict]]:
    """``(name, subject)`` for each identity a policy with a ``cmd`` rule admits: one per username of
    a subject (usrpwd), else one per certificate CN (mTLS). Subjects naming neither are skipped."""
    rules = {r["id"] for r in acl.get("rules") or [] if any("/cmd" in k for k in r.get("key_exprs") or [])}
    subjects = {s["id"]: s for s in acl.get("subjects") or []}
    out: list[tuple[str, dict]] = []
    for pol in acl.get("policies") or []:
        if rules & set(pol.get("rules") or []):
            for sid in pol.get("subjects") or []:
                s = subjects.get(sid, {})
                kind = "usernames" if s.get("usernames") else "cert_common_names"
                out += [(str(n), {**s, kind: [n]}) for n in s.get(kind) or []]
    return out


def bind_command_keys(acl: dict) -> dict:
    """``acl`` plus, for every command identity ``<name>``, a subject matching exactly that identity
    and a rule letting it (and nobody else) query ``anklebot/*/cmd/*/<name>`` (the replies go out
    under the config's own egress rule).

    The daemon takes a command's sender from that last key chunk: Zenoh's ACL admitted the query
    only from a peer authenticated as ``<name>`` (zenoh-python tells a queryable nothing else about
    who sent a query: ``Query.source_info`` and the attachment are written by the sender)."""
    from anklebot_hil.io.streaming.keys import check_device_id

    ids = [(n, s) for n, s in _command_identities(acl) if not str(s["id"]).startswith("cmd-as-")]
    rules = [r for r in acl.get("rules") or [] if not str(r["id"]).startswith("cmd-as-")]
    subjects = [s for s in acl.get("subjects") or [] if not str(s["id"]).startswith("cmd-as-")]
    policies = [p for p in acl.get("policies") or [] if not str(p.get("id", "")).startswith("cmd-as-")]
    for name, subject in ids:
        try:
            check_device_id(name)
        except ValueError:
            raise ValueError(
                f"access_control subject {subject['id']!r}: command identity {name!r} must be one "
                "key chunk (no '/*$?#@ ')"
            ) from None
        sid = f"cmd-as-{name}"
        if any(s["id"] == sid for s in subjects):
            continue  # the same name as a username and as a CN: one key, both bound to it
        rules.append(
            {
                "id": sid,
                "permission": "allow",
                "flows": ["ingress"],
                "messages": ["query"],
                "key_exprs": [f"anklebot/*/cmd/*/{name}"],
            }
        )
        subjects.append({**subject, "id": sid})
        policies.append({"id": sid, "rules": [sid], "subjects": [sid]})
    return {**acl, "rules": rules, "subjects": subjects, "policies": policies}


def command_users(cfg: zenoh.Config) -> list[str] | None:
    """User names / certificate CNs the ACL lets send commands (None: no access control)."""
    acl = orjson.loads(cfg.get_json("access_control"))
    if not acl or not acl.get("enabled"):
        return None
    return sorted({n for n, _ in _command_identities(acl)})
