"""Operator commands: validated off the loop, applied by the loop, answered to the caller.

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
gate's reply agrees with it (io/command_gate.py).

Replies are JSON objects ``{"ok": bool, "verb": str, "error": reason?, "result": {...}?}``.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, Literal, Protocol, runtime_checkable

import orjson
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.observers import bank


def __getattr__(name: str) -> object:
    """``OBSERVERS`` (instance names, algorithm_model) and ``PARAM_BOUNDS`` (algorithm -> parameter
    -> inclusive (low, high)): read from the observer bank at the time of the lookup. GMO gain K_I
    (Eqs. 8-10); KF / KF-M process and measurement noise scale q, r (Eqs. 13-15, 18-20)."""
    if name == "OBSERVERS":
        return bank.names()
    if name == "PARAM_BOUNDS":
        return bank.param_bounds()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


#: Stop-class verbs: a priority lane in the inbox, their own queryable (never behind other commands).
STOP_VERBS: frozenset[str] = frozenset({"disable_motor", "stop_experiment"})

#: States of a command's slot in a claim table (``(k << 2) | state``; :data:`UNCLAIMED` when the slot
#: holds another command or nothing). Written by the loop only, read by the command gate.
UNCLAIMED = -1
CLAIMED = 0  # the loop took it and is about to re-check its deadline / is applying it
APPLIED = 1
REFUSED = 2  # refused by the daemon or failed with an exception: nothing changed
DROPPED = 3  # the deadline re-check after the claim failed: never applied

#: Upper bound of an experiment's duration (s).
MAX_DURATION_S = 3600.0
MAX_PAYLOAD_BYTES = 4096


def observer_algorithm(observer: str) -> str:
    """``"kfm_int"`` -> ``"kfm"``."""
    return observer.rsplit("_", 1)[0]


class _Cmd(BaseModel):
    """Strict: no extra keys, no type coercion ("1" is not 1, true is not 1)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class SetMode(_Cmd):
    mode: Literal["passive", "resistive", "cooperative"]

    @property
    def mode_enum(self) -> Mode:
        return Mode[self.mode.upper()]


class StartExperiment(_Cmd):
    experiment: int = Field(ge=1, le=3, description="1 sine, 2 gait passive, 3 gait resistive")
    user: int | None = Field(default=None, ge=1, le=6)
    duration_s: float | None = Field(default=None, gt=0.0, le=MAX_DURATION_S, allow_inf_nan=False)


class StopExperiment(_Cmd):
    pass


class EnableMotor(_Cmd):
    pass


class DisableMotor(_Cmd):
    pass


class ResetFaults(_Cmd):
    pass


class SetObserverParam(_Cmd):
    observer: str  # an instance of the observer bank (bank.names()), checked below
    param: str
    value: float = Field(allow_inf_nan=False)

    @model_validator(mode="after")
    def _in_table(self) -> SetObserverParam:
        if self.observer not in bank.names():
            raise ValueError(f"unknown observer {self.observer!r} (one of {', '.join(bank.names())})")
        table = bank.param_bounds()[observer_algorithm(self.observer)]
        if self.param not in table:
            raise ValueError(
                f"param {self.param!r} is not tunable on {self.observer} (tunable: {sorted(table)})"
            )
        lo, hi = table[self.param]
        if not (lo <= self.value <= hi) or not math.isfinite(self.value):
            raise ValueError(f"{self.observer}.{self.param} = {self.value} out of bounds [{lo:g}, {hi:g}]")
        return self


#: verb -> request model.
VERBS: dict[str, type[_Cmd]] = {
    "set_mode": SetMode,
    "start_experiment": StartExperiment,
    "stop_experiment": StopExperiment,
    "enable_motor": EnableMotor,
    "disable_motor": DisableMotor,
    "reset_faults": ResetFaults,
    "set_observer_param": SetObserverParam,
}


@runtime_checkable
class DaemonControl(Protocol):
    """What the loop implements. Each method runs in the loop thread and returns ``(ok, reason)``.

    A refusal (``ok`` False, e.g. the supervisor refuses ``reset_faults`` while a fault persists)
    must leave the daemon unchanged.
    """

    def set_mode(self, mode: Mode) -> tuple[bool, str]: ...

    def start_experiment(
        self, experiment: int, user: int | None, duration_s: float | None
    ) -> tuple[bool, str]: ...

    def stop_experiment(self) -> tuple[bool, str]: ...

    def enable_motor(self) -> tuple[bool, str]: ...

    def disable_motor(self) -> tuple[bool, str]: ...

    def reset_faults(self) -> tuple[bool, str]: ...

    def set_observer_param(self, observer: str, param: str, value: float) -> tuple[bool, str]: ...


