"""CommandInbox: validation in the caller's thread, application in the loop thread, replies."""

from __future__ import annotations

import jsonschema
import orjson
import pytest
from helpers.commands_rig import FakeControl, LoopThread

from anklebot_hil.commands.inbox import APPLIED, CLAIMED, DROPPED, REFUSED, CommandInbox
from anklebot_hil.commands.parsing import (
    OBSERVERS,
    PARAM_BOUNDS,
    VERBS,
    observer_algorithm,
    parse_command,
)
from anklebot_hil.commands.replies import request_schema
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.io.streaming.schema import load_schema, validator

VALID = {
    "set_mode": [{"mode": "passive"}, {"mode": "resistive"}, {"mode": "cooperative"}],
    "start_experiment": [{"experiment": 1}, {"experiment": 3, "user": 6, "duration_s": 30.0}],
    "stop_experiment": [{}],
    "enable_motor": [{}],
    "disable_motor": [{}],
    "reset_faults": [{}],
    "set_observer_param": [
        {"observer": "gmo_int", "param": "K_I", "value": 4.0},
        {"observer": "kf_act", "param": "q", "value": 0.1},
        {"observer": "kfm_int", "param": "r", "value": 1e-5},
    ],
}

INVALID = [  # (verb, payload, words expected in the reason)
    ("set_mode", b'{"mode": "turbo"}', "mode"),
    ("set_mode", b'{"mode": 1}', "mode"),
    ("set_mode", b"{}", "mode"),
    ("set_mode", b'{"mode": "passive", "extra": 1}', "extra"),
    ("start_experiment", b'{"experiment": 4}', "experiment"),
    ("start_experiment", b'{"experiment": "1"}', "experiment"),
    ("start_experiment", b'{"experiment": true}', "experiment"),
    ("start_experiment", b'{"experiment": 1.5}', "experiment"),
    ("start_experiment", b'{"experiment": 1, "user": 7}', "user"),
    ("start_experiment", b'{"experiment": 1, "user": 0}', "user"),
    ("start_experiment", b'{"experiment": 1, "duration_s": -1}', "duration_s"),
    ("start_experiment", b'{"experiment": 1, "duration_s": 1e9}', "duration_s"),
    ("stop_experiment", b'{"now": true}', "now"),
    ("set_observer_param", b'{"observer": "gmo_int", "param": "K_I", "value": 1000}', "out of bounds"),
    ("set_observer_param", b'{"observer": "gmo_int", "param": "K_I", "value": 0.01}', "out of bounds"),
    ("set_observer_param", b'{"observer": "kf_int", "param": "q", "value": 11}', "out of bounds"),
    ("set_observer_param", b'{"observer": "kfm_act", "param": "r", "value": 0}', "out of bounds"),
    ("set_observer_param", b'{"observer": "kf_int", "param": "K_I", "value": 1}', "not tunable"),
    ("set_observer_param", b'{"observer": "ekf_int", "param": "q", "value": 1}', "observer"),
    ("set_observer_param", b'{"observer": "kf_int", "param": "q", "value": "1"}', "value"),
    ("set_observer_param", b'{"observer": "kf_int", "param": "q"}', "value"),
    ("launch_rocket", b"{}", "unknown verb"),
    ("set_mode", b'{"mode": "passive"', "bad JSON"),
    ("set_mode", b"\xff\xfe", "bad JSON"),
    ("set_mode", b'["passive"]', "JSON object"),
]


def test_every_verb_has_a_model_and_valid_examples() -> None:
    assert set(VALID) == set(VERBS)


@pytest.mark.parametrize(("verb", "payload"), [(v, p) for v, ps in VALID.items() for p in ps])
def test_valid_commands_are_applied_by_the_loop(verb: str, payload: dict) -> None:
    inbox, ctl = CommandInbox(timeout_s=2.0), FakeControl()
    with LoopThread(inbox, ctl):
        rep = inbox.submit(verb, orjson.dumps(payload))
    assert rep["ok"] is True, rep
    assert rep["verb"] == verb
    assert rep["result"]["message"] == f"{verb} done"
    assert len(ctl.calls) == 1 and ctl.calls[0][0] == verb
    validator("command_reply.json").validate(rep)
    jsonschema.validate(payload, {"$ref": f"#/$defs/{verb}", **load_schema("command_request.json")})
    assert inbox.audit[-1][1] == verb


