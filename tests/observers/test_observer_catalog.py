"""The observer catalog is the one place that knows the observers: a fifth one, declared in this
file (its module: an Observer subclass, its parameter model and its catalog entry), shows up in the
record, the MCAP schema, the Zenoh stream the dashboard reads, the study report, ``replay --set`` and
``set_observer_param``, with no edit outside this file. The catalog is passed explicitly; the
default one stays in force for the rest of the process."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import jsonschema
import numpy as np
import orjson
import pytest
import zenoh
from pydantic import BaseModel, ConfigDict, Field

from anklebot_hil.app.dashboard.window import Window
from anklebot_hil.app.session import run_emulated, virtual_buses
from anklebot_hil.app.study import tuning_seeds
from anklebot_hil.commands.parsing import CommandError, parse_command
from anklebot_hil.core.model import NominalModel
from anklebot_hil.core.record import BASE_FIELDS, COL, record_fields
from anklebot_hil.device.profile import load_profile
from anklebot_hil.evaluation import figures, report, stats, synthetic
from anklebot_hil.evaluation.observations import observations_from_records
from anklebot_hil.evaluation.replay import ReplayError, parse_set, replay_file
from anklebot_hil.io.mcap_log import build_session_metadata
from anklebot_hil.io.mcap_recover import read_session_info
from anklebot_hil.io.outputs import Outputs
from anklebot_hil.io.streaming.keys import Keys
from anklebot_hil.io.streaming.schema import build_schemas
from anklebot_hil.io.streaming.session import client_config, free_loopback_port, write_loopback_config
from anklebot_hil.loop.daemon import Daemon
from anklebot_hil.observers import Observer
from anklebot_hil.observers.catalog import DEFAULT, Catalog, ObserverSpec, class_factory, current, in_force
from firmware_sim.firmware import Firmware


# ------------------------------------------------------------------- the fifth observer's module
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


ZERO = ObserverSpec(
    "zero", "Zero", class_factory(Zero), {"offset": "offset_nm"}, ZeroParams, colour="tab:olive"
)
# ----------------------------------------------------------------------- its catalog entry
CATALOG = DEFAULT.with_observers(ZERO)

COLS = ("est_zero_int_nm", "est_zero_act_nm")


@pytest.fixture
def catalog() -> Iterator[Catalog]:
    """The fifth observer's catalog; the default one back in force afterwards."""
    with in_force(DEFAULT):
        yield CATALOG
    assert current() is DEFAULT and "est_zero_int_nm" not in record_fields()


def test_default_catalog_is_the_paper_three_and_the_sakf() -> None:
    paper = ("gmo_int", "kf_int", "kfm_int", "gmo_act", "kf_act", "kfm_act")
    assert current() is DEFAULT and DEFAULT.names() == (*paper, "sakf_int", "sakf_act")
    assert DEFAULT.display_names() == ("KF", "GMO", "KF-M", "SAKF")
    assert DEFAULT.paper_displays() == ("KF", "GMO", "KF-M") == stats.paper_estimators()
    assert DEFAULT.record_fields() == BASE_FIELDS == record_fields()  # the default layout, unchanged
    assert DEFAULT.colours() == {
        "GMO": "tab:green",
        "KF": "tab:red",
        "KF-M": "tab:purple",
        "SAKF": "tab:blue",
    }
    assert DEFAULT.labels()["est_kfm_act_nm"] == "KF-M (act)"
    # the fifth observer's catalog: its columns after the SAKF's, nothing before them moved
    assert CATALOG.record_fields() == (*BASE_FIELDS, *COLS)
    assert CATALOG.param_bounds()["zero"] == {"offset": (-1.0, 1.0)}
    # what the I/O process gets: the same layout, names and bounds, as plain data
    again = Catalog.from_export(CATALOG.export())
    assert again.record_fields() == CATALOG.record_fields() and again.param_bounds() == CATALOG.param_bounds()
    assert tuning_seeds() == {"SAKF": [0, 7]}  # the study's note on the observers tuned on its seeds


def test_a_catalog_refuses_a_duplicate_or_a_wrong_parameter() -> None:
    with pytest.raises(ValueError, match="observer name gmo declared twice"):
        DEFAULT.with_observers(ObserverSpec("gmo", "GMO-2", class_factory(Zero)))
    with pytest.raises(ValueError, match="'gain' maps to 'gain_nm', not a field of ZeroParams"):
        ObserverSpec("zero", "Zero", class_factory(Zero), {"gain": "gain_nm"}, ZeroParams)


