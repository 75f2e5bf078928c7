"""The command inbox: commands validated off the loop, applied by the loop, answered to the caller.

Flow: a Zenoh queryable thread calls :meth:`CommandInbox.submit` with the verb and the raw JSON
payload. Validation (JSON, verb, types, bounds) happens right there, in the caller's thread; a bad
command is answered with an error and nothing is enqueued. A valid command is put on a deque and the
caller blocks (with a timeout) until the loop thread takes it in :meth:`CommandInbox.poll` (called
once per cycle; one ``if not deque`` when empty), applies it through :class:`DaemonControl` and
hands the reply back. A command the loop did not take before the timeout is withdrawn (never
applied late) and answered with a timeout error.

Commands from the daemon's command gate (``submit_async`` with ``claims``) are also *claimed*: the
loop marks a command's slot in a shared claim table (:class:`ClaimSlots`) before its last deadline
check, then its outcome (applied / refused) or "dropped" if that check failed. The gate reads the
slot when the loop's reply is slow, so applied-vs-expired is decided once, by the loop, and the
gate's reply agrees with it (commands/gate.py).

Replies: :func:`anklebot_hil.commands.replies.reply`.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

import orjson

from anklebot_hil.commands.parsing import (
    STOP_VERBS,
    CommandError,
    CommandModel,
    DaemonControl,
    apply_command,
    parse_command,
)
from anklebot_hil.commands.replies import reply

#: States of a command's slot in a claim table (``(k << 2) | state``; :data:`UNCLAIMED` when the slot
#: holds another command or nothing). Written by the loop only, read by the command gate.
UNCLAIMED = -1
CLAIMED = 0  # the loop took it and is about to re-check its deadline / is applying it
APPLIED = 1
REFUSED = 2  # refused by the daemon or failed with an exception: nothing changed
DROPPED = 3  # the deadline re-check after the claim failed: never applied


class ClaimSlots(Protocol):
    """Where the loop marks what it did with command ``k`` (``io.shm.SharedClaimTable``)."""

    def mark(self, k: int, state: int) -> None: ...


class _Pending:
    __slots__ = (
        "verb",
        "cmd",
        "done",
        "reply",
        "state",
        "lock",
        "submitted",
        "deadline",
        "callback",
        "claims",
        "k",
    )

    def __init__(
        self,
        verb: str,
        cmd: CommandModel,
        deadline: float | None = None,
        callback: Callable[[dict], None] | None = None,
        claims: ClaimSlots | None = None,
        k: int = -1,
        submitted: float = 0.0,
    ) -> None:
        self.verb = verb
        self.cmd = cmd
        self.done = threading.Event()
        self.reply: dict | None = None
        self.state = 0  # 0 queued, 1 taken by the loop, 2 withdrawn by the submitter
        self.lock = threading.Lock()
        self.submitted = submitted
        self.deadline = deadline  # time.monotonic() after which the loop must not apply it
        self.callback = callback  # submit_async: called with the reply (loop thread)
        self.claims = claims  # submit_async from the gate: slot ``k`` of the shared claim table
        self.k = k


class CommandInbox:
    """Hand-off between the command server thread(s) and the loop thread.

    ``submit`` (any thread, blocking) validates and waits for the loop; ``poll`` (loop thread, once
    per cycle) applies what is queued. ``audit`` is a bounded deque of applied/refused commands
    (``(t_s, verb, args, reply)``) that the MCAP logger drains into ``/operator``. ``clock``: the
    monotonic clock deadlines are compared with (system-wide ``time.monotonic``; tests inject one).
    """

    def __init__(
        self,
        timeout_s: float = 1.0,
        max_pending: int = 32,
        audit_len: int = 4096,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._clock = clock
        self.timeout_s = timeout_s
        self.max_pending = max_pending
        self._q: deque[_Pending] = deque()
        self._urgent: deque[_Pending] = deque()  # STOP_VERBS: polled first, never "busy"
        self.audit: deque[tuple[float | None, str, dict, dict]] = deque(maxlen=audit_len)
        self.counters = {"accepted": 0, "refused": 0, "rejected": 0, "timeouts": 0, "errors": 0, "expired": 0}
        self._count_lock = threading.Lock()

    def _count(self, key: str) -> None:
        with self._count_lock:
            self.counters[key] += 1

    # -- command-server side -------------------------------------------------------------------
    def _admit(self, verb: str, payload: bytes | bytearray | str | None) -> tuple[Any, bool] | dict:
        """Parse and admit a command: ``(command, urgent)``, or the rejection reply (counted)."""
        try:
            cmd = parse_command(verb, payload)
        except CommandError as exc:
            self._count("rejected")
            return reply(verb, False, error=str(exc))
        urgent = verb in STOP_VERBS  # the stop lane is never "busy"
        if not urgent and len(self._q) >= self.max_pending:
            self._count("rejected")
            return reply(verb, False, error=f"busy: {len(self._q)} commands pending")
        return cmd, urgent

    def submit(
        self,
        verb: str,
        payload: bytes | bytearray | str | None,
        timeout_s: float | None = None,
        deadline: float | None = None,
    ) -> dict:
        """Validate, enqueue, wait for the loop's reply (dict). Never raises for bad input.

        ``deadline`` (``time.monotonic()``): the loop never applies the command after it; it is
        dropped, counted ``expired`` and answered "expired" (see commands/gate.py)."""
        admitted = self._admit(verb, payload)
        if isinstance(admitted, dict):
            return admitted
        cmd, urgent = admitted
        timeout = self.timeout_s if timeout_s is None else timeout_s
        now = self._clock()
        if deadline is not None:
            timeout = min(timeout, deadline - now)
            if timeout <= 0:
                self._count("expired")
                return reply(verb, False, error="expired: its deadline passed before it reached the loop")
        p = _Pending(verb, cmd, deadline, submitted=now)
        (self._urgent if urgent else self._q).append(p)
        if not p.done.wait(timeout):
            with p.lock:
                if p.state == 0:
                    p.state = 2
                    self._count("timeouts" if deadline is None else "expired")
                    return reply(
                        verb,
                        False,
                        error=f"timeout: the loop did not take the command in {timeout:g} s; not applied",
                    )
            p.done.wait(max(timeout, 1.0))  # taken: the loop is applying it right now
        return p.reply or reply(verb, False, error="internal: no reply from the loop")

    def submit_async(
        self,
        verb: str,
        payload: bytes | bytearray | str | None,
        deadline: float,
        callback: Callable[[dict], None],
        *,
        claims: ClaimSlots | None = None,
        k: int = -1,
    ) -> dict | None:
        """Like :meth:`submit` without waiting: returns the reply of a command rejected at once, else
        None and the loop calls ``callback(reply)`` when it applies, refuses or drops it (expired).

        ``claims``, ``k``: the gate's claim table and command number; the loop marks slot ``k``
        (:data:`CLAIMED`, then :data:`APPLIED` / :data:`REFUSED` / :data:`DROPPED`) before replying.
        A command rejected here is never marked (the gate reads it as unclaimed)."""
        admitted = self._admit(verb, payload)
        if isinstance(admitted, dict):
            return admitted
        cmd, urgent = admitted
        now = self._clock()
        if deadline <= now:
            self._count("expired")
            return reply(verb, False, error="expired: its deadline passed before it reached the loop")
        p = _Pending(verb, cmd, deadline, callback, claims, k, now)
        (self._urgent if urgent else self._q).append(p)
        return None

    def submit_json(
        self, verb: str, payload: bytes | bytearray | str | None, timeout_s: float | None = None
    ) -> bytes:
        return orjson.dumps(self.submit(verb, payload, timeout_s))

    # -- loop side -------------------------------------------------------------------------------
    def poll(self, control: DaemonControl, t_s: float | None = None) -> int:
        """Apply queued commands (loop thread, once per cycle). O(1) when empty; returns count applied."""
        if not self._q and not self._urgent:
            return 0
        n = 0
        while self._urgent or self._q:
            p = self._urgent.popleft() if self._urgent else self._q.popleft()
            claims = p.claims
            with p.lock:
                if p.state != 0:
                    continue  # withdrawn after a timeout
                late = p.deadline is not None and self._clock() > p.deadline
                if not late and claims is not None and p.deadline is not None:
                    # claim first, THEN re-read the clock: the claim is in shared memory before the
                    # decision to apply, so a gate that finds the slot unclaimed after the deadline
                    # knows the loop never applied it (commands/gate.py: why this is sound)
                    claims.mark(p.k, CLAIMED)
                    late = self._clock() > p.deadline
                    if late:
                        claims.mark(p.k, DROPPED)
                if late:
                    p.state = 2  # its sender can no longer get the reply: never apply it late
                    self._count("expired")
                    p.reply = reply(p.verb, False, error="expired: the loop took it after its deadline")
                    p.done.set()
                    if p.callback is not None:
                        p.callback(p.reply)
                    continue
                p.state = 1
            args = p.cmd.model_dump()
            try:
                ok, reason = apply_command(p.verb, p.cmd, control)
            except Exception as exc:  # the loop must survive a buggy handler
                ok, reason = False, f"internal error applying {p.verb}: {type(exc).__name__}: {exc}"
                self._count("errors")
            if claims is not None:  # the outcome before the reply: the gate may answer from it
                claims.mark(p.k, APPLIED if ok else REFUSED)
            if ok:
                p.reply = reply(p.verb, True, result={"args": args, "message": reason})
                self._count("accepted")
            else:
                p.reply = reply(p.verb, False, error=reason or "refused")
                self._count("refused")
            self.audit.append((t_s, p.verb, args, p.reply))
            p.done.set()
            if p.callback is not None:
                p.callback(p.reply)
            n += 1
        return n

    def pending(self) -> int:
        return len(self._q) + len(self._urgent)
