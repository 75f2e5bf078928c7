"""CommandGate with a simulated clock and a claim table: the reply always says what the loop did.

No processes, no Zenoh, no wall clock: the gate's ``clock=`` and ``expire(now)`` drive time, the
claim table is written by hand (the loop's side) or by a real :class:`CommandInbox` polled here.
"""

from __future__ import annotations

import pytest
from helpers.commands_rig import FakeControl

from anklebot_hil.commands.gate import CommandGate
from anklebot_hil.commands.identity import Identity, identify
from anklebot_hil.commands.inbox import APPLIED, CLAIMED, DROPPED, REFUSED, UNCLAIMED, CommandInbox
from anklebot_hil.io.shm import SharedClaimTable

ME = Identity(user="operator", zid="z1", verified=True)
PAYLOAD = {"set_mode": b'{"mode": "resistive"}', "disable_motor": b"{}"}
VERBS = sorted(PAYLOAD)  # a normal verb and a stop-lane verb: the same path


class FakeClaims:
    """The gate's view of the claim table: ``state(k)``; the test plays the loop with ``mark``."""

    def __init__(self, slots: int = 64) -> None:
        self.slots = slots
        self._s: dict[int, int] = {}

    def mark(self, k: int, state: int) -> None:
        self._s[k % self.slots] = (k << 2) | state

    def state(self, k: int) -> int:
        v = self._s.get(k % self.slots, -1)
        return v & 3 if v >= 0 and v >> 2 == k else UNCLAIMED


class Rig:
    """A gate (budget 1 s, t0 = 0) with its forwards, replies and audit records."""

    def __init__(self, claims: FakeClaims | SharedClaimTable | None = None, window: int = 64) -> None:
        """``window``: commands with the loop at once (the fair queue's own tests set it)."""
        self.t = 0.0
        self.forwarded: list[tuple[int, str, bytes, float, bool]] = []
        self.replies: list[dict] = []
        self.audit: list[dict] = []
        self.gate = CommandGate(
            lambda *a: self.forwarded.append(a),
            audit=self.audit.append,
            budget_s=1.0,
            clock=lambda: self.t,
            claims=claims,
            window=window,
        )

    def send(self, verb: str) -> int:
        n = len(self.forwarded)
        self.gate.admit(verb, PAYLOAD[verb], ME, self.replies.append, t0=self.t)
        assert len(self.forwarded) == n + 1, self.replies[-1:]
        return self.forwarded[-1][0]

    def at(self, t: float) -> int:
        self.t = t
        return self.gate.expire()

    def counters_add_up(self) -> dict:
        c = self.gate.stats()
        answered = c["applied"] + c["refused"] + c["rejected"] + c["expired"]
        assert c["received"] == answered + c["pending"], c
        assert len(self.replies) == len(self.audit) == answered
        return c


def applied_reply(verb: str) -> dict:
    return {"ok": True, "verb": verb, "result": {"args": {}, "message": "done"}}


@pytest.mark.parametrize("verb", VERBS)
@pytest.mark.parametrize("state", [APPLIED, CLAIMED])
def test_claimed_but_reply_late_is_answered_applied_never_expired(verb: str, state: int) -> None:
    claims = FakeClaims()
    r = Rig(claims)
    k = r.send(verb)
    assert r.forwarded[0][3] == pytest.approx(0.5) and r.forwarded[0][4] is (verb == "disable_motor")
    claims.mark(k, CLAIMED)
    if state == APPLIED:
        claims.mark(k, APPLIED)
    assert r.at(0.9) == 0 and r.replies == []  # reply_by: claimed, so the gate keeps waiting
    assert r.at(0.96) == 0 and r.replies == []
    assert r.at(0.97) == 1  # final_by, still no reply from the loop: answered from the claim
    [rep] = r.replies
    assert rep["ok"] is True and rep["verb"] == verb
    assert "applied" in rep["result"]["message"] and "late" in rep["result"]["message"]
    assert [a["outcome"] for a in r.audit] == ["applied"] and r.audit[0]["reply"] == rep
    c = r.counters_add_up()
    assert (c["applied"], c["expired"], c["applied_reply_late"], c["pending"]) == (1, 0, 1, 0)
    r.gate.deliver(k, applied_reply(verb))  # the loop's reply, at last: counted, not answered again
    c = r.counters_add_up()
    assert len(r.replies) == 1 and c["late_replies"] == 1
    assert c["late_applied"] == 0 and c["late_refused"] == 0