def test_a_fifth_observer_is_everywhere(catalog: Catalog, tmp_path: Path) -> None:
    profile = load_profile()
    port = free_loopback_port()
    md = build_session_metadata(profile, user=1, experiment=2, device_id="cat5")
    out = Outputs(
        device_id="cat5",
        log_dir=tmp_path / "log",
        metadata=md,
        zenoh=True,
        zenoh_config=write_loopback_config(tmp_path / "z.json5", port),
        catalog=catalog,
    )
    batches: list[dict] = []
    window = Window()
    cli = None
    try:
        out.io.wait_started()
        cli = zenoh.open(client_config(f"tcp/127.0.0.1:{port}"))
        keys = Keys("cat5")
        for kind, key in (("estimates", keys.estimates), ("state", keys.state)):

            def on(sample: zenoh.Sample, kind: str = kind) -> None:
                msg = orjson.loads(sample.payload.to_bytes())
                if kind == "estimates":
                    batches.append(msg)
                window.feed(kind, msg)

            cli.declare_subscriber(key, on)
        res = run_emulated(profile, experiment=2, duration_s=4.0, seed=3, outputs=out, catalog=catalog)
        # the I/O process knows the observer's bounds too: it rejects out-of-range values itself
        for r in cli.get(keys.cmd("set_observer_param"), payload=orjson.dumps(
            {"observer": "zero_act", "param": "offset", "value": 5.0}), timeout=5.0):  # fmt: skip
            rep = orjson.loads(r.ok.payload.to_bytes())
        assert rep["ok"] is False and "out of bounds [-1, 1]" in rep["error"]
    finally:
        if cli is not None:
            cli.close()
        mcap = Path(out.close()["mcap"])

    # record: two more columns, the estimate of Zero (0) in them, the others still estimating
    rec = res.records
    assert rec.shape[1] == len(BASE_FIELDS) + 2 == len(record_fields())
    for c in COLS:
        assert np.all(rec[:, COL[c]] == 0.0)
    kf = rec[:, COL["est_kf_act_nm"]]
    assert np.isfinite(kf).all() and np.abs(kf).max() > 0.1

    # MCAP /estimates: the channel's own schema has the columns, every message validates
    info = read_session_info(mcap, topics={"/estimates"})
    assert set(COLS) <= set(info.schemas["/estimates"]["properties"])
    v = jsonschema.Draft202012Validator(info.schemas["/estimates"])
    n = 0
    for msg in info.topics["/estimates"]:
        if n < 50:
            v.validate(msg)
        assert msg["est_zero_int_nm"] == 0.0 and msg["est_zero_act_nm"] == 0.0
        n += 1
    assert n == len(rec)

    # the Zenoh estimates stream, valid against the live schema, and the dashboard's view of it
    assert batches, "no estimates batches received"
    est_schema = jsonschema.Draft202012Validator(build_schemas()["estimates_batch.json"])
    for b in batches[:20]:
        est_schema.validate(b)
        assert b["est_zero_act_nm"] == [0.0] * b["count"]
    shown = {e["column"]: e for e in window.hello()["estimators"]}
    assert shown["est_zero_act_nm"]["label"] == "Zero (act)"
    assert shown["est_zero_act_nm"]["reference"] == "true_tau_a_nm"
    assert shown["est_kfm_int_nm"]["label"] == "KF-M (int)"
    assert "est_zero_int_nm" in window.nrmse()

    # summary table: a Zero row per model (experiment 2: one passive segment)
    zero_rows = [r for r in res.summary["estimators"] if r["estimator"] == "Zero"]
    assert {r["model"] for r in zero_rows} == {"interaction", "active"}
    assert all(np.isfinite(r["nrmse"]) for r in zero_rows)

    # the study report: Zero is an observer outside the paper, compared with all groups, in its colour
    obs = observations_from_records(rec, 5e-4, user=1, experiment=2)
    assert {(o["estimator"], o["model"]) for o in obs} >= {("Zero", "interaction"), ("Zero", "active")}
    base = {k: {**v, "Zero": 0.9} for k, v in synthetic.SYNTHETIC_BASE.items()}
    df = synthetic.synthetic_observations(seed=3, base=base)
    assert stats.extra_estimators() == ("SAKF", "Zero") and stats.paper_estimators() == ("KF", "GMO", "KF-M")
    assert figures.est_color("Zero") == "tab:olive"
    text = report.write_report(tmp_path / "rep", df, None, {"drop_initial_s": 2.0}).read_text()
    assert "Zero" in text
    data = json.loads((tmp_path / "rep" / "stats.json").read_text())
    assert "Zero" in json.dumps(data["models"]["interaction"]["stats"]["summary"])

    # replay: every estimate, the new ones included, bit for bit; --set reaches the fifth observer
    rp = replay_file(mcap, catalog=catalog)
    assert rp.replayed.shape[1] == len(catalog.columns()) and all(rp.identical.values()), rp.max_abs_diff()
    rp = replay_file(mcap, sets=["zero_act.offset=0.5"], catalog=catalog)
    j = catalog.names().index("zero_act")
    assert np.all(rp.replayed[:, j] == 0.5) and np.all(rp.replayed[:, j - 1] == 0.0)
    with pytest.raises(ReplayError, match=r"zero_act.offset=2.*out of bounds \[-1, 1\]"):
        parse_set("zero_act.offset=2")


def test_set_observer_param_reaches_the_fifth_observer(catalog: Catalog) -> None:
    profile = load_profile()
    d_bus, f_bus, _, _, _ = virtual_buses()
    fw = Firmware(profile, 1, f_bus, seed=1)
    daemon = Daemon(profile, d_bus, sim_link=fw, duration_s=10.0, catalog=catalog)
    with pytest.raises(CommandError, match="out of bounds"):
        parse_command(
            "set_observer_param", orjson.dumps({"observer": "zero_int", "param": "offset", "value": 2})
        )
    with pytest.raises(CommandError, match="not tunable"):
        parse_command(
            "set_observer_param", orjson.dumps({"observer": "zero_int", "param": "K_I", "value": 2})
        )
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
            if daemon.observers[catalog.names().index("zero_act")].params.offset_nm == 0.25:
                break
        step(2)
        row = daemon.ring.buf[(daemon.ring.head - 1) % daemon.ring.capacity]
        assert row[COL["est_zero_act_nm"]] == 0.25 and row[COL["est_zero_int_nm"]] == 0.0
        assert daemon.status()["staging"]["failures"] == 0
    finally:
        daemon.close()
        d_bus.shutdown()
        f_bus.shutdown()
