"""Zenoh side of the :class:`~anklebot_hil.io.command_gate.CommandGate`: queryables, identity, replies.

``cmd/*`` has one queryable and thread; every stop-class verb has its own (the ``cmd/*`` thread lets
those queries go without a reply), so a stop never waits behind other commands. Queries are answered
from whichever thread completes them (the gate's reply pump or its expiry timer).

Identity: the sender's Zenoh id comes from the query's source info or, failing that, from its
attachment (``{"zid", "user", "timeout_s", "deadline_unix_s"}``, see :func:`send_command`); it is
*verified* when it is a peer with an open link to the daemon. The user is the link's authenticated
identifier (mTLS certificate CN) or, with usrpwd, the user name(s) the ACL lets reach ``cmd/**``
(``default_user``).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from typing import Any

import orjson
import zenoh

from anklebot_hil.io.command_gate import CommandGate, Identity
from anklebot_hil.io.streaming.keys import Keys
from anklebot_hil.io.streaming.queryables import dumps
from anklebot_hil.loop.commands import STOP_VERBS

log = logging.getLogger(__name__)
_JSON = zenoh.Encoding.APPLICATION_JSON


class _Links:
    """Remote Zenoh id -> authenticated identifier of its link (refreshed on a miss, at most 10/s)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._session = session
        self._ids: dict[str, str | None] = {}
        self._t = -1.0
        self._lock = threading.Lock()

    def lookup(self, zid: str | None) -> tuple[bool, str | None]:
        with self._lock:
            now = time.monotonic()
            if zid is not None and zid not in self._ids and now - self._t > 0.1:
                with contextlib.suppress(zenoh.ZError):
                    self._ids = {str(lk.zid): lk.auth_identifier for lk in self._session.info.links()}
                self._t = now
            if zid is None or zid not in self._ids:
                return False, None
            return True, self._ids[zid]


def _attachment(query: zenoh.Query) -> dict:
    att = query.attachment
    if att is None:
        return {}
    with contextlib.suppress(Exception):
        data = orjson.loads(att.to_bytes())
        if isinstance(data, dict):
            return data
    return {}


def _sender_budget(att: dict) -> float | None:
    """Seconds the sender still waits: its ``timeout_s`` and, tighter when its query waited in Zenoh's
    queues, its ``deadline_unix_s`` (same host, or NTP-synchronised lab clocks)."""
    out: float | None = None
    t = att.get("timeout_s")
    if isinstance(t, int | float) and not isinstance(t, bool) and t > 0:
        out = float(t)
    d = att.get("deadline_unix_s")
    if isinstance(d, int | float) and not isinstance(d, bool):
        left = float(d) - time.time()
        out = left if out is None else min(out, left)
    return out


class CommandServer:
    """Serves ``cmd/<verb>`` for ``keys`` through ``gate``; :meth:`close` undeclares everything."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, gate: CommandGate, *, default_user: str | None = None
    ) -> None:
        self.keys = keys
        self.gate = gate
        self.default_user = default_user
        self._links = _Links(session)
        self._queryables: list[zenoh.Queryable] = []
        self._threads: list[threading.Thread] = []
        self._serve(session, keys.cmd_any, skip=STOP_VERBS, name="zenoh-cmd")
        for verb in sorted(STOP_VERBS):
            self._serve(session, keys.cmd(verb), skip=frozenset(), name=f"zenoh-cmd-{verb}")

    def _serve(self, session: zenoh.Session, key: str, skip: frozenset[str], name: str) -> None:
        q = session.declare_queryable(key)
        self._queryables.append(q)
        th = threading.Thread(target=self._run, args=(q, skip), name=name, daemon=True)
        th.start()
        self._threads.append(th)

    def _run(self, queryable: zenoh.Queryable, skip: frozenset[str]) -> None:
        handler = queryable.handler
        while True:
            try:
                query = handler.recv()
            except zenoh.ZError:
                return  # undeclared
            t0 = time.monotonic()  # the moment Zenoh handed the command over
            verb = self.keys.verb_of(str(query.key_expr))
            if verb in skip:
                query.drop()  # served by the stop lane's own queryable
                continue
            try:
                self._admit(query, verb, t0)
            except Exception:  # noqa: BLE001 - the server thread must survive any query
                log.exception("command query on %s failed", query.key_expr)
                query.drop()

    def _admit(self, query: zenoh.Query, verb: str, t0: float) -> None:
        att = _attachment(query)
        si = query.source_info
        zid = str(si.source_id.zid) if si is not None else (str(att["zid"]) if "zid" in att else None)
        verified, auth = self._links.lookup(zid)
        claimed = att.get("user")
        identity = Identity(
            user=auth or self.default_user,
            zid=zid,
            verified=verified,
            claimed=str(claimed) if claimed is not None else None,
        )
        sender_timeout = _sender_budget(att)
        p = query.payload
        payload = p.to_bytes() if p is not None else b""

        def respond(rep: dict) -> None:
            try:
                query.reply(query.key_expr, dumps(rep), encoding=_JSON)
            finally:
                query.drop()

        self.gate.admit(verb, payload, identity, respond, t0=t0, sender_timeout_s=sender_timeout)

    def close(self, timeout_s: float = 2.0) -> None:
        for q in self._queryables:
            with contextlib.suppress(zenoh.ZError):
                q.undeclare()
        for th in self._threads:
            th.join(timeout_s)


def send_command(
    session: zenoh.Session,
    device_id: str,
    verb: str,
    args: dict[str, Any] | None = None,
    *,
    timeout_s: float = 2.0,
    user: str | None = None,
) -> dict:
    """Send one command and wait for its reply (operator tools). No reply (e.g. refused by access
    control: the daemon's queryable is invisible to an observer) -> ``{"ok": False, "error": ...}``."""
    att = {
        "zid": str(session.zid()),
        "timeout_s": timeout_s,
        "deadline_unix_s": time.time() + timeout_s,
        "user": user,
    }
    replies = session.get(
        Keys(device_id).cmd(verb),
        payload=orjson.dumps(args or {}),
        attachment=orjson.dumps(att),
        timeout=timeout_s,
    )
    for r in replies:
        res = r.ok if r.ok is not None else r.err
        assert res is not None  # a reply is either ok or err
        body = res.payload.to_bytes()
        try:
            return orjson.loads(body)
        except orjson.JSONDecodeError:  # Zenoh's own error reply, e.g. "Timeout"
            return {"ok": False, "verb": verb, "error": f"zenoh: {body.decode('utf-8', 'replace')}"}
    return {"ok": False, "verb": verb, "error": "no reply (not authorised, daemon not reachable, or timeout)"}
