"""Only the operator may move the motor (issue 15), on real Zenoh sessions over loopback.

Three processes: this test (the daemon's loop: emulator + daemon in lockstep, and its command inbox),
the daemon's I/O child (the Zenoh session with the shipped config: usrpwd + access control, or the
lab's mTLS variant; the command gate; the MCAP audit) and a peer (tests/helpers/cmdpeer.py) connecting as a
role. Counts and cycles are asserted, never wall-clock durations.
"""

from __future__ import annotations

import datetime as dt
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import orjson
import pytest
import zenoh
from helpers.faultlib import DEVICE
from helpers.zenoh_rig import PEER, ROOT, SecureDaemon

from anklebot_hil.commands.inbox import CommandInbox
from anklebot_hil.commands.parsing import STOP_VERBS, VERBS
from anklebot_hil.io.security.certs import create_ca, create_lab_pki, issue
from anklebot_hil.io.security.credentials import operator_zenoh_config
from anklebot_hil.io.streaming.command_server import send_command
from anklebot_hil.io.streaming.session import free_loopback_port

LAB_CFG = ROOT / "deploy" / "zenoh-lab.json5"

#: one valid payload per verb (every verb an attacker could try)
ATTACK = [
    ["set_mode", {"mode": "resistive"}],
    ["set_observer_param", {"observer": "kf_int", "param": "q", "value": 10.0}],
    ["disable_motor", {}],
    ["enable_motor", {}],
    ["start_experiment", {"experiment": 3, "user": 6, "duration_s": 3600.0}],
    ["stop_experiment", {}],
    ["reset_faults", {}],
]
assert {v for v, _ in ATTACK} == set(VERBS)

#: status fields that move by themselves (time, counters): everything else must not change
MOVING = {"t_s", "experiment_t_s", "uptime_s", "cycles", "loop_timing", "bus_load", "frames", "firmware"}


def peer(spec: dict, timeout_s: float = 90.0) -> dict:
    out = subprocess.run(
        [sys.executable, str(PEER), orjson.dumps(spec).decode()],
        capture_output=True,
        timeout=timeout_s,
        check=True,
    )
    return orjson.loads(out.stdout.strip().splitlines()[-1])


def still(status: dict) -> dict:
    return {k: v for k, v in status.items() if k not in MOVING}


@pytest.fixture
def daemon(tmp_path: Path) -> Iterator[SecureDaemon]:
    d = SecureDaemon(tmp_path)
    yield d
    if not d.result:
        d.close()


def test_only_the_operator_commands(daemon: SecureDaemon) -> None:
    d = daemon
    # the credentials were created on the daemon's first start, readable by its user only
    assert (d.creds / "operator.json").stat().st_mode & 0o777 == 0o600
    assert (d.creds / "zenoh-users.txt").stat().st_mode & 0o777 == 0o600
    before = still(d.rig.daemon.status())
    counters = dict(d.inbox.counters)
    outsiders = [peer(d.spec(role, send=ATTACK, timeout=1.0)) for role in ("none", "wrong", "observer")]
    assert "open_error" in outsiders[0] and "open_error" in outsiders[1]  # refused at the handshake
    obs = outsiders[2]
    assert "open_error" not in obs and obs["status_replies"] == 1  # observers may watch ...
    assert [v for v, _ in obs["sent"]] == [v for v, _ in ATTACK]
    assert all(not r["ok"] and r["error"].startswith("no reply") for _, r in obs["sent"])  # ... not command
    assert still(d.rig.daemon.status()) == before
    assert d.inbox.counters == counters  # nothing reached the loop

    with d.stepping():
        op = peer(d.spec("operator", send=[["set_mode", {"mode": "resistive"}], ["disable_motor", {}]]))
    assert [r["ok"] for _, r in op["sent"]] == [True, True], op
    st = d.rig.daemon.status()
    assert st["mode"] == "resistive" and st["motor_enable_requested"] is False
    audit = d.close()
    # access control kept the observer's commands away from the daemon's Python: no record, nothing applied
    assert [(a["verb"], a["outcome"]) for a in audit] == [
        ("set_mode", "applied"),
        ("disable_motor", "applied"),
    ]
    for a in audit:
        assert a["identity"] == {
            "user": "operator",
            "zid": op["zid"],
            "verified": True,
            "claimed": "operator",
        }
        assert a["reply"]["ok"] is True
    assert a["args"] == {} and audit[0]["args"] == {"mode": "resistive"}


