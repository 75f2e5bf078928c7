"""Issue 36 on real Zenoh sessions over loopback: only the daemon publishes; a command's sender is the
identity Zenoh authenticated; one operator's flood neither exceeds its rate nor starves another's.

The rig is tests/io/test_security_zenoh.py's: the lockstep daemon in this process, its I/O child (the
shipped config's usrpwd + access control), peers in other processes (tests/helpers/cmdpeer.py) or here.
Counts and orders are asserted, never wall-clock durations.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import orjson
import zenoh
from helpers.faultlib import DEVICE
from helpers.zenoh_rig import DEFAULT_CFG, PEER, SecureDaemon

from anklebot_hil.core.record import COL
from anklebot_hil.io.security.credentials import (
    USERS_FILE,
    init_credentials,
    observer_zenoh_config,
    operator_zenoh_config,
)
from anklebot_hil.io.streaming.command_server import send_command
from anklebot_hil.io.streaming.keys import Keys

KEYS = Keys(DEVICE)
SPOOF = b'{"spoofed": true}'


def _rows(d: SecureDaemon, n: int) -> None:
    """``n`` records into the I/O process's ring (what the daemon's loop writes): published as
    ``state`` batches, with a flag change every 50 rows for ``safety`` messages."""
    for k in range(n):
        row = d.io.ring.slot()
        row[:] = 0.0
        row[COL["cycle"]], row[COL["t_s"]], row[COL["flags"]] = k, k * 5e-4, (k // 50) % 2
        d.io.ring.commit()
        if k % 20 == 0:
            time.sleep(0.01)


def _wait(cond, timeout_s: float = 30.0) -> None:  # noqa: ANN001 - a predicate
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.01)


def test_observer_cannot_publish_fake_alive_or_command(tmp_path: Path) -> None:
    """An observer's put on safety/state never reaches an operator's subscriber, its liveliness token
    `anklebot/ghost01/alive` is never seen, its queries on cmd/** get no reply; the daemon's own
    batches and token do reach the operator (the ACL lets the daemon publish)."""
    d = SecureDaemon(tmp_path)
    op = zenoh.open(operator_zenoh_config(d.endpoint, d.creds))
    obs = zenoh.open(observer_zenoh_config(d.endpoint, d.creds))
    got: dict[str, list[bytes]] = {"state": [], "safety": []}
    alive: list[str] = []
    try:
        subs = [
            op.declare_subscriber(getattr(KEYS, k), lambda s, k=k: got[k].append(s.payload.to_bytes()))
            for k in got
        ]
        subs.append(
            op.liveliness().declare_subscriber(
                "anklebot/*/alive", lambda s: alive.append(str(s.key_expr)), history=True
            )
        )
        _wait(lambda: KEYS.alive in alive)  # the daemon's token seen: the operator's routes are up
        time.sleep(0.5)  # and its declarations reached the daemon
        with d.stepping():
            for _ in range(5):
                obs.put(KEYS.safety, SPOOF)
                obs.put(KEYS.state, SPOOF)
            ghost = obs.liveliness().declare_token("anklebot/ghost01/alive")
            _rows(d, 2000)
            _wait(lambda: len(got["state"]) >= 5 and bool(got["safety"]))  # the daemon's own, after
            for _ in range(5):  # and once more while the daemon's stream flows
                obs.put(KEYS.safety, SPOOF)
                obs.put(KEYS.state, SPOOF)
            time.sleep(0.5)
        seen_alive: list[str] = []
        deadline = time.monotonic() + 30.0  # a loaded host may answer the first get late
        while not seen_alive and time.monotonic() < deadline:
            seen_alive = [
                str(r.ok.key_expr) for r in op.liveliness().get("anklebot/*/alive", timeout=5.0) if r.ok
            ]
        cmd_replies = [
            list(obs.get(key, payload=b'{"mode": "resistive"}', timeout=1.0))
            for key in (KEYS.cmd("set_mode"), f"{KEYS.cmd_prefix}/set_mode", f"{KEYS.cmd_prefix}/**")
        ]
        ghost.undeclare()
        for s in subs:
            s.undeclare()
    finally:
        obs.close()
        op.close()
    status_mode = d.rig.daemon.status()["mode"]
    audit = d.close()
    assert len(got["state"]) >= 5 and got["safety"], "the daemon's own batches must reach the operator"
    assert SPOOF not in got["state"] and SPOOF not in got["safety"], "an observer's put got through"
    assert seen_alive == [KEYS.alive] and "anklebot/ghost01/alive" not in alive
    assert KEYS.alive in alive
    assert cmd_replies == [[], [], []] and audit == [] and status_mode != "resistive"


