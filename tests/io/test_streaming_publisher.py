"""Zenoh publisher end to end on loopback: contiguous batches, schemas, queryables, liveliness.

Every session here is loopback-only (tcp/127.0.0.1 on a free port, multicast scouting off).
"""

from __future__ import annotations

import io
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import jsonschema
import numpy as np
import orjson
import pytest
import zenoh

from anklebot_hil.app.monitor import MonitorState, run_monitor
from anklebot_hil.commands.inbox import CommandInbox
from anklebot_hil.core.record import COL, N_FIELDS, RecordRing
from anklebot_hil.io.streaming import Keys, Publisher, client_config, load_config, load_schema
from anklebot_hil.io.streaming.fields import ESTIMATES_BATCH_FIELDS, STATE_BATCH_FIELDS
from anklebot_hil.io.streaming.schema import build_schemas, validator
from anklebot_hil.io.streaming.session import free_loopback_port, write_loopback_config

DT = 5e-4  # 2 kHz


def fill(ring: RecordRing, k: int, flags: int = 0, severity: int = 0, truth: bool = True) -> None:
    row = ring.slot()
    row[:] = np.sin(np.arange(N_FIELDS) + k * 0.01)
    row[COL["cycle"]] = k
    row[COL["t_s"]] = k * DT
    for f, v in (("experiment", 1), ("user", 2), ("mode", 0), ("motor_enabled", 1)):
        row[COL[f]] = v
    for f in ("seq_enc", "seq_cur", "seq_lc", "seq_cmd"):
        row[COL[f]] = k % 256
    row[COL["flags"]] = flags
    row[COL["severity"]] = severity
    if not truth:
        row[COL["true_theta_rad"] : COL["true_tau_a_nm"] + 1] = np.nan
    ring.commit()


def produce(ring: RecordRing, start: int, n: int, realtime: float = 1.0, flags_at=lambda k: 0) -> None:
    """n cycles at 2 kHz simulated; paced at ``realtime`` x wall clock (in 5 ms steps)."""
    t0 = time.monotonic()
    for i in range(n):
        k = start + i
        f = flags_at(k)
        fill(ring, k, flags=f, severity=2 if f else 0)
        if i % 10 == 9:
            delay = t0 + (i + 1) * DT / realtime - time.monotonic()
            if delay > 0:
                time.sleep(delay)


class Rx:
    """A subscriber session (client mode, connects to the publisher's loopback port)."""

    def __init__(self, port: int, device_id: str) -> None:
        self.connect = f"tcp/127.0.0.1:{port}"
        self.session = zenoh.open(client_config(self.connect))
        self.keys = Keys(device_id)
        self.msgs: dict[str, list[dict]] = {"state": [], "estimates": [], "safety": []}
        self._lock = threading.Lock()
        self.subs = [
            self.session.declare_subscriber(getattr(self.keys, k), self._cb(k))
            for k in ("state", "estimates", "safety")
        ]

    def _cb(self, kind: str):
        def cb(sample: zenoh.Sample) -> None:
            with self._lock:
                self.msgs[kind].append(orjson.loads(sample.payload.to_bytes()))

        return cb

    def get(self, key: str, payload: bytes | None = None) -> dict:
        replies = list(self.session.get(key, payload=payload, timeout=3.0))
        assert len(replies) == 1, replies
        assert replies[0].ok is not None, replies[0].err.payload.to_string()
        return orjson.loads(replies[0].ok.payload.to_bytes())

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


@pytest.fixture
def rig(tmp_path: Path) -> Iterator[tuple[RecordRing, Publisher, Rx, CommandInbox]]:
    port = free_loopback_port()
    ring = RecordRing(1 << 14)
    inbox = CommandInbox(timeout_s=2.0)
    status = {
        "mode": "passive",
        "experiment": 1,
        "user": 2,
        "profile": "anklebot",
        "uptime_s": 1.5,
        "loop": {"period_s": DT, "lateness_max_s": 1e-4},
        "bus_load": 0.31,
        "counters": {"overruns": 0},
        "safety": {"latched": False},
    }
    pub = Publisher(
        ring,
        "bench1",
        # the Publisher's own command path, without the default config's access control (tested with
        # credentials in tests/io/test_security_zenoh.py)
        config=write_loopback_config(tmp_path / "zenoh.json5", port),
        status=lambda: dict(status),
        inbox=inbox,
        flag_names={1: "soft_limit", 2: "stale_sensor"},
    ).start()
    rx = Rx(port, "bench1")
    deadline = time.monotonic() + 5
    while not all(p.matching_status for p in pub._pubs.values()):
        assert time.monotonic() < deadline, "subscriber never matched"
        time.sleep(0.01)
    yield ring, pub, rx, inbox
    rx.close()
    pub.close()


