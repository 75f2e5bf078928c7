"""Zenoh side of the :class:`~anklebot_hil.commands.gate.CommandGate`: queryables, identity, replies.

``cmd/**`` has one queryable and thread; every stop-class verb has its own (``cmd/<verb>/**``; the
``cmd/**`` thread lets those queries go without a reply), so a stop never waits behind other
commands. Queries are answered from whichever thread completes them (the gate's reply pump or its
expiry timer).

Identity (docs/security.md): an operator sends ``verb`` to ``cmd/<verb>/<user>`` (:func:`send_command`).
Zenoh's access control admits that key only from a peer authenticated as ``<user>`` (usrpwd user name
or certificate CN; ``io.security.credentials.bind_command_keys``), so the last key chunk *is* the
authenticated identity. zenoh-python gives a queryable nothing else: ``Query.source_info`` is absent
unless the querier writes it, ``Link.auth_identifier`` is None under usrpwd (the certificate CN under
mTLS). The sender's Zenoh id comes from its attachment (``{"zid", "timeout_s", "deadline_unix_s"}``); when
it claims one, it must be a peer connected to the daemon (under mTLS: over a link authenticated as
the same CN). Anything else -- no user chunk, one the ACL does not bind, a claimed zid that is not
connected -- is refused with the reason (:attr:`Identity.refusal`). Without access control nobody
is authenticated: every sender is the one anonymous identity (one rate bucket, one queue).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Iterable
from typing import Any

import orjson
import zenoh

from anklebot_hil.commands.gate import CommandGate, sender_budget
from anklebot_hil.commands.identity import identify
from anklebot_hil.commands.parsing import STOP_VERBS
from anklebot_hil.io.streaming.keys import DEFAULT_OPERATOR, Keys
from anklebot_hil.io.streaming.queryables import dumps

log = logging.getLogger(__name__)
_JSON = zenoh.Encoding.APPLICATION_JSON


class _Links:
    """Remote Zenoh id -> authenticated identifier of its link (the list re-read on every miss)."""

    def __init__(self, session: zenoh.Session) -> None:
        self._session = session
        self._ids: dict[str, str | None] = {}
        self._lock = threading.Lock()

    def lookup(self, zid: str) -> tuple[bool, str | None]:
        with self._lock:
            if zid not in self._ids:
                with contextlib.suppress(zenoh.ZError):
                    self._ids = {str(lk.zid): lk.auth_identifier for lk in self._session.info.links()}
            return zid in self._ids, self._ids.get(zid)


def _attachment(query: zenoh.Query) -> dict:
    att = query.attachment
    if att is None:
        return {}
    with contextlib.suppress(Exception):
        data = orjson.loads(att.to_bytes())
        if isinstance(data, dict):
            return data
    return {}


class CommandServer:
    """Serves ``cmd/<verb>`` for ``keys`` through ``gate``; :meth:`close` undeclares everything."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, gate: CommandGate, *, users: Iterable[str] | None
    ) -> None:
        """``users``: the command identities of the session's access control (None: no ACL)."""
        self.keys = keys
        self.gate = gate
        self.users = None if users is None else frozenset(users)
        self._links = _Links(session)
        self._queryables: list[zenoh.Queryable] = []
        self._threads: list[threading.Thread] = []
        self._serve(session, keys.cmd_any, skip=STOP_VERBS, name="zenoh-cmd")
        for verb in sorted(STOP_VERBS):
            self._serve(session, keys.cmd_lane(verb), skip=frozenset(), name=f"zenoh-cmd-{verb}")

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
        zid = str(att["zid"]) if "zid" in att else None
        identity = identify(self.keys.sender_of(str(query.key_expr)), zid, self.users, self._links.lookup)
        sender_timeout = sender_budget(att)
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
    user: str = DEFAULT_OPERATOR,
) -> dict:
    """Send one command as ``user`` (the user name / certificate CN the session authenticated with)
    and wait for its reply (operator tools). No reply (e.g. refused by access control: an observer,
    or a ``user`` that is not this session's) -> ``{"ok": False, "error": ...}``."""
    att = {"zid": str(session.zid()), "timeout_s": timeout_s, "deadline_unix_s": time.time() + timeout_s}
    replies = session.get(
        Keys(device_id).cmd(verb, user),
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
