"""The daemon's command gate (I/O process): identity, rate limit, deadlines, stop lane, audit.

Zenoh's access control already decides *who* may reach ``cmd/**`` (docs/security.md); this is the
second layer, in front of :class:`~anklebot_hil.commands.inbox.CommandInbox`:

- **non-blocking**: a query is validated and forwarded in microseconds; its reply is sent later, by
  whichever comes first of the loop's answer and the deadline. Nothing waits in line behind a
  command that waits for the loop (the old server answered one command at a time).
- **deadline from hand-over**: ``t0`` = when Zenoh handed the query over. The budget is the
  daemon's ``budget_s``, shortened to what the sender still waits when its attachment says so
  (``timeout_s``, ``deadline_unix_s``: Zenoh does not carry the querier's timeout). The loop may
  apply the command only before ``apply_by = t0 + APPLY_FRACTION * budget``; at ``reply_by = t0 +
  REPLY_FRACTION * budget`` the gate answers from the claim table if the loop has not replied.
- **one decision, a true reply**: applied-vs-expired is decided once, by the loop. Before it applies
  command ``k`` it marks ``k`` CLAIMED in a shared claim table (``io.shm.SharedClaimTable``), *then*
  re-reads its clock: before ``apply_by`` it applies it and marks APPLIED / REFUSED before replying,
  otherwise it marks DROPPED and replies "expired". At ``reply_by`` the gate reads ``k``'s slot:
  unclaimed or DROPPED -> "expired" (true: never applied); CLAIMED / APPLIED / REFUSED -> it keeps
  waiting for the loop's reply until ``final_by = t0 + FINAL_FRACTION * budget`` (just inside the
  sender's budget) and then answers from the slot: "applied" (``ok``, also for a CLAIMED slot whose
  apply is still running: the loop is committed) or "refused", each saying that the loop's detailed
  reply was late (counted ``applied_reply_late`` / ``refused_reply_late``).
  Why reading the slot at ``reply_by`` is sound: CLOCK_MONOTONIC (``time.monotonic``) is one clock
  for every process on Linux; the loop's claim store precedes its clock read in program order and
  leaves the core's store buffer within microseconds, while ``reply_by - apply_by`` is 0.4 budget
  (hundreds of ms). A claim made before ``apply_by`` is therefore visible to the gate at ``reply_by``;
  a command whose re-check passes was claimed before ``apply_by`` (the store may retire after that
  clock read, by nanoseconds). Tripwires, logged as errors: ``late_applied`` (an "ok" loop reply
  after the gate said "expired": 0 by construction) and ``late_refused`` (a refusal after the gate
  said "applied" from a CLAIMED slot: only a loop stuck ~0.5 budget inside one apply call).
  A slot is reused ``slots`` commands later; the gate answers "busy" rather than reuse a slot whose
  command still waits.
- **identity**: who sent a command is what Zenoh authenticated
  (:func:`anklebot_hil.commands.identity.identify`: the user / certificate CN the ACL bound to the
  command's key), never a value the sender writes. A command whose identity cannot be verified is
  refused with the reason (outcome ``refused``, counted ``unverified``). Without access control
  every sender is one anonymous identity.
- **stop lane**: stop-class verbs (:data:`STOP_VERBS`) have their own queryable and thread here, their
  own queue to the loop process and a priority lane in the inbox; they are exempt from the rate
  limit and the fair queue (a stop only removes energy): forwarded at once.
- **rate limit**: token bucket per identity (20 commands/s, burst 20 by default), however many
  sessions or Zenoh ids it uses.
- **fair queue**: other commands wait in one FIFO per identity; at most ``window`` of them are with
  the loop at a time, and a freed place goes to the queued identity served least recently (round
  robin). A command from B therefore waits behind at most ``window`` commands in flight plus one per
  other identity with a backlog, never behind A's backlog. A command still queued at its ``apply_by`` is never
  forwarded (answered "expired" at ``reply_by``: true, the loop never saw it).
- **audit**: every command, whatever its outcome, to ``audit(record)`` (MCAP ``/command_audit`` and
  the journal, both off the loop) with the identity, verb, arguments, reply and outcome.

Outcomes (each received command gets exactly one): ``applied``, ``refused`` (the loop said no),
``rejected`` (invalid, rate-limited or busy) and ``expired``; they add up to ``received``.
Without a claim table (``claims=None``) the gate answers "expired" at ``reply_by`` as before.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import orjson

from anklebot_hil.commands.identity import Identity
from anklebot_hil.commands.inbox import APPLIED, CLAIMED, REFUSED, UNCLAIMED
from anklebot_hil.commands.parsing import STOP_VERBS, CommandError, parse_command
from anklebot_hil.commands.replies import OUTCOMES, outcome_of, reply

log = logging.getLogger("anklebot_hil.commands")

APPLY_FRACTION = 0.5
REPLY_FRACTION = 0.9
FINAL_FRACTION = 0.97  # a claimed command's answer: 3 % of the budget left for the reply's way back


@dataclass(frozen=True, slots=True)
class Deadlines:
    t0: float
    apply_by: float
    reply_by: float
    final_by: float


def deadlines(t0: float, budget_s: float, sender_timeout_s: float | None = None) -> Deadlines:
    """Deadlines of a command handed over at ``t0`` (monotonic, system-wide on Linux)."""
    b = budget_s if sender_timeout_s is None else max(0.0, min(budget_s, sender_timeout_s))
    return Deadlines(t0, t0 + APPLY_FRACTION * b, t0 + REPLY_FRACTION * b, t0 + FINAL_FRACTION * b)


def sender_budget(att: dict) -> float | None:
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


class ClaimView(Protocol):
    """The gate's side of the claim table (``io.shm.SharedClaimTable``)."""

    slots: int

    def state(self, k: int) -> int: ...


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