def wait_rows(rx: Rx, kind: str, n: int, timeout: float = 5.0) -> None:
    """Until ``n`` rows arrived, or the batch holding the ``n``-th cycle did (see ``leading_ok``)."""
    deadline = time.monotonic() + timeout

    def done() -> bool:
        msgs = rx.msgs[kind]
        return sum(m["count"] for m in msgs) >= n or (
            bool(msgs) and msgs[-1]["seq_first"] + msgs[-1]["count"] >= n
        )

    while not done() and time.monotonic() < deadline:
        time.sleep(0.01)


def assert_contiguous(msgs: list[dict], first: int, n: int, leading_ok: int = 0) -> int:
    """Batches numbered and cycles contiguous up to ``first + n``; returns the rows missed at the start.

    ``leading_ok``: that many first batches may be missing (published while a fresh subscriber's
    route was still settling: seen once on a loaded host, although the publisher already reported the
    subscriber matched); every batch after the first one received must be there."""
    assert msgs, "no batches"
    b0 = msgs[0]["batch_seq"]
    assert b0 <= leading_ok, f"the first {b0} batches never arrived"
    assert [m["batch_seq"] for m in msgs] == list(range(b0, b0 + len(msgs)))
    missed = msgs[0]["seq_first"] - first
    assert missed == 0 if b0 == 0 else 0 < missed <= 50 * b0
    for a, b in zip(msgs, msgs[1:], strict=False):
        assert b["seq_first"] == a["seq_first"] + a["count"]
    assert msgs[-1]["seq_first"] + msgs[-1]["count"] == first + n
    return missed


def test_batches_are_contiguous_and_schema_valid_at_2khz(rig) -> None:
    ring, pub, rx, _ = rig
    n = 4000  # 2 s of cycles at 2 kHz, paced at real time
    produce(ring, 0, n, realtime=1.0, flags_at=lambda k: 1 if 1000 <= k < 1500 else (3 if k == 2500 else 0))
    wait_rows(rx, "state", n)
    wait_rows(rx, "estimates", n)
    missed: dict[str, int] = {}
    for kind, schema_name, fields in (
        ("state", "state_batch.json", STATE_BATCH_FIELDS),
        ("estimates", "estimates_batch.json", ESTIMATES_BATCH_FIELDS),
    ):
        msgs = rx.msgs[kind]
        missed[kind] = assert_contiguous(msgs, 0, n, leading_ok=1)
        v = validator(schema_name)
        for i, m in enumerate(msgs):
            if i % 10 == 0 or i == len(msgs) - 1:
                v.validate(m)
            assert all(len(m[f]) == m["count"] for f in fields)
        sizes = [m["count"] for m in msgs]
        assert np.median(sizes) <= 40  # ~10 ms batches at 2 kHz = ~20 rows
    # values survive the trip: theta_rad of cycle k
    state = rx.msgs["state"]
    theta = np.concatenate([m["theta_rad"] for m in state])
    k = np.arange(missed["state"], n)
    np.testing.assert_allclose(theta, np.sin(COL["theta_rad"] + k * 0.01))
    assert state[0]["mode"][0] == 0 and isinstance(state[0]["seq_enc"][0], int)
    # safety: every change, plus periodic messages
    time.sleep(0.25)
    safety = rx.msgs["safety"]
    for m in safety:
        validator("safety.json").validate(m)
    changes = [(m["cycle"], m["active"]) for m in safety if m["reason"] == "change"]
    s0 = safety[0]["seq"]  # 1 if the very first message was lost the same way (assert_contiguous)
    assert s0 <= 1
    both = ["soft_limit", "stale_sensor"]
    expected = [(0, []), (1000, ["soft_limit"]), (1500, []), (2500, both), (2501, [])]
    assert changes == expected[s0:]
    assert sum(m["reason"] == "periodic" for m in safety) >= 12  # >= ~10 Hz over ~2.2 s
    assert [m["seq"] for m in safety] == list(range(s0, s0 + len(safety)))
    assert safety[-1]["latched"] is False and safety[1]["severity_name"] in ("ok", "limit")
    assert pub.stats()["dropped"] == 0 and pub.stats()["put_errors"] == 0