class ClaimSlots(Protocol):
    """Where the loop marks what it did with command ``k`` (``io.shm.SharedClaimTable``)."""

    def mark(self, k: int, state: int) -> None: ...


class CommandError(ValueError):
    """A command rejected before it reached the loop; the message is the reason."""


def _format_validation(err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<payload>"
        msg = e["msg"].removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}")
    return "; ".join(parts)


def parse_command(verb: str, payload: bytes | bytearray | str | None) -> _Cmd:
    """Validate one command; raise :class:`CommandError` with the reason. Empty payload = ``{}``."""
    model = VERBS.get(verb)
    if model is None:
        raise CommandError(f"unknown verb {verb!r} (known: {', '.join(VERBS)})")
    if payload is None or len(payload) == 0:
        data: Any = {}
    else:
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise CommandError(f"payload too large ({len(payload)} > {MAX_PAYLOAD_BYTES} bytes)")
        try:
            data = orjson.loads(payload)
        except orjson.JSONDecodeError as exc:
            raise CommandError(f"bad JSON: {exc}") from None
    if not isinstance(data, dict):
        raise CommandError(f"payload must be a JSON object, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise CommandError(_format_validation(err)) from None


def apply_command(verb: str, cmd: _Cmd, control: DaemonControl) -> tuple[bool, str]:
    """Dispatch a validated command to the loop's control surface (loop thread)."""
    if isinstance(cmd, SetMode):
        return control.set_mode(cmd.mode_enum)
    if isinstance(cmd, StartExperiment):
        return control.start_experiment(cmd.experiment, cmd.user, cmd.duration_s)
    if isinstance(cmd, SetObserverParam):
        return control.set_observer_param(cmd.observer, cmd.param, cmd.value)
    return getattr(control, verb)()


def reply(verb: str, ok: bool, *, error: str | None = None, result: Any = None) -> dict:
    out: dict[str, Any] = {"ok": ok, "verb": verb}
    if error is not None:
        out["error"] = error
    if result is not None:
        out["result"] = result
    return out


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
        cmd: _Cmd,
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
        dropped, counted ``expired`` and answered "expired" (see io/command_gate.py)."""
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
                    # knows the loop never applied it (io/command_gate.py: why this is sound)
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


def request_schema() -> dict:
    """JSON Schema (2020-12) of command request payloads, one ``$defs`` entry per verb."""
    defs: dict[str, Any] = {}
    for verb, model in VERBS.items():
        s = model.model_json_schema()
        s.pop("title", None)
        s["additionalProperties"] = False
        for prop in s.get("properties", {}).values():
            prop.pop("title", None)
        defs[verb] = s
    # bounds of set_observer_param.value depend on (observer, param): one if/then per pair
    rules = []
    defs["set_observer_param"]["properties"]["observer"]["enum"] = list(bank.names())
    for algo, table in bank.param_bounds().items():
        obs = [o for o in bank.names() if observer_algorithm(o) == algo]
        rules.append(
            {
                "if": {"properties": {"observer": {"enum": obs}}, "required": ["observer"]},
                "then": {"properties": {"param": {"enum": sorted(table)}}},
            }
        )
        for param, (lo, hi) in table.items():
            rules.append(
                {
                    "if": {
                        "properties": {"observer": {"enum": obs}, "param": {"const": param}},
                        "required": ["observer", "param"],
                    },
                    "then": {"properties": {"value": {"minimum": lo, "maximum": hi}}},
                }
            )
    defs["set_observer_param"]["allOf"] = rules
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": "https://anklebot-hil/schemas/command_request.json",
        "title": "anklebot-hil command request payload (query payload of anklebot/<id>/cmd/<verb>)",
        "description": "Validate with {'$ref': '#/$defs/<verb>'}; an empty payload means {}.",
        "$defs": defs,
    }


def reply_schema() -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": "https://anklebot-hil/schemas/command_reply.json",
        "title": "anklebot-hil command reply",
        "type": "object",
        "required": ["ok", "verb"],
        "additionalProperties": False,
        "properties": {
            "ok": {"type": "boolean"},
            "verb": {"type": "string"},
            "error": {"type": "string", "description": "why the command was rejected/refused"},
            "result": {
                "type": "object",
                "properties": {"args": {"type": "object"}, "message": {"type": "string"}},
                "required": ["args", "message"],
            },
        },
        "if": {"properties": {"ok": {"const": False}}},
        "then": {"required": ["error"]},
        "else": {"required": ["result"]},
    }