def _flood_peer(d: SecureDaemon, spec: dict) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, str(PEER), orjson.dumps(d.spec("operator", flood=spec)).decode()],
        stdout=subprocess.PIPE,
    )


def _result(proc: subprocess.Popen) -> dict:
    out, _ = proc.communicate(timeout=120)
    return orjson.loads(out.strip().splitlines()[-1])["flood"]


def test_zid_spoof_flood_stays_within_the_rate_of_its_identity(tmp_path: Path) -> None:
    """60 commands claiming random zids: all refused as unverified, audited, none applied. Then 300
    from three sessions of the same operator (three real zids): at most burst + rate x the time the
    flood took are applied, as for one sender."""
    d = SecureDaemon(tmp_path)
    rate, burst = 20.0, 20.0  # the daemon's defaults (CommandGate)
    base = {"verb": "set_mode", "args": {"mode": "cooperative"}, "rate": 1000.0, "timeout": 2.0}
    with d.stepping():
        spoof = _result(_flood_peer(d, {**base, "n": 60, "zids": "random"}))
        multi = _result(_flood_peer(d, {**base, "n": 300, "sessions": 3}))
    audit = d.close()
    gate = d.result["command_gate"]
    assert len(spoof["replies"]) == 60
    assert all(
        r["reply"]["error"].startswith("identity not verified: zid ") for r in spoof["replies"].values()
    ), list(spoof["replies"].values())[:2]
    refused = [a for a in audit if a["outcome"] == "refused"]
    assert len(refused) == 60 == gate["unverified"]
    assert all(a["identity"]["verified"] is False and a["identity"]["user"] == "operator" for a in refused)
    # the bucket of "operator" fills only between the first and the last of its commands' arrivals
    flood = [a for a in audit if a["outcome"] != "refused"]
    assert len(flood) == 300
    arrivals = [a["t_unix_s"] - a["latency_s"] for a in flood]
    span = max(arrivals) - min(arrivals)
    applied = [a for a in flood if a["outcome"] == "applied"]
    assert len({a["identity"]["zid"] for a in applied}) >= 2  # the flood did use several sessions
    print(f"zid-spoof: {len(applied)} of 300 applied in {span:.2f} s, bound {burst + rate * span:.1f}")
    assert len(applied) <= burst + rate * span + 1  # + 1: arrival times read back to the ms
    assert gate["rate_limited"] >= 300 - (burst + rate * span + 1)
    assert all(a["identity"]["user"] == "operator" and a["identity"]["verified"] for a in applied)
    errors = [r["reply"]["error"] for r in multi["replies"].values() if not r["reply"]["ok"]]
    limited = [e for e in errors if e.startswith("rate limit")]  # others: expired / Zenoh timeout
    assert limited and all(
        e.startswith("rate limit: more than 20 commands/s from operator;") for e in limited
    )


def test_command_without_a_verifiable_sender_is_refused_with_the_reason(tmp_path: Path) -> None:
    """An operator session's command on cmd/<verb> (no sender in the key): refused, told why,
    audited as refused; the same command on its own cmd/<verb>/operator key is applied."""
    d = SecureDaemon(tmp_path)
    s = zenoh.open(operator_zenoh_config(d.endpoint, d.creds))
    try:
        time.sleep(0.5)
        att = orjson.dumps({"zid": str(s.zid()), "timeout_s": 2.0})
        with d.stepping():
            bare = [
                orjson.loads(r.ok.payload.to_bytes())
                for r in s.get(
                    f"{KEYS.cmd_prefix}/set_mode",
                    payload=b'{"mode": "resistive"}',
                    attachment=att,
                    timeout=2.0,
                )
                if r.ok
            ]
            mode_after_bare = d.rig.daemon.status()["mode"]
            as_other = send_command(s, DEVICE, "set_mode", {"mode": "resistive"}, user="operator2")
            own = send_command(s, DEVICE, "set_mode", {"mode": "resistive"})
    finally:
        s.close()
    audit = d.close()
    assert len(bare) == 1 and bare[0]["ok"] is False, bare
    assert bare[0]["error"].startswith("identity not verified: the key names no sender"), bare
    assert mode_after_bare != "resistive"
    assert as_other["error"].startswith("no reply")  # the ACL: only operator2 may use operator2's key
    assert own["ok"] is True
    assert [(a["outcome"], a["identity"]["verified"], a["identity"]["claimed"]) for a in audit] == [
        ("refused", False, None),
        ("applied", True, "operator"),
    ]
    assert audit[0]["reply"] == bare[0]