def test_faster_than_realtime_lockstep_is_still_contiguous(rig) -> None:
    ring, pub, rx, _ = rig
    n = 20_000  # 10 s simulated, as fast as the producer goes
    produce(ring, 0, n, realtime=10.0)
    wait_rows(rx, "state", n, timeout=10)
    assert_contiguous(rx.msgs["state"], 0, n, leading_ok=1)  # see assert_contiguous
    assert max(m["count"] for m in rx.msgs["state"]) <= pub.max_batch_rows


def test_ring_overrun_is_counted_and_visible(rig) -> None:
    ring, pub, rx, _ = rig
    pub._stop.set()  # stop the publisher thread; we drive drain() by hand
    pub._thread.join(2)
    # until a batch reached the subscriber: the first ones may be lost while its route settles (seen
    # on a loaded host; see assert_contiguous), which would hide the gap this test is about
    k = 0
    deadline = time.monotonic() + 5
    while not rx.msgs["state"]:
        assert time.monotonic() < deadline, "no batch reached the subscriber"
        produce(ring, k, 100, realtime=1000)
        k += 100
        pub.drain()
        time.sleep(0.05)
    wait_rows(rx, "state", k)  # the last warm-up batch arrived
    before = len(rx.msgs["state"])
    assert rx.msgs["state"][-1]["seq_first"] + rx.msgs["state"][-1]["count"] == k
    produce(ring, k, ring.capacity + 500, realtime=1000)  # overrun the publisher's reader
    pub.drain()
    wait_rows(rx, "state", k + ring.capacity + 500, timeout=5)
    msgs = rx.msgs["state"][before - 1 :]  # from the last warm-up batch on
    assert pub.reader.dropped == 501
    assert msgs[-1]["dropped_total"] == 501
    assert [m["batch_seq"] for m in msgs] == list(
        range(msgs[0]["batch_seq"], msgs[0]["batch_seq"] + len(msgs))
    )
    gap = [b["seq_first"] - (a["seq_first"] + a["count"]) for a, b in zip(msgs, msgs[1:], strict=False)]
    assert gap[0] == 501 and sum(gap) == 501  # the subscriber sees exactly the rows the publisher lost
    assert msgs[-1]["seq_first"] + msgs[-1]["count"] == k + ring.capacity + 500
    st = rx.get(Keys("bench1").status)
    assert st["streaming"]["dropped"] == 501


def test_discontinuous_cycles_split_batches(rig) -> None:
    ring, pub, rx, _ = rig
    pub._stop.set()  # one drain by hand, of all 20 rows (the thread's drains split them by timing)
    pub._thread.join(2)
    for k in list(range(0, 10)) + list(range(15, 25)):  # the loop skipped cycles 10..14
        fill(ring, k)
    assert pub.drain() == 20
    wait_rows(rx, "state", 20)
    assert [(m["seq_first"], m["count"]) for m in rx.msgs["state"]] == [(0, 10), (15, 10)]
    msgs = rx.msgs["state"]
    for m in msgs:
        assert m["t_s"] == pytest.approx([(m["seq_first"] + i) * DT for i in range(m["count"])])
    assert any(m["seq_first"] == 15 for m in msgs)


def test_status_queryable(rig) -> None:
    ring, pub, rx, _ = rig
    produce(ring, 0, 100, realtime=100)
    wait_rows(rx, "state", 100)
    st = rx.get(Keys("bench1").status)
    validator("status.json").validate(st)
    assert st["device_id"] == "bench1" and st["mode"] == "passive" and st["bus_load"] == 0.31
    assert st["streaming"]["rows"] == 100 and st["streaming"]["commands"]["accepted"] == 0


def test_commands_over_zenoh(rig) -> None:
    from helpers.commands_rig import FakeControl, LoopThread

    ring, pub, rx, inbox = rig
    ctl = FakeControl()
    keys = Keys("bench1")
    reply_schema = validator("command_reply.json")
    with LoopThread(inbox, ctl):
        ok = rx.get(keys.cmd("set_mode"), orjson.dumps({"mode": "resistive"}))
        bad_bounds = rx.get(
            keys.cmd("set_observer_param"), b'{"observer":"gmo_int","param":"K_I","value":500}'
        )
        bad_type = rx.get(keys.cmd("start_experiment"), b'{"experiment":"two"}')
        bad_json = rx.get(keys.cmd("set_mode"), b"{mode: passive")
        unknown = rx.get(keys.cmd("self_destruct"), b"{}")
        no_payload = rx.get(keys.cmd("disable_motor"))
    for r in (ok, bad_bounds, bad_type, bad_json, unknown, no_payload):
        reply_schema.validate(r)
    assert ok["ok"] and ok["result"]["args"] == {"mode": "resistive"}
    assert no_payload["ok"]
    assert not bad_bounds["ok"] and "out of bounds" in bad_bounds["error"]
    assert not bad_type["ok"] and "experiment" in bad_type["error"]
    assert not bad_json["ok"] and "bad JSON" in bad_json["error"]
    assert not unknown["ok"] and "unknown verb" in unknown["error"]
    assert [c[0] for c in ctl.calls] == ["set_mode", "disable_motor"]  # rejected ones never reached the loop