@pytest.mark.parametrize("verb", VERBS)
def test_claimed_and_reply_arrives_while_held_is_the_loops_reply(verb: str) -> None:
    claims = FakeClaims()
    r = Rig(claims)
    k = r.send(verb)
    claims.mark(k, CLAIMED)
    claims.mark(k, APPLIED)
    assert r.at(0.95) == 0
    r.gate.deliver(k, applied_reply(verb))
    assert r.replies == [applied_reply(verb)]
    assert r.at(1.0) == 0
    c = r.counters_add_up()
    assert (c["applied"], c["applied_reply_late"], c["late_replies"]) == (1, 0, 0)


@pytest.mark.parametrize("verb", VERBS)
def test_unclaimed_is_expired(verb: str) -> None:
    r = Rig(FakeClaims())
    k = r.send(verb)
    assert r.at(0.89) == 0
    assert r.at(0.9) == 1
    [rep] = r.replies
    assert rep["ok"] is False and rep["error"].startswith("expired") and "never applied" in rep["error"]
    assert r.audit[0]["outcome"] == "expired"
    c = r.counters_add_up()
    assert (c["expired"], c["applied"], c["pending"]) == (1, 0, 0)
    r.gate.deliver(k, {"ok": False, "verb": verb, "error": "expired: the loop took it after its deadline"})
    c = r.counters_add_up()
    assert c["late_replies"] == 1 and c["late_applied"] == 0 and len(r.replies) == 1


@pytest.mark.parametrize("verb", VERBS)
@pytest.mark.parametrize("seen_claimed", [True, False])
def test_claim_then_dropped_after_recheck_is_expired(verb: str, seen_claimed: bool) -> None:
    """The loop claimed it, its clock re-check failed, it marked it dropped: "expired" is true."""
    claims = FakeClaims()
    r = Rig(claims)
    k = r.send(verb)
    claims.mark(k, CLAIMED)
    if seen_claimed:  # the gate reads the slot between the loop's claim and its "dropped"
        assert r.at(0.9) == 0 and r.replies == []
    claims.mark(k, DROPPED)
    assert r.at(0.97 if seen_claimed else 0.9) == 1
    [rep] = r.replies
    assert rep["ok"] is False and rep["error"].startswith("expired")
    c = r.counters_add_up()
    assert (c["expired"], c["applied"], c["applied_reply_late"]) == (1, 0, 0)


def test_refused_with_reply_late_is_refused() -> None:
    claims = FakeClaims()
    r = Rig(claims)
    k = r.send("set_mode")
    claims.mark(k, CLAIMED)
    claims.mark(k, REFUSED)
    assert r.at(0.9) == 0
    assert r.at(0.97) == 1
    [rep] = r.replies
    assert rep["ok"] is False and rep["error"].startswith("refused") and "late" in rep["error"]
    c = r.counters_add_up()
    assert (c["refused"], c["refused_reply_late"], c["expired"]) == (1, 1, 0)


def test_tripwires() -> None:
    """late_applied: an "ok" after "expired" (only without a claim table); late_refused: a refusal
    after "applied" was answered from a CLAIMED slot (a loop stuck inside one apply call)."""
    r = Rig(None)
    k = r.send("set_mode")
    assert r.at(0.9) == 1 and r.replies[0]["error"].startswith("expired")
    r.gate.deliver(k, applied_reply("set_mode"))
    assert r.gate.stats()["late_applied"] == 1

    claims = FakeClaims()
    r = Rig(claims)
    k = r.send("set_mode")
    claims.mark(k, CLAIMED)
    assert r.at(0.9) == 0 and r.at(0.97) == 1 and r.replies[0]["ok"] is True
    r.gate.deliver(k, {"ok": False, "verb": "set_mode", "error": "refused"})
    c = r.counters_add_up()
    assert c["late_refused"] == 1 and c["late_applied"] == 0


def test_a_claim_slot_is_not_reused_while_its_command_waits() -> None:
    r = Rig(FakeClaims(slots=2))
    k0, k1 = r.send("set_mode"), r.send("disable_motor")
    r.gate.admit("set_mode", PAYLOAD["set_mode"], ME, r.replies.append, t0=r.t)  # k0's slot: busy
    assert len(r.forwarded) == 2 and r.replies[-1]["error"].startswith("busy")
    r.gate.deliver(k0, applied_reply("set_mode"))
    assert r.send("set_mode") == k0 + 2 and k1 == k0 + 1
    c = r.counters_add_up()
    assert (c["received"], c["rejected"], c["applied"], c["pending"]) == (4, 1, 1, 2)