def test_second_operator_is_served_before_the_first_ones_backlog(tmp_path: Path) -> None:
    """Operator A floods 300 set_observer_param (no rate limit, a loop that spends 10 ms on each, so
    a backlog builds in A's queue); operator B's command and A's own disable_motor sent during it
    are applied after at most `window` (2) of A's commands, before A's earlier backlog."""
    cfg_text = DEFAULT_CFG.read_text().replace(
        'usernames: ["operator"]', 'usernames: ["operator", "operator2"]'
    )
    assert cfg_text != DEFAULT_CFG.read_text()
    creds = init_credentials(tmp_path / "creds")
    with open(creds / USERS_FILE, "a") as fh:
        fh.write("operator2:second-operator-password\n")
    d = SecureDaemon(tmp_path, config_text=cfg_text, zen={"command_rate_per_s": 1e9, "command_burst": 1e9})
    window = 2  # the daemon's default
    applied: list[tuple[float, float]] = []  # (wall time, value) per applied set_observer_param
    stops: list[float] = []

    def slow_param(observer: str, param: str, value: float) -> tuple[bool, str]:
        applied.append((time.time(), value))
        time.sleep(0.01)
        return True, f"{observer}.{param} = {value}"

    disable = d.rig.daemon.disable_motor

    def record_stop() -> tuple[bool, str]:
        stops.append(time.time())
        return disable()

    d.rig.daemon.set_observer_param = slow_param  # type: ignore[method-assign]
    d.rig.daemon.disable_motor = record_stop  # type: ignore[method-assign]
    b_cfg = zenoh.Config.from_json5(
        orjson.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [d.endpoint]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                "transport": {
                    "auth": {"usrpwd": {"user": "operator2", "password": "second-operator-password"}}
                },
            }
        ).decode()
    )
    b = zenoh.open(b_cfg)
    a_stop = zenoh.open(operator_zenoh_config(d.endpoint, d.creds))
    flood = {
        "verb": "set_observer_param",
        "args_i": '{"observer": "gmo_int", "param": "K_I", "value": {v}}',  # 1.00 .. 3.99
        "rate": 1000.0,
        "n": 300,
        "timeout": 8.0,
    }
    out: dict = {}
    with d.stepping():
        proc = _flood_peer(d, flood)
        _wait(lambda: len(applied) >= 10, 60.0)  # A's flood is being applied: its backlog is queued
        t_b = time.monotonic()
        rep_b = send_command(
            b,
            DEVICE,
            "set_observer_param",
            {"observer": "gmo_int", "param": "K_I", "value": 99.0},
            user="operator2",
        )
        latency_b = time.monotonic() - t_b
        rep_stop = send_command(a_stop, DEVICE, "disable_motor")
        out = _result(proc)
    b.close()
    a_stop.close()
    motor_requested = d.rig.daemon.status()["motor_enable_requested"]
    audit = d.close()
    assert rep_b["ok"] is True, rep_b
    assert rep_stop["ok"] is True, rep_stop
    [rec_b] = [a for a in audit if a["identity"]["user"] == "operator2"]
    arrival_b = rec_b["t_unix_s"] - rec_b["latency_s"]  # when Zenoh handed B's command to the gate
    [t_apply_b] = [t for t, v in applied if v == 99.0]
    a_between = [v for t, v in applied if arrival_b < t < t_apply_b]
    a_queued_before_b = [
        a for a in audit if a["identity"]["user"] == "operator" and a["t_unix_s"] - a["latency_s"] < arrival_b
    ]
    a_applied_after_b = [v for t, v in applied if t > t_apply_b and v != 99.0]
    print(
        f"fair queue: B answered in {latency_b * 1000:.0f} ms (send_command round trip), "
        f"{len(a_between)} of A's applied between B's arrival and B's apply, "
        f"{len(a_applied_after_b)} of A's after; A had {len(a_queued_before_b)} commands in before B"
    )
    assert len(a_between) <= window
    assert a_applied_after_b, "A had no backlog: the test did not test the queue"
    assert min(a_applied_after_b) < 99.0 and any(  # some of A's that arrived before B came after it
        v in a_applied_after_b for v in [a["args"]["value"] for a in a_queued_before_b]
    )
    # the stop went out at once (its own lane): applied after at most the A commands in flight
    [rec_stop] = [a for a in audit if a["verb"] == "disable_motor"]
    assert rec_stop["outcome"] == "applied"
    arrival_stop = rec_stop["t_unix_s"] - rec_stop["latency_s"]
    assert len([t for t, _ in applied if arrival_stop < t < stops[0]]) <= window
    assert motor_requested is False
    assert d.result["command_gate"]["received"] == flood["n"] + 2 and out["sent_t"]