def test_liveliness_token(rig) -> None:
    _, pub, rx, _ = rig
    keys = Keys("bench1")
    replies = list(rx.session.liveliness().get(keys.alive, timeout=2.0))
    assert [str(r.ok.key_expr) for r in replies] == [keys.alive]
    events: list[zenoh.SampleKind] = []
    sub = rx.session.liveliness().declare_subscriber(
        keys.alive, lambda s: events.append(s.kind), history=True
    )
    time.sleep(0.2)
    pub.close()
    deadline = time.monotonic() + 3
    while zenoh.SampleKind.DELETE not in events and time.monotonic() < deadline:
        time.sleep(0.02)
    sub.undeclare()
    assert events[0] == zenoh.SampleKind.PUT and zenoh.SampleKind.DELETE in events


def test_monitor_plain_mode_against_live_publisher(rig) -> None:
    ring, pub, rx, _ = rig
    out = io.StringIO()
    producer = threading.Thread(target=produce, args=(ring, 0, 7000), kwargs={"realtime": 1.0})
    producer.start()
    summary = run_monitor(rx.connect, "bench1", duration_s=3.1, plain=True, out=out)
    producer.join()
    lines = out.getvalue().strip().splitlines()
    assert len(lines) >= 2 and all(line.startswith("[bench1]") for line in lines)
    assert summary["alive"] is True
    assert summary["lost_cycles"] == {"state": 0, "estimates": 0}
    assert summary["lost_batches"] == {"state": 0, "estimates": 0}
    assert summary["rows"]["state"] > 2000
    assert 50 < summary["rates"]["state"][0] < 200  # ~100 msg/s
    est = summary["estimates"]
    assert all(np.isfinite(v) and np.isfinite(rms) for v, rms in est.values())


def test_monitor_state_counts_gaps() -> None:
    st = MonitorState("x")
    for first, bseq in ((0, 0), (20, 1), (60, 3)):  # cycles 40..59 and batch 2 lost
        msg = {
            "device_id": "x",
            "batch_seq": bseq,
            "seq_first": first,
            "count": 20,
            "dropped_total": 0,
            "theta_rad": [0.1] * 20,
        }
        st.ingest("state", orjson.dumps(msg))
    st.ingest("state", b"not json")
    s = st.summary()
    assert s["lost_cycles"]["state"] == 20 and s["lost_batches"]["state"] == 1 and s["bad_messages"] == 1
    assert st.render() is not None


def test_checked_in_schemas_are_current() -> None:
    for name, schema in build_schemas().items():
        assert load_schema(name) == schema, f"{name} is stale: run python -m anklebot_hil.io.streaming.schema"
        jsonschema.Draft202012Validator.check_schema(schema)


def test_default_config_is_loopback_without_multicast() -> None:
    cfg = load_config()
    assert orjson.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert orjson.loads(cfg.get_json("scouting/multicast/enabled")) is False
    lab = load_config(__import__("pathlib").Path(__file__).parents[2] / "deploy" / "zenoh-lab.json5")
    assert orjson.loads(lab.get_json("scouting/multicast/enabled")) is False


def test_publisher_survives_torn_rows(rig) -> None:
    ring, pub, rx, _ = rig

    def received() -> int:
        return sum(m["count"] for m in rx.msgs["state"])

    # warm up first: on a loaded host a fresh subscriber's route may still lose the first batch (see
    # assert_contiguous), which would look like the torn row stopping the publisher
    k = 0
    deadline = time.monotonic() + 10
    while not rx.msgs["state"]:
        assert time.monotonic() < deadline, "no batch ever arrived"
        fill(ring, k)
        k += 1
        time.sleep(0.02)
    n0 = received()
    time.sleep(0.3)
    while received() != n0:  # the warm-up's batches still in flight
        n0 = received()
        time.sleep(0.3)
    row = ring.slot()
    row[:] = np.nan
    ring.commit()
    fill(ring, k + 1)
    deadline = time.monotonic() + 10
    while received() < n0 + 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert received() == n0 + 2 and pub.put_errors == 0
    assert rx.msgs["state"][-1]["seq_first"] == k + 1  # the row after the torn one, in its own batch