@pytest.mark.parametrize("verb", VERBS)
def test_gate_and_inbox_agree_through_a_shared_claim_table(verb: str) -> None:
    """The real pieces on one simulated clock: the inbox (loop side) applies before apply_by, its
    reply is held back (a slow pump); the gate answers "applied"; a command the loop takes after
    apply_by is dropped and answered "expired", and nothing was applied."""
    claims = SharedClaimTable(slots=8)
    try:
        r = Rig(claims)
        inbox, ctl = CommandInbox(clock=lambda: r.t), FakeControl()
        held: list[tuple[int, dict]] = []  # the loop's replies, never pumped back in time

        def relay(k: int) -> None:
            _, v, payload, apply_by, _ = r.forwarded[k]
            assert (
                inbox.submit_async(
                    v, payload, apply_by, lambda rep: held.append((k, rep)), claims=claims, k=k
                )
                is None
            )

        k_in_time = r.send(verb)
        relay(k_in_time)
        r.t = 0.2
        k_late = r.send(verb)  # t0 = 0.2: apply_by 0.7
        relay(k_late)
        r.t = 0.49
        assert inbox.poll(ctl) == 2 and len(ctl.calls) == 2  # both in time
        assert claims.state(k_in_time) == APPLIED and claims.state(k_late) == APPLIED
        r.t = 0.5
        k_drop = r.send(verb)  # t0 = 0.5: apply_by 1.0
        relay(k_drop)
        r.t = 1.01
        assert inbox.poll(ctl) == 0 and len(ctl.calls) == 2  # after apply_by: dropped, not applied
        assert claims.state(k_drop) == UNCLAIMED  # dropped at the first check: never claimed
        assert [k for k, _ in held] == [k_in_time, k_late, k_drop]
        assert held[2][1]["error"].startswith("expired")
        r.at(1.01)  # k_in_time (t0 0) is past final_by 0.97: answered from its claim
        assert [rep["ok"] for rep in r.replies] == [True]
        assert r.at(1.15) == 0  # k_late (t0 0.2): past reply_by 1.1, claimed: held until 1.17
        assert r.at(1.18) == 1
        r.at(1.41)  # k_drop: past reply_by 1.4, unclaimed -> expired
        assert [rep["ok"] for rep in r.replies] == [True, True, False]
        assert r.replies[2]["error"].startswith("expired")
        for k, rep in held:
            r.gate.deliver(k, rep)
        c = r.counters_add_up()
        assert (c["applied"], c["expired"], c["applied_reply_late"], c["late_applied"]) == (2, 1, 2, 0)
        assert c["late_replies"] == 3 and c["pending"] == 0
        assert inbox.counters["accepted"] == 2 and inbox.counters["expired"] == 1
    finally:
        claims.close()


def test_shared_claim_table_encoding() -> None:
    t = SharedClaimTable(slots=4)
    other = SharedClaimTable(4, name=t.name)  # the I/O process's attachment
    try:
        assert [t.state(k) for k in range(8)] == [UNCLAIMED] * 8
        t.mark(5, CLAIMED)
        assert other.state(5) == CLAIMED and other.state(1) == UNCLAIMED and other.state(9) == UNCLAIMED
        for s in (APPLIED, REFUSED, DROPPED):
            t.mark(5, s)
            assert other.state(5) == s
        t.mark(9, APPLIED)  # the slot's next owner
        assert other.state(5) == UNCLAIMED and other.state(9) == APPLIED
        t.mark((1 << 60) + 1, APPLIED)
        assert other.state((1 << 60) + 1) == APPLIED
    finally:
        other.close()
        t.close()
    t.mark(3, CLAIMED)  # after close: a mark from a command still in the inbox goes nowhere
    assert t.state(3) == CLAIMED


# -- identity, per-identity rate limit, fair queue (issue 36) ----------------------------------------
A = Identity(user="operator", zid="za", verified=True)
B = Identity(user="operator2", zid="zb", verified=True)


def _send(r: Rig, who: Identity, verb: str = "set_mode") -> None:
    r.gate.admit(verb, PAYLOAD[verb], who, r.replies.append, t0=r.t)