def test_valid_commands_map_to_control_arguments() -> None:
    inbox, ctl = CommandInbox(timeout_s=2.0), FakeControl()
    with LoopThread(inbox, ctl):
        assert inbox.submit("set_mode", b'{"mode": "cooperative"}')["ok"]
        assert inbox.submit("start_experiment", b'{"experiment": 2, "user": 3, "duration_s": 30}')["ok"]
        assert inbox.submit("set_observer_param", b'{"observer": "kf_int", "param": "q", "value": 0.5}')["ok"]
        assert inbox.submit("enable_motor", b"")["ok"]  # empty payload = {}
    assert ctl.state["mode"] is Mode.COOPERATIVE
    assert ctl.calls[1] == ("start_experiment", 2, 3, 30.0)
    assert ctl.state["params"] == {("kf_int", "q"): 0.5}
    assert ctl.state["motor"] is True


@pytest.mark.parametrize(("verb", "payload", "reason"), INVALID)
def test_invalid_commands_are_rejected_with_a_reason_and_change_nothing(
    verb: str, payload: bytes, reason: str
) -> None:
    inbox, ctl = CommandInbox(timeout_s=0.5), FakeControl()
    before = repr(ctl.state)
    rep = inbox.submit(verb, payload)  # no loop running: a rejection must not wait for it
    assert rep["ok"] is False and rep["verb"] == verb
    assert reason.lower() in rep["error"].lower(), rep["error"]
    assert inbox.pending() == 0
    assert inbox.poll(ctl) == 0
    assert ctl.calls == [] and repr(ctl.state) == before
    assert inbox.counters["rejected"] == 1
    validator("command_reply.json").validate(rep)


def test_invalid_payloads_also_fail_the_request_schema() -> None:
    schema = load_schema("command_request.json")
    for verb, payload, _ in INVALID:
        if verb not in VERBS:
            continue
        try:
            data = orjson.loads(payload)
        except orjson.JSONDecodeError:
            continue
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(data, {"$ref": f"#/$defs/{verb}", **schema})


def test_refusal_by_the_daemon_is_an_error_reply_and_changes_nothing() -> None:
    inbox, ctl = CommandInbox(timeout_s=2.0), FakeControl(refuse={"reset_faults", "set_mode"})
    with LoopThread(inbox, ctl):
        rep = inbox.submit("reset_faults", b"{}")
        rep2 = inbox.submit("set_mode", b'{"mode": "resistive"}')
    assert rep == {
        "ok": False,
        "verb": "reset_faults",
        "error": "reset_faults refused by the safety supervisor",
    }
    assert rep2["ok"] is False and ctl.state["mode"] is Mode.PASSIVE
    assert inbox.counters["refused"] == 2


def test_exception_in_control_is_reported_not_raised_in_the_loop() -> None:
    class Broken(FakeControl):
        def enable_motor(self) -> tuple[bool, str]:
            raise RuntimeError("bus off")

    inbox = CommandInbox(timeout_s=2.0)
    with LoopThread(inbox, Broken()):
        rep = inbox.submit("enable_motor", b"{}")
    assert rep["ok"] is False and "bus off" in rep["error"]


def test_timed_out_command_is_withdrawn_and_never_applied_late() -> None:
    inbox, ctl = CommandInbox(timeout_s=0.05), FakeControl()
    rep = inbox.submit("enable_motor", b"{}")  # no loop: nobody takes it
    assert rep["ok"] is False and "timeout" in rep["error"]
    assert inbox.poll(ctl) == 0  # the loop comes back later: nothing is applied
    assert ctl.calls == [] and ctl.state["motor"] is False


def test_poll_does_nothing_when_empty() -> None:
    # its cost per call is a figure in benchmarks/io_costs.py (wall-clock bounds flake on a busy host)
    inbox, ctl = CommandInbox(), FakeControl()
    assert all(inbox.poll(ctl) == 0 for _ in range(1000))
    assert ctl.calls == []


def test_param_table_and_schema_agree() -> None:
    schema = request_schema()
    assert schema == load_schema("command_request.json")
    for obs in OBSERVERS:
        for param, (lo, hi) in PARAM_BOUNDS[observer_algorithm(obs)].items():
            for value in (lo, hi, (lo + hi) / 2):
                parse_command(
                    "set_observer_param", orjson.dumps({"observer": obs, "param": param, "value": value})
                )
            for value in (lo / 2 if lo > 0 else -1.0, hi * 2):
                with pytest.raises(ValueError, match="out of bounds"):
                    parse_command(
                        "set_observer_param", orjson.dumps({"observer": obs, "param": param, "value": value})
                    )