def test_never_late_and_counters_add_up(tmp_path: Path) -> None:
    """2 000 commands queued at once with 0.6 s timeouts, a loop that spends ~5 ms per command."""
    applied: list[tuple[float, int]] = []
    inbox = CommandInbox(max_pending=5000)
    d = SecureDaemon(tmp_path, zen={"command_rate_per_s": 1e9, "command_burst": 1e9}, inbox=inbox)

    def slow_param(observer: str, param: str, value: float) -> tuple[bool, str]:
        """The loop's side of set_observer_param as a recorder that takes 5 ms (the daemon's own
        gain recomputation refuses a change while the previous one is pending: not under test here)."""
        applied.append((time.monotonic(), round((value - 1.0) * 100)))
        time.sleep(0.005)  # 5 ms: the backlog outgrows the deadline even from a sender slowed by load
        return True, f"{observer}.{param} = {value}"

    d.rig.daemon.set_observer_param = slow_param  # type: ignore[method-assign]
    n, timeout = 2000, 0.6
    flood = {
        "verb": "set_observer_param",
        "args_i": '{"observer": "gmo_int", "param": "K_I", "value": {v}}',
        "rate": 1e6,  # as fast as the peer can send
        "n": n,
        "timeout": timeout,
    }
    with d.stepping():
        out = peer(d.spec("operator", flood=flood), timeout_s=120)
    audit = d.close()
    gate = d.result["command_gate"]
    sent_t = out["flood"]["sent_t"]
    replies = out["flood"]["replies"]
    ok_ids = {int(i) for i, r in replies.items() if r["reply"]["ok"]}
    applied_ids = [i for _, i in applied]
    assert len(applied_ids) == len(set(applied_ids))
    by_id = {round((a["args"]["value"] - 1.0) * 100): a for a in audit}
    assert len(by_id) == n
    told_applied = {i for i, a in by_id.items() if a["outcome"] == "applied"}
    assert told_applied <= set(applied_ids)
    # applied-vs-expired is decided once (the loop's claim): nothing applied was answered otherwise
    assert gate["late_applied"] == 0, gate
    assert len(set(applied_ids) - told_applied) == gate["late_applied"]
    assert ok_ids <= set(applied_ids)  # nobody was told "ok" for a command that was not applied
    told_expired = {i for i, a in by_id.items() if a["outcome"] == "expired"}
    heard_expired = {int(i) for i, r in replies.items() if r["reply"].get("error", "").startswith("expired")}
    assert heard_expired <= told_expired
    assert not told_expired & set(applied_ids)  # every "expired" left no effect
    for t_apply, i in applied:  # CLOCK_MONOTONIC is system-wide: comparable across processes
        assert t_apply < sent_t[i] + timeout, (i, t_apply - sent_t[i])  # never after the sender gave up
    assert gate["received"] == n
    assert gate["applied"] + gate["refused"] + gate["rejected"] + gate["expired"] == n
    assert gate["applied"] + gate["late_applied"] == len(applied)
    print(f"never-late: {gate}")
    print(f"never-late: {gate['applied_reply_late']} applied with the loop's reply late, answered applied")
    assert 0 < gate["applied"] < n and gate["expired"] > 0, gate  # the backlog really expired
    assert d.inbox.counters["accepted"] == len(applied)
    not_ok = [r["reply"] for r in replies.values() if not r["reply"]["ok"]]
    # "zenoh: Timeout": the sender's own query timeout fired first (a loaded host); never-late is
    # the t_apply check above
    bad = [r for r in not_ok if not r["error"].startswith(("expired", "busy", "observer", "zenoh: Timeout"))]
    assert not bad, bad[:3]
    print(f"never-late: {len(replies)} of {n} replies reached the (overloaded) sender in time")
    assert len(audit) == n and {a["outcome"] for a in audit} <= {"applied", "expired", "rejected", "refused"}


class _SlowReplyInbox(CommandInbox):
    """Applies as usual, but hands each reply back ``delay_s`` later (a pump lagging behind)."""

    def __init__(self, delay_s: float) -> None:
        super().__init__()
        self.delay_s = delay_s
        self.timers: list[threading.Timer] = []

    def submit_async(self, verb, payload, deadline, callback, **kw):  # noqa: ANN001, ANN003, ANN201
        def later(rep: dict) -> None:
            t = threading.Timer(self.delay_s, callback, (rep,))
            self.timers.append(t)
            t.start()

        return super().submit_async(verb, payload, deadline, later, **kw)