def test_unverified_identity_is_refused_with_its_reason_and_audited() -> None:
    r = Rig()
    ghost = Identity(
        user="operator", zid="feed", verified=False, claimed="operator", refusal="zid feed is not connected"
    )
    for verb in VERBS:  # a stop too: who sent it must be known before anything is applied
        _send(r, ghost, verb)
    assert r.forwarded == []
    assert [rep["error"] for rep in r.replies] == [
        "identity not verified: zid feed is not connected; not applied"
    ] * len(VERBS)
    assert [(a["outcome"], a["identity"]["zid"], a["identity"]["verified"]) for a in r.audit] == [
        ("refused", "feed", False)
    ] * len(VERBS)
    c = r.counters_add_up()
    assert (c["refused"], c["unverified"], c["applied"]) == (len(VERBS), len(VERBS), 0)


def test_rate_limit_is_per_identity_whatever_the_zid() -> None:
    """One identity under 50 different zids (sessions) gets the burst, then rate x elapsed; a second
    identity has its own bucket."""
    r = Rig(window=10_000)
    rate, burst = r.gate.limiter.rate, r.gate.limiter.burst
    for i in range(50):
        _send(r, Identity(user="operator", zid=f"z{i}", verified=True))
    assert len(r.forwarded) == burst
    r.t = 0.5  # rate x 0.5 s more tokens
    for i in range(50):
        _send(r, Identity(user="operator", zid=f"y{i}", verified=True))
    assert len(r.forwarded) == burst + rate * 0.5
    _send(r, B)
    assert len(r.forwarded) == burst + rate * 0.5 + 1 and r.forwarded[-1][1] == "set_mode"
    c = r.gate.stats()
    assert c["rate_limited"] == 100 - burst - rate * 0.5
    assert all("from operator;" in rep["error"] for rep in r.replies)


def test_fair_queue_serves_the_other_identity_next() -> None:
    """A's backlog of 15 waits in its queue (window 2); B's one command is the next forwarded, before
    the 13 of A's that arrived earlier; a stop from A goes out at once, outside the window."""
    r = Rig(window=2)
    for _ in range(15):
        _send(r, A)
    assert [f[0] for f in r.forwarded] == [0, 1]  # the window: two with the loop
    _send(r, B)  # k = 15
    _send(r, A, "disable_motor")  # k = 16: the stop lane
    assert [f[0] for f in r.forwarded] == [0, 1, 16] and r.forwarded[-1][4] is True
    r.gate.deliver(0, applied_reply("set_mode"))  # a place frees: A's turn was last, B is next
    assert r.forwarded[-1][0] == 15
    order = []
    for k in [1, 15, *range(2, 13)]:
        r.gate.deliver(k, applied_reply("set_mode"))
        order.append(r.forwarded[-1][0])
    assert order == list(range(2, 15))  # then A's backlog, in its order
    assert r.gate.stats()["in_flight"] == 2


def test_fair_queue_does_not_forward_a_command_past_its_apply_by() -> None:
    r = Rig(window=1)
    _send(r, A)
    _send(r, A)  # queued behind the first, apply_by 0.5
    r.t = 0.6
    r.gate.deliver(0, applied_reply("set_mode"))
    assert [f[0] for f in r.forwarded] == [0]  # never handed to the loop
    r.at(0.91)
    assert r.replies[-1]["error"].startswith("expired") and r.gate.stats()["in_flight"] == 0


def test_identify_trusts_only_what_zenoh_authenticated() -> None:
    """The sender is the user the ACL bound to the key's last chunk; a claimed zid must be connected
    (and, under mTLS, over a link with the same CN); without access control: anonymous."""
    links = {"za": (True, None), "zt": (True, "operator")}

    def link(z: str) -> tuple[bool, str | None]:
        return links.get(z, (False, None))

    users = ["operator", "operator2"]
    ok = identify("operator2", "za", users, link)
    assert (ok.user, ok.verified, ok.refusal) == ("operator2", True, None)
    assert identify("operator", None, users, link).verified  # no zid claimed: the user alone
    refused = {
        (None, "za"): "the key names no sender",
        ("root", "za"): "'root' is not a command identity",
        ("operator", "feed"): "zid feed is not a peer connected",
        ("operator2", "zt"): "zid zt is connected over a link authenticated as 'operator', not 'operator2'",
    }
    for (user, zid), why in refused.items():
        i = identify(user, zid, users, link)
        assert not i.verified and i.refusal is not None and i.refusal.startswith(why), (user, zid, i)
    anon = identify("operator", "feed", None, link)
    assert (anon.user, anon.verified, anon.refusal) == (None, False, None)  # admitted, as anonymous