#: the rate bucket and queue of every sender when the session has no access control
ANONYMOUS = "(unauthenticated)"


class _Waiting:
    __slots__ = ("respond", "verb", "args", "identity", "dl", "held", "payload", "in_flight")

    def __init__(
        self,
        respond: Callable[[dict], None],
        verb: str,
        args: dict,
        identity: Identity,
        dl: Deadlines,
        payload: bytes,
    ) -> None:
        self.respond = respond
        self.verb = verb
        self.args = args
        self.identity = identity
        self.dl = dl
        self.payload = payload
        self.held = False  # claimed by the loop at reply_by: waiting for its reply until final_by
        self.in_flight = False  # a normal-lane command forwarded to the loop (counts in the window)


Forward = Callable[[int, str, bytes, float, bool], None]


#: at most this many commands answered from the claim table are remembered, to check their late reply
_TOLD_MAX = 4096


class CommandGate:
    """Admits commands, forwards valid ones (``forward(k, verb, payload, apply_by, urgent)``), answers
    each exactly once: :meth:`deliver` (the loop's reply) or :meth:`expire` (deadline; from the claim
    table ``claims`` the loop marks, when given)."""

    def __init__(
        self,
        forward: Forward,
        *,
        audit: Callable[[dict], None] | None = None,
        budget_s: float = 1.0,
        rate_per_s: float = 20.0,
        burst: float = 20.0,
        clock: Callable[[], float] = time.monotonic,
        claims: ClaimView | None = None,
        window: int = 2,
    ) -> None:
        if window < 1:
            raise ValueError(f"window {window}: at least one command must be able to reach the loop")
        self._forward = forward
        self.window = window
        self._queues: dict[str, deque[int]] = {}  # identity -> its queued commands (k)
        self._served: dict[str, int] = {}  # identity -> the turn it was last served (round robin)
        self._turn = 0
        self._in_flight = 0
        self._claims = claims
        self._audit = audit
        self.budget_s = budget_s
        self.limiter = RateLimiter(rate_per_s, burst)
        self._clock = clock
        self._lock = threading.Lock()
        self._waiting: dict[int, _Waiting] = {}
        self._next = 0
        self._told: dict[int, str] = {}  # k -> outcome answered from the claim table (reply late)
        self.counters = dict.fromkeys(
            (
                "received",
                *OUTCOMES,
                "unverified",
                "rate_limited",
                "applied_reply_late",
                "refused_reply_late",
                "late_replies",
                "late_applied",
                "late_refused",
            ),
            0,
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
        if identity.refusal is not None:
            with self._lock:
                self.counters["unverified"] += 1
            err = f"identity not verified: {identity.refusal}; not applied"
            self._finish(
                respond, verb, _raw_args(payload), identity, reply(verb, False, error=err), t0, "refused"
            )
            return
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
        who = identity.user if identity.verified and identity.user is not None else ANONYMOUS
        if not urgent and not self.limiter.allow(who, t0):
            with self._lock:
                self.counters["rate_limited"] += 1
            err = f"rate limit: more than {self.limiter.rate:g} commands/s from {who}; not applied"
            self._finish(respond, verb, args, identity, reply(verb, False, error=err), t0, "rejected")
            return
        dl = deadlines(t0, self.budget_s, sender_timeout_s)
        with self._lock:
            k = self._next
            # k's claim slot is shared with k - slots: never while that one still waits
            busy = self._claims is not None and (k - self._claims.slots) in self._waiting
            if not busy:
                self._next += 1
                self._waiting[k] = _Waiting(respond, verb, args, identity, dl, bytes(payload))
                if not urgent:
                    self._queues.setdefault(who, deque()).append(k)
        if busy:
            err = f"busy: {self.pending()} commands waiting for the loop; not applied"
            self._finish(respond, verb, args, identity, reply(verb, False, error=err), t0, "rejected")
            return
        if urgent:  # the stop lane: at once, never queued, never counted in the window
            self._forward(k, verb, bytes(payload), dl.apply_by, True)
        else:
            self._dispatch()

    def _dispatch(self) -> None:
        """Forward queued commands while fewer than ``window`` are with the loop, one identity after
        the other (round robin); a command past its ``apply_by`` is left for :meth:`expire`."""
        out: list[tuple[int, _Waiting]] = []
        with self._lock:
            now = self._clock()
            while self._in_flight < self.window and self._queues:
                # the identity served least recently (never: first); few identities, so a scan
                who = min(self._queues, key=lambda u: self._served.get(u, -1))
                q = self._queues[who]
                k = q.popleft()
                if not q:
                    del self._queues[who]
                self._turn += 1
                self._served[who] = self._turn
                w = self._waiting.get(k)
                if w is None or now >= w.dl.apply_by:
                    continue  # answered while queued, or too late for the loop to apply
                w.in_flight = True
                self._in_flight += 1
                out.append((k, w))
        for k, w in out:
            self._forward(k, w.verb, w.payload, w.dl.apply_by, False)

    def _done(self, w: _Waiting) -> None:
        """``w`` left the waiting table (under the lock): its place in the window is free."""
        if w.in_flight:
            w.in_flight = False
            self._in_flight -= 1

    # -- completion ---------------------------------------------------------------------------------------
    def deliver(self, k: int, rep: dict) -> None:
        """The loop's reply for command ``k`` (pump thread)."""
        late = ""
        with self._lock:
            w = self._waiting.pop(k, None)
            if w is not None:
                self._done(w)
            if w is None:  # already answered: normally the loop's own "expired" drop
                self.counters["late_replies"] += 1
                told = self._told.pop(k, None)
                actual = outcome_of(rep)
                if told is None and actual == "applied":  # tripwire: 0 with a claim table
                    self.counters["late_applied"] += 1
                    late = "applied but its reply came after the gate answered expired"
                elif told == "applied" and actual != "applied":  # tripwire: a CLAIMED apply refused
                    self.counters["late_refused"] += 1
                    late = f"answered applied from its claim, then the loop's reply said {actual}"
        if w is None:
            if late:
                log.error("command %d (%s) %s", k, rep.get("verb"), late)
            return
        self._dispatch()
        self._finish(w.respond, w.verb, w.args, w.identity, rep, w.dl.t0)

    def expire(self, now: float | None = None) -> int:
        """Answer every command past its reply deadline without a reply from the loop: "expired" when
        the loop never claimed it (or dropped it), else at its final deadline from its claim state.
        Returns how many were answered."""
        now = self._clock() if now is None else now
        out: list[tuple[_Waiting, dict, str]] = []
        with self._lock:
            for k, w in list(self._waiting.items()):
                if now < (w.dl.final_by if w.held else w.dl.reply_by):
                    continue
                state = self._claims.state(k) if self._claims is not None else UNCLAIMED
                taken = state in (CLAIMED, APPLIED, REFUSED)
                if taken and now < w.dl.final_by:
                    w.held = True  # the loop took it before apply_by: its reply is on its way
                    continue
                del self._waiting[k]
                self._done(w)
                rep, outcome = self._answer(w, state)
                if taken:
                    self.counters[f"{outcome}_reply_late"] += 1
                    self._told[k] = outcome
                    if len(self._told) > _TOLD_MAX:
                        del self._told[next(iter(self._told))]
                out.append((w, rep, outcome))
        if out:
            self._dispatch()
        for w, rep, outcome in out:
            self._finish(w.respond, w.verb, w.args, w.identity, rep, w.dl.t0, outcome)
        return len(out)

    @staticmethod
    def _answer(w: _Waiting, state: int) -> tuple[dict, str]:
        """The reply to a command the loop has not answered in time, from its claim ``state``."""
        t0 = w.dl.t0
        if state in (APPLIED, CLAIMED):
            doing = "applied it" if state == APPLIED else "took it and was applying it"
            msg = (
                f"applied: the loop {doing} before its deadline ({w.dl.apply_by - t0:.3g} s after "
                f"arrival); its detailed reply was late (none within {w.dl.final_by - t0:.3g} s)"
            )
            return reply(w.verb, True, result={"args": w.args, "message": msg}), "applied"
        if state == REFUSED:
            err = (
                f"refused by the loop (nothing changed); its detailed reply was late (none within "
                f"{w.dl.final_by - t0:.3g} s of arrival)"
            )
            return reply(w.verb, False, error=err), "refused"
        err = (
            f"expired: no answer from the loop within {w.dl.reply_by - t0:.3g} s of arrival; "
            f"never applied (the loop may apply it only within {w.dl.apply_by - t0:.3g} s, and did not)"
        )
        return reply(w.verb, False, error=err), "expired"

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
            return {**self.counters, "pending": len(self._waiting), "in_flight": self._in_flight}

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
