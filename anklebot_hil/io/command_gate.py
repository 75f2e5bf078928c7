"""The daemon's command gate (I/O process): identity, rate limit, deadlines, stop lane, audit.

Zenoh's access control already decides *who* may reach ``cmd/**`` (docs/security.md); this is the
second layer, in front of :class:`~anklebot_hil.loop.commands.CommandInbox`:

- **non-blocking**: a query is validated and forwarded in microseconds; its reply is sent later, by
  whichever comes first of the loop's answer and the deadline. Nothing waits in line behind a
  command that waits for the loop (the old server answered one command at a time).
- **deadline from hand-over**: ``t0`` = when Zenoh handed the query over. The budget is the
  daemon's ``budget_s``, shortened to what the sender still waits when its attachment says so
  (``timeout_s``, ``deadline_unix_s``: Zenoh does not carry the querier's timeout). The loop may
  apply the command only before ``t0 + APPLY_FRACTION * budget``; at ``t0 + REPLY_FRACTION *
  budget`` the gate answers "expired".
  So a command is never applied after its "expired" reply went out, and the sender (who waits
  ``budget``) still receives that reply.
- **stop lane**: stop-class verbs (:data:`STOP_VERBS`) have their own queryable and thread here, their
  own queue to the loop process and a priority lane in the inbox; they are exempt from the rate
  limit (a stop only removes energy).
- **rate limit**: token bucket per source (Zenoh id; 20 commands/s, burst 20 by default).
- **audit**: every command, whatever its outcome, to ``audit(record)`` (MCAP ``/command_audit`` and
  the journal, both off the loop) with the identity, verb, arguments, reply and outcome.

Outcomes (each received command gets exactly one): ``applied``, ``refused`` (the loop said no),
``rejected`` (invalid, rate-limited or busy) and ``expired``; they add up to ``received``.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import orjson

from anklebot_hil.loop.commands import STOP_VERBS, CommandError, parse_command, reply

log = logging.getLogger("anklebot_hil.commands")

APPLY_FRACTION = 0.5
REPLY_FRACTION = 0.9
OUTCOMES = ("applied", "refused", "rejected", "expired")


@dataclass(frozen=True, slots=True)
class Identity:
    """Who sent a command: ``user`` (certificate CN, or the usrpwd role the ACL admits), the sender's
    Zenoh id, and whether that id is a peer currently connected to the daemon."""

    user: str | None
    zid: str | None
    verified: bool
    claimed: str | None = None  # the user name the sender's attachment gives (not authenticated)

    def as_dict(self) -> dict:
        return {"user": self.user, "zid": self.zid, "verified": self.verified, "claimed": self.claimed}


@dataclass(frozen=True, slots=True)
class Deadlines:
    t0: float
    apply_by: float
    reply_by: float


def deadlines(t0: float, budget_s: float, sender_timeout_s: float | None = None) -> Deadlines:
    """Deadlines of a command handed over at ``t0`` (monotonic, system-wide on Linux)."""
    b = budget_s if sender_timeout_s is None else max(0.0, min(budget_s, sender_timeout_s))
    return Deadlines(t0, t0 + APPLY_FRACTION * b, t0 + REPLY_FRACTION * b)


class RateLimiter:
    """Token bucket per key: ``rate_per_s`` sustained, ``burst`` at once."""

    def __init__(self, rate_per_s: float = 20.0, burst: float = 20.0, max_keys: int = 1024) -> None:
        self.rate = rate_per_s
        self.burst = burst
        self.max_keys = max_keys
        self._b: dict[str, tuple[float, float]] = {}

    def allow(self, key: str, now: float) -> bool:
        tokens, last = self._b.get(key, (self.burst, now))
        tokens = min(self.burst, tokens + (now - last) * self.rate)
        ok = tokens >= 1.0
        if len(self._b) >= self.max_keys and key not in self._b:
            self._b.clear()  # many one-shot sources: forget them rather than grow
        self._b[key] = (tokens - 1.0 if ok else tokens, now)
        return ok


def journal(mcap: Any = None) -> Callable[[dict], None]:
    """An audit callback: one JSON line on the ``anklebot_hil.commands`` logger (stderr -> the journal
    under systemd) and, if given, an append to ``mcap`` (the MCAP logger's ``command_audit`` deque)."""
    if not log.handlers and not logging.getLogger().handlers:  # the I/O child has no logging set up
        h = logging.StreamHandler()
        h.setFormatter(logging.Formatter("%(name)s %(levelname)s %(message)s"))
        log.addHandler(h)
        log.setLevel(logging.INFO)

    def record(rec: dict) -> None:
        log.info("command %s", orjson.dumps(rec, default=str).decode())
        if mcap is not None:
            mcap.append(rec)

    return record


def outcome_of(rep: dict) -> str:
    """``applied`` / ``refused`` / ``rejected`` / ``expired`` of a loop reply."""
    if rep.get("ok"):
        return "applied"
    err = str(rep.get("error", ""))
    if err.startswith(("expired", "timeout")):
        return "expired"
    if err.startswith("busy"):
        return "rejected"
    return "refused"


class _Waiting:
    __slots__ = ("respond", "verb", "args", "identity", "dl")

    def __init__(
        self, respond: Callable[[dict], None], verb: str, args: dict, identity: Identity, dl: Deadlines
    ) -> None:
        self.respond = respond
        self.verb = verb
        self.args = args
        self.identity = identity
        self.dl = dl


Forward = Callable[[int, str, bytes, float, bool], None]


class CommandGate:
    """Admits commands, forwards valid ones (``forward(k, verb, payload, apply_by, urgent)``), answers
    each exactly once: :meth:`deliver` (the loop's reply) or :meth:`expire` (deadline)."""

    def __init__(
        self,
        forward: Forward,
        *,
        audit: Callable[[dict], None] | None = None,
        budget_s: float = 1.0,
        rate_per_s: float = 20.0,
        burst: float = 20.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._forward = forward
        self._audit = audit
        self.budget_s = budget_s
        self.limiter = RateLimiter(rate_per_s, burst)
        self._clock = clock
        self._lock = threading.Lock()
        self._waiting: dict[int, _Waiting] = {}
        self._next = 0
        self.counters = dict.fromkeys(
            ("received", *OUTCOMES, "rate_limited", "late_replies", "late_applied"), 0
        )

    # -- admission (query threads) ---------------------------------------------------------------------
    def admit(
        self,
        verb: str,
        payload: bytes,
        identity: Identity,
        respond: Callable[[dict], None],
        *,
        t0: float | None = None,
        sender_timeout_s: float | None = None,
    ) -> None:
        """One command handed over by Zenoh at ``t0``. Answers at once when it is rejected."""
        t0 = self._clock() if t0 is None else t0
        with self._lock:
            self.counters["received"] += 1
        try:
            cmd = parse_command(verb, payload)
        except CommandError as exc:
            self._finish(
                respond,
                verb,
                _raw_args(payload),
                identity,
                reply(verb, False, error=str(exc)),
                t0,
                "rejected",
            )
            return
        args = cmd.model_dump()
        urgent = verb in STOP_VERBS
        if not urgent and not self.limiter.allow(identity.zid or "?", t0):
            with self._lock:
                self.counters["rate_limited"] += 1
            err = f"rate limit: more than {self.limiter.rate:g} commands/s from this source; not applied"
            self._finish(respond, verb, args, identity, reply(verb, False, error=err), t0, "rejected")
            return
        dl = deadlines(t0, self.budget_s, sender_timeout_s)
        with self._lock:
            k = self._next
            self._next += 1
            self._waiting[k] = _Waiting(respond, verb, args, identity, dl)
        self._forward(k, verb, bytes(payload), dl.apply_by, urgent)

    # -- completion ---------------------------------------------------------------------------------------
    def deliver(self, k: int, rep: dict) -> None:
        """The loop's reply for command ``k`` (pump thread)."""
        with self._lock:
            w = self._waiting.pop(k, None)
            if w is None:  # already answered "expired"; normally the loop's own "expired" drop
                self.counters["late_replies"] += 1
                if rep.get("ok"):  # applied before apply_by, but its reply was slower than the margin
                    self.counters["late_applied"] += 1
        if w is None:
            if rep.get("ok"):
                log.error("command %d (%s) applied but its reply came after the deadline", k, rep.get("verb"))
            return
        self._finish(w.respond, w.verb, w.args, w.identity, rep, w.dl.t0)

    def expire(self, now: float | None = None) -> int:
        """Answer "expired" to every command past its reply deadline; returns how many."""
        now = self._clock() if now is None else now
        with self._lock:
            due = [k for k, w in self._waiting.items() if w.dl.reply_by <= now]
            items = [self._waiting.pop(k) for k in due]
        for w in items:
            err = (
                f"expired: no answer from the loop within {w.dl.reply_by - w.dl.t0:.3g} s of arrival; "
                f"never applied later than {w.dl.apply_by - w.dl.t0:.3g} s after arrival"
            )
            self._finish(
                w.respond, w.verb, w.args, w.identity, reply(w.verb, False, error=err), w.dl.t0, "expired"
            )
        return len(items)

    def run_expiry(self, stop: threading.Event, period_s: float = 0.005) -> threading.Thread:
        def run() -> None:
            while not stop.wait(period_s):
                self.expire()

        th = threading.Thread(target=run, name="cmd-expiry", daemon=True)
        th.start()
        return th

    def pending(self) -> int:
        return len(self._waiting)

    def stats(self) -> dict:
        with self._lock:
            return {**self.counters, "pending": len(self._waiting)}

    def _finish(
        self,
        respond: Callable[[dict], None],
        verb: str,
        args: Any,
        identity: Identity,
        rep: dict,
        t0: float,
        outcome: str | None = None,
    ) -> None:
        outcome = outcome or outcome_of(rep)
        with self._lock:
            self.counters[outcome] += 1
        with contextlib.suppress(Exception):  # a vanished querier must not break the gate
            respond(rep)
        if self._audit is not None:
            rec = {
                "t_unix_s": time.time(),
                "latency_s": self._clock() - t0,
                "identity": identity.as_dict(),
                "verb": verb,
                "args": args,
                "outcome": outcome,
                "reply": rep,
            }
            with contextlib.suppress(Exception):
                self._audit(rec)


def _raw_args(payload: bytes) -> Any:
    try:
        data = orjson.loads(payload) if payload else {}
    except orjson.JSONDecodeError:
        return {"raw": payload[:256].decode("utf-8", "replace")}
    return data if isinstance(data, dict) else {"raw": data}


def audit_schema() -> dict:
    """JSON Schema of one MCAP ``/command_audit`` message (a :class:`CommandGate` audit record)."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "anklebot-hil MCAP /command_audit (every command the daemon's gate saw, any outcome)",
        "type": "object",
        "required": ["t_unix_s", "latency_s", "identity", "verb", "args", "outcome", "reply"],
        "additionalProperties": False,
        "properties": {
            "t_unix_s": {"type": "number", "description": "when the reply went out (wall clock)"},
            "latency_s": {"type": "number", "description": "hand-over by Zenoh -> reply"},
            "identity": {
                "type": "object",
                "required": ["user", "zid", "verified", "claimed"],
                "properties": {
                    "user": {"type": ["string", "null"], "description": "cert CN or usrpwd role"},
                    "zid": {"type": ["string", "null"], "description": "sender's Zenoh id"},
                    "verified": {"type": "boolean", "description": "zid has an open link to the daemon"},
                    "claimed": {"type": ["string", "null"], "description": "user named by the sender"},
                },
            },
            "verb": {"type": "string"},
            "args": {"type": "object"},
            "outcome": {"enum": list(OUTCOMES)},
            "reply": {"type": "object"},
        },
    }