def test_applied_with_its_reply_late_is_answered_applied(tmp_path: Path) -> None:
    """The loop applies each command in time but its reply reaches the gate only after the sender's
    budget: the gate answers from the claim table, "applied", never "expired" (normal and stop lane).
    Budget 2 s: applied within 1 s of arrival, answered at 1.94 s, the loop's reply 2.5 s after it."""
    inbox = _SlowReplyInbox(delay_s=2.5)
    d = SecureDaemon(tmp_path, zen={"command_timeout_s": 2.0}, inbox=inbox)
    cmds = [["set_mode", {"mode": "resistive"}], ["disable_motor", {}]]
    with d.stepping():
        op = peer(d.spec("operator", send=cmds, timeout=2.0))
        for t in list(inbox.timers):
            t.join(10)  # every late reply delivered to the gate before it closes
    st = d.rig.daemon.status()
    assert st["mode"] == "resistive" and st["motor_enable_requested"] is False  # both took effect
    audit = d.close()
    gate = d.result["command_gate"]
    print(f"reply-late: {gate}, sender saw {[r for _, r in op['sent']]}")
    assert [(a["verb"], a["outcome"]) for a in audit] == [(v, "applied") for v, _ in cmds]
    for a in audit:
        assert a["reply"]["ok"] is True and "late" in a["reply"]["result"]["message"], a
    for _, r in op["sent"]:  # the reply went out just inside the budget: on a loaded host Zenoh's own
        assert r["ok"] is True or r["error"] == "zenoh: Timeout", r  # timeout may still win
    assert (gate["applied"], gate["expired"], gate["applied_reply_late"]) == (2, 0, 2), gate
    # each loop reply reaches the gate after its answer (late_replies), unless the daemon closed first:
    # the timers ran in this process, the replies still cross to the I/O process (seen on a loaded host)
    assert gate["late_replies"] <= 2 and (gate["late_applied"], gate["late_refused"]) == (0, 0), gate
    assert inbox.counters["accepted"] == 2


class _ArrivalInbox(CommandInbox):
    """Records the loop cycle at which each stop-class command reached the inbox."""

    def __init__(self) -> None:
        super().__init__()
        self.cycle_of: Callable[[], int] = lambda: -1
        self.stop_arrivals: list[tuple[str, int]] = []
        self.other_arrivals = 0  # flood commands that reached the inbox so far

    def submit_async(self, verb, payload, deadline, callback, **kw):  # noqa: ANN001, ANN003, ANN201
        if verb in STOP_VERBS:
            self.stop_arrivals.append((verb, self.cycle_of()))
        else:
            self.other_arrivals += 1
        return super().submit_async(verb, payload, deadline, callback, **kw)


def test_flood_is_rate_limited_and_stop_gets_through(tmp_path: Path) -> None:
    """1 000 valid set_mode/s for 5 s from one operator source; the operator's disable_motor in the
    middle is answered and puts zero torque on the wire within 100 cycles of reaching the loop.

    Robust on a loaded host: the loop is lockstep (cycles, not wall time), the stop is sent once the
    flood is under way (its commands are reaching the inbox), and the rate-limit bound uses the
    flood's real sending time (a starved sender takes longer than 5 s)."""
    inbox = _ArrivalInbox()
    d = SecureDaemon(tmp_path, inbox=inbox)
    inbox.cycle_of = lambda: d.rig.k
    rate, seconds = 1000, 5.0
    flood = {"verb": "set_mode", "args": {"mode": "cooperative"}, "rate": rate, "n": int(rate * seconds)}
    proc = subprocess.Popen(
        [
            sys.executable,
            str(PEER),
            orjson.dumps(d.spec("operator", flood={**flood, "timeout": 1.0})).decode(),
        ],
        stdout=subprocess.PIPE,
    )
    stop_reply: dict = {}
    t_stop: list[float] = []

    def operator_stop() -> None:
        session = zenoh.open(operator_zenoh_config(d.endpoint, d.creds))
        try:
            deadline = time.monotonic() + 60.0
            while inbox.other_arrivals < 10 and time.monotonic() < deadline:
                time.sleep(0.01)  # the flood is under way (its sender may start slowly on a busy host)
            time.sleep(1.0)  # well inside the flood: 5 s of sending
            t_stop.append(time.monotonic())  # system-wide clock, as the sender's sent_t
            stop_reply.update(send_command(session, DEVICE, "disable_motor", timeout_s=2.0))
        finally:
            session.close()

    op = threading.Thread(target=operator_stop)
    op.start()
    # the sender prints ~200 kB of replies at the end: read them meanwhile, or it blocks on a full pipe
    printed: list[bytes] = []
    reader = threading.Thread(target=lambda: printed.append(proc.communicate()[0]))
    reader.start()
    k0 = d.rig.k
    while reader.is_alive():  # the loop, in lockstep, paced like a 2 kHz loop that sleeps
        d.rig.step(1)
        time.sleep(0.0005)
    op.join(10)
    d.rig.step(10)
    out = orjson.loads(printed[0].strip().splitlines()[-1])
    k1 = d.rig.k
    audit = d.close()
    gate = d.result["command_gate"]
    print(f"flood: {k1 - k0} cycles, gate {gate}, stop arrivals {inbox.stop_arrivals}")
    # the loop kept its rate: one command frame per cycle, no cycle skipped
    assert all(k in d.rig.cmds for k in range(k0, k1)), "a cycle sent no MOTOR_CMD"
    # the stop: answered, applied the next cycle, zero torque and enable 0 on the wire
    assert stop_reply.get("ok") is True, stop_reply
    [(verb, k_arr)] = inbox.stop_arrivals
    k_zero = next(k for k in range(k_arr, k1) if d.rig.cmds[k]["enable"] == 0)
    assert k_zero - k_arr <= 100, (k_arr, k_zero)
    assert d.rig.cmds[k_zero]["torque_setpoint_nm"] == 0.0
    assert d.rig.cmds[k_arr - 1]["enable"] == 1  # it was the stop that did it
    # the flood: all answered; at most rate limit x duration + burst applied; the rest rejected, counted
    sent = flood["n"]
    replies = out["flood"]["replies"]
    flood_gate = gate["received"] - 1  # minus the operator's stop
    assert flood_gate == sent
    assert gate["applied"] + gate["refused"] + gate["rejected"] + gate["expired"] == gate["received"]
    sent_t = out["flood"]["sent_t"]
    assert sent_t[0] < t_stop[0] < sent_t[-1]  # the stop went out while the flood was being sent
    span = sent_t[-1] - sent_t[0]  # >= 5 s; longer when the sender is starved
    allowed = 20 * (span + 2) + 20  # 20/s sustained (+ burst, + 2 s of margin), the stop exempt
    assert gate["applied"] - 1 <= allowed
    assert gate["rate_limited"] >= sent - allowed
    limited = [r for r in replies.values() if r["reply"].get("error", "").startswith("rate limit")]
    # the senders were told why; a starved host delays some replies past the sender's 1 s (Zenoh's
    # own "Timeout" reply, or none by the sender's end): those are bounded, not counted as told
    not_heard = (
        sent - len(replies) + sum(r["reply"].get("error", "").startswith("zenoh:") for r in replies.values())
    )
    assert not_heard <= 0.2 * sent, not_heard
    assert len(limited) + not_heard >= 0.9 * gate["rate_limited"], (len(limited), not_heard)
    assert sum(a["outcome"] == "rejected" for a in audit) == gate["rejected"]
    [stop_audit] = [a for a in audit if a["verb"] == "disable_motor"]
    assert stop_audit["outcome"] == "applied" and stop_audit["identity"]["user"] == "operator"


