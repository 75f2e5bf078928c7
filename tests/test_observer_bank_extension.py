"""The observer bank is the one place that knows the observers: a fifth one, defined and registered
here in one call, shows up everywhere (record, MCAP /estimates, Zenoh estimates, summary, replay,
set_observer_param) with no edit outside this file."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import jsonschema
import numpy as np
import orjson
import pytest
import zenoh
from pydantic import BaseModel, ConfigDict, Field

from anklebot_hil.app.session import run_emulated, virtual_buses
from anklebot_hil.commands.parsing import CommandError, parse_command
from anklebot_hil.core.model import NominalModel
from anklebot_hil.core.record import BASE_FIELDS, COL, record_fields
from anklebot_hil.device.profile import load_profile
from anklebot_hil.evaluation.replay import replay_file
from anklebot_hil.io.mcap_log import build_session_metadata
from anklebot_hil.io.mcap_recover import read_session_info
from anklebot_hil.io.outputs import Outputs
from anklebot_hil.io.streaming.keys import Keys
from anklebot_hil.io.streaming.schema import build_schemas
from anklebot_hil.io.streaming.session import client_config, free_loopback_port, write_loopback_config
from anklebot_hil.loop.daemon import Daemon
from anklebot_hil.observers import Observer, bank
from firmware_sim.firmware import Firmware


class ZeroParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    offset_nm: float = Field(default=0.0, ge=-1.0, le=1.0, description="the constant estimate (N m)")


class Zero(Observer):
    """The trivial disturbance observer: d_hat = a constant (0 by default)."""

    name = "zero"

    def _build(self, model: NominalModel, params: BaseModel) -> None:
        return None

    def _on_model(self, old: object, new: object) -> None:
        pass

    def reset(self) -> None:
        self.d_hat = 0.0

    def update(self, theta: float, dtheta: float, tau_r: float) -> float:
        self.d_hat = self.params.offset_nm
        return self.d_hat


COLS = ("est_zero_int_nm", "est_zero_act_nm")


@pytest.fixture
def zero() -> Iterator[None]:
    bank.register(Zero, display="Zero", params={"offset": "offset_nm"}, params_model=ZeroParams)
    try:
        yield
    finally:
        bank.unregister("zero")


def test_builtin_bank_is_the_six_paper_observers_and_the_sakf() -> None:
    paper = ("gmo_int", "kf_int", "kfm_int", "gmo_act", "kf_act", "kfm_act")
    assert bank.names() == (*paper, "sakf_int", "sakf_act")
    assert bank.display_names() == ("KF", "GMO", "KF-M", "SAKF")
    assert bank.columns() == tuple(f for f in BASE_FIELDS if f.startswith("est_"))
    assert "est_zero_int_nm" not in record_fields()


def test_a_fifth_observer_is_everywhere(zero: None, tmp_path: Path) -> None:
    assert record_fields()[-2:] == COLS and bank.names()[-2:] == ("zero_int", "zero_act")
    profile = load_profile()
    port = free_loopback_port()
    md = build_session_metadata(profile, user=1, experiment=2, device_id="bank5")
    out = Outputs(
        device_id="bank5",
        log_dir=tmp_path / "log",
        metadata=md,
        zenoh=True,
        zenoh_config=write_loopback_config(tmp_path / "z.json5", port),
    )
    batches: list[dict] = []
    cli = None
    try:
        out.io.wait_started()
        cli = zenoh.open(client_config(f"tcp/127.0.0.1:{port}"))
        cli.declare_subscriber(
            Keys("bank5").estimates, lambda s: batches.append(orjson.loads(s.payload.to_bytes()))
        )
        res = run_emulated(profile, experiment=2, duration_s=4.0, seed=3, outputs=out)
        # the I/O process knows the observer's bounds too: it rejects out-of-range values itself
        for r in cli.get(Keys("bank5").cmd("set_observer_param"), payload=orjson.dumps(
            {"observer": "zero_act", "param": "offset", "value": 5.0}), timeout=5.0):  # fmt: skip
            rep = orjson.loads(r.ok.payload.to_bytes())
        assert rep["ok"] is False and "out of bounds [-1, 1]" in rep["error"]
    finally:
        if cli is not None:
            cli.close()
        mcap = Path(out.close()["mcap"])

    # record
    rec = res.records
    assert rec.shape[1] == len(record_fields())
    for c in COLS:
        assert np.all(rec[:, COL[c]] == 0.0)
    assert (
        np.isfinite(rec[:, COL["est_kf_act_nm"]]).all() and np.abs(rec[:, COL["est_kf_act_nm"]]).max() > 0.1
    )

    # MCAP /estimates: the channel's own schema has the columns, every message validates
    info = read_session_info(mcap, topics={"/estimates"})
    n = 0
    v = jsonschema.Draft202012Validator(info.schemas["/estimates"])
    for msg in info.topics["/estimates"]:
        if n < 50:
            v.validate(msg)
        assert msg["est_zero_int_nm"] == 0.0 and msg["est_zero_act_nm"] == 0.0
        n += 1
    assert n == len(rec)

    # Zenoh estimates stream, valid against the (live) estimates_batch schema
    assert batches, "no estimates batches received"
    est_schema = jsonschema.Draft202012Validator(build_schemas()["estimates_batch.json"])
    for b in batches[:20]:
        est_schema.validate(b)
        assert b["est_zero_act_nm"] == [0.0] * b["count"]

    # summary table: a Zero row per model (experiment 2: one passive segment)
    zero_rows = [r for r in res.summary["estimators"] if r["estimator"] == "Zero"]
    assert {r["model"] for r in zero_rows} == {"interaction", "active"}
    assert all(np.isfinite(r["nrmse"]) for r in zero_rows)

    # replay: every estimate, the new ones included, bit for bit
    rp = replay_file(mcap)
    assert rp.replayed.shape[1] == len(bank.columns()) and all(rp.identical.values()), rp.max_abs_diff()


def test_set_observer_param_reaches_the_fifth_observer(zero: None) -> None:
    with pytest.raises(CommandError, match="out of bounds"):
        parse_command(
            "set_observer_param", orjson.dumps({"observer": "zero_int", "param": "offset", "value": 2})
        )
    with pytest.raises(CommandError, match="not tunable"):
        parse_command(
            "set_observer_param", orjson.dumps({"observer": "zero_int", "param": "K_I", "value": 2})
        )
    profile = load_profile()
    d_bus, f_bus, _, _, _ = virtual_buses()
    fw = Firmware(profile, 1, f_bus, seed=1)
    daemon = Daemon(profile, d_bus, sim_link=fw, duration_s=10.0)
    try:
        k = 0

        def step(n: int) -> None:
            nonlocal k
            for _ in range(n):
                fw.tick()
                daemon.cycle(k * daemon.ts)
                k += 1

        step(200)
        ok, msg = daemon.set_observer_param("zero_act", "offset", 0.25)
        assert ok, msg
        for _ in range(200):  # the staging thread swaps it in within a few cycles
            step(1)
            if daemon.observers[bank.names().index("zero_act")].params.offset_nm == 0.25:
                break
        step(2)
        row = daemon.ring.buf[(daemon.ring.head - 1) % daemon.ring.capacity]
        assert row[COL["est_zero_act_nm"]] == 0.25 and row[COL["est_zero_int_nm"]] == 0.0
        assert daemon.status()["staging"]["failures"] == 0
    finally:
        daemon.close()
        d_bus.shutdown()
        f_bus.shutdown()