class RecordingClaims:
    """A claim table that records every mark with the simulated time it was made at."""

    def __init__(self, clock: SimClock) -> None:
        self.clock = clock
        self.marks: list[tuple[int, int]] = []

    def mark(self, k: int, state: int) -> None:
        self.marks.append((k, state))
        self.clock.on_mark(k, state)


class SimClock:
    """The inbox's clock; ``jump_on_claim``: the time moves past the deadline right after the claim
    (the loop preempted between its claim and its clock re-check)."""

    def __init__(self, t: float = 0.0, jump_on_claim: float | None = None) -> None:
        self.t = t
        self.jump_on_claim = jump_on_claim

    def __call__(self) -> float:
        return self.t

    def on_mark(self, k: int, state: int) -> None:
        if state == CLAIMED and self.jump_on_claim is not None:
            self.t = self.jump_on_claim


@pytest.mark.parametrize("verb", ["set_mode", "disable_motor", "stop_experiment"])
def test_inbox_claims_before_applying_and_records_the_outcome(verb: str) -> None:
    clock = SimClock()
    claims = RecordingClaims(clock)
    seen: list[list[tuple[int, int]]] = []

    class Checking(FakeControl):
        def _do(self, v: str, *args: object) -> tuple[bool, str]:
            seen.append(list(claims.marks))  # what the gate could read while the loop applies it
            return super()._do(v, *args)

    inbox, ctl = CommandInbox(clock=clock), Checking()
    replies: list[dict] = []
    payload = b'{"mode": "resistive"}' if verb == "set_mode" else b"{}"
    assert inbox.submit_async(verb, payload, 0.5, replies.append, claims=claims, k=7) is None
    assert claims.marks == []  # queued: not claimed yet
    clock.t = 0.49
    assert inbox.poll(ctl) == 1
    assert seen == [[(7, CLAIMED)]]  # claimed before the control call
    assert claims.marks == [(7, CLAIMED), (7, APPLIED)]
    assert [r["ok"] for r in replies] == [True] and inbox.counters["accepted"] == 1


def test_inbox_marks_dropped_when_the_recheck_after_the_claim_fails() -> None:
    clock = SimClock(jump_on_claim=0.5001)  # before the deadline at the first check, after it once claimed
    claims = RecordingClaims(clock)
    inbox, ctl = CommandInbox(clock=clock), FakeControl()
    replies: list[dict] = []
    assert inbox.submit_async("enable_motor", b"{}", 0.5, replies.append, claims=claims, k=3) is None
    clock.t = 0.4999
    assert inbox.poll(ctl) == 0
    assert claims.marks == [(3, CLAIMED), (3, DROPPED)]
    assert ctl.calls == [] and ctl.state["motor"] is False  # never applied
    assert replies[0]["ok"] is False and replies[0]["error"].startswith("expired")
    assert inbox.counters["expired"] == 1 and inbox.counters["accepted"] == 0


def test_inbox_past_the_deadline_leaves_the_claim_table_alone() -> None:
    clock = SimClock()
    claims = RecordingClaims(clock)
    inbox, ctl = CommandInbox(clock=clock), FakeControl()
    replies: list[dict] = []
    assert inbox.submit_async("enable_motor", b"{}", 0.5, replies.append, claims=claims, k=1) is None
    clock.t = 0.6
    assert inbox.poll(ctl) == 0
    assert claims.marks == [] and ctl.calls == []  # unclaimed: the gate says "expired", truly
    assert replies[0]["error"].startswith("expired")
    # rejected at once (its deadline already passed): never queued, never marked
    rep = inbox.submit_async("enable_motor", b"{}", 0.5, replies.append, claims=claims, k=2)
    assert rep is not None and rep["error"].startswith("expired") and claims.marks == []


def test_inbox_marks_refusals_and_errors_refused() -> None:
    class Broken(FakeControl):
        def enable_motor(self) -> tuple[bool, str]:
            raise RuntimeError("bus off")

    clock = SimClock()
    claims = RecordingClaims(clock)
    inbox, ctl = CommandInbox(clock=clock), Broken(refuse={"reset_faults"})
    replies: list[dict] = []
    inbox.submit_async("reset_faults", b"{}", 0.5, replies.append, claims=claims, k=0)
    inbox.submit_async("enable_motor", b"{}", 0.5, replies.append, claims=claims, k=1)
    assert inbox.poll(ctl) == 2
    assert claims.marks == [(0, CLAIMED), (0, REFUSED), (1, CLAIMED), (1, REFUSED)]
    assert [r["ok"] for r in replies] == [False, False]