def test_lab_mtls_roles_by_certificate(tmp_path: Path) -> None:
    """deploy/zenoh-lab.json5 as shipped (paths and addresses moved to the test's): the operator's
    certificate commands; observer, foreign-CA and expired certificates do not."""
    pki = tmp_path / "tls"
    create_lab_pki(pki)
    other = create_ca(tmp_path / "other")
    foreign = issue(other, "operator", tmp_path / "other")
    ca = type(foreign)(pki / "ca.pem", pki / "ca-key.pem")
    old = issue(
        ca, "operator", tmp_path / "old", days=1, not_before=dt.datetime.now(dt.UTC) - dt.timedelta(days=3)
    )
    tls_port = free_loopback_port()
    text = LAB_CFG.read_text().replace("/etc/anklebot-hil/tls", str(pki))
    text = text.replace("tls/192.0.2.20:7447", f"tls/127.0.0.1:{tls_port}")
    d = SecureDaemon(tmp_path, config_text=text)

    def tls_peer(cert: Path, key: Path) -> dict:
        tls = {
            "root_ca_certificate": str(pki / "ca.pem"),
            "enable_mtls": True,
            "connect_certificate": str(cert),
            "connect_private_key": str(key),
        }
        spec = d.spec("tls", tls=tls, send=[["set_mode", {"mode": "resistive"}]], timeout=1.0)
        return peer({**spec, "connect": f"tls/127.0.0.1:{tls_port}"})

    assert "open_error" in tls_peer(foreign.cert, foreign.key)  # another CA: refused
    assert "open_error" in tls_peer(old.cert, old.key)  # expired: refused
    obs = tls_peer(pki / "observer.pem", pki / "observer-key.pem")
    assert obs["status_replies"] == 1 and obs["sent"][0][1]["error"].startswith("no reply")
    local = peer(d.spec("none", send=[["set_mode", {"mode": "resistive"}]], timeout=1.0))  # loopback tcp
    assert local["status_replies"] == 1 and local["sent"][0][1]["error"].startswith("no reply")
    assert d.rig.daemon.status()["mode"] != "resistive"
    with d.stepping():
        op = tls_peer(pki / "operator.pem", pki / "operator-key.pem")
    assert op["sent"][0][1]["ok"] is True, op
    audit = d.close()
    [rec] = audit
    assert rec["identity"]["user"] == "operator" and rec["identity"]["zid"] == op["zid"]  # the cert's CN
    assert rec["outcome"] == "applied"
