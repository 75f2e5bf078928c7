"""Replay reproduces the observer estimates of a logged service-style session bit-exact: non-default
parameters from the configuration (``DaemonConfig.observers``) and the logged observers' ``describe()``,
and ``set_observer_param`` changes applied at the cycle they took effect (loop/param_log.py)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import orjson
import pytest

from anklebot_hil.app.config import DaemonConfig
from anklebot_hil.app.session import virtual_buses
from anklebot_hil.commands.inbox import CommandInbox
from anklebot_hil.core.record import COL, RecordRing
from anklebot_hil.device.profile import load_profile
from anklebot_hil.evaluation.replay import ReplaySetup, replay_file, replay_records
from anklebot_hil.io.mcap_log import McapLogger, build_session_metadata
from anklebot_hil.io.mcap_recover import read_session_info
from anklebot_hil.loop.daemon import Daemon
from anklebot_hil.observers import ESTIMATE_COLUMNS, ObserverParams
from firmware_sim.firmware import Firmware

PROFILE = load_profile()
RATE = 2000.0
K_I = 11.0  # GMO gain, default 4.0


class Session:
    """Service-style lockstep session: config -> metadata -> daemon (observers from the config) -> MCAP."""

    def __init__(self, tmp: Path, observers: dict, inbox: bool = True) -> None:
        cfg = DaemonConfig(observers=observers)
        self.buses = virtual_buses()
        d_bus, f_bus = self.buses[0], self.buses[1]
        self.fw = Firmware(PROFILE, 1, f_bus, seed=4, rate_hz=RATE)
        self.ring = RecordRing(1 << 15)
        self.inbox = CommandInbox() if inbox else None
        md = build_session_metadata(
            PROFILE, user=1, experiment=1, device_id="replaytest", config=cfg.model_dump(mode="json")
        )
        self.logger = McapLogger(self.ring, tmp, "replaytest", md, inbox=self.inbox, poll_period_s=0.01)
        self.logger.start()
        self.daemon = Daemon(
            PROFILE,
            d_bus,
            rate_hz=RATE,
            experiment=1,
            user=1,
            duration_s=30.0,
            sim_link=self.fw,
            ring=self.ring,
            observer_params=cfg.observers,
            inbox=self.inbox,
        )
        self.k = 0

    def step(self, n: int) -> None:
        for _ in range(n):
            self.fw.tick()
            self.daemon.cycle(self.k / RATE)
            self.k += 1

    def wait_applied(self) -> None:
        """Step until the staged parameter change is swapped in (gains are computed on a helper thread)."""
        deadline = time.monotonic() + 30
        while self.daemon._staged is not None:
            assert time.monotonic() < deadline
            time.sleep(0.001)
            self.step(1)

    def close(self) -> Path:
        path = self.logger.close()
        self.daemon.close()
        for b in self.buses[:4]:
            b.shutdown()
        return path


def _identical(res) -> None:  # noqa: ANN001 - ReplayResult
    assert all(res.identical.values()), res.max_abs_diff()
    assert np.isfinite(res.replayed).all()


@pytest.mark.parametrize("inbox", [True, False], ids=["describe-logged", "config-only"])
def test_service_session_with_non_default_k_i_replays_bit_exact(tmp_path, inbox):
    s = Session(tmp_path, {"gmo_k_i": K_I}, inbox=inbox)
    assert s.daemon.observers[0].params.gmo_k_i == K_I
    s.step(3000)
    path = s.close()
    md = read_session_info(path, topics=set()).metadata
    if inbox:  # the logger wrote the observers' describe() as metadata
        obs = md["observers"]
        assert obs["cycle"] == "0" and f'"gmo_k_i":{K_I}' in obs["observers"]
    else:
        cfg = orjson.loads(md["session"]["configuration"])
        assert "observers" not in md and cfg["observers"]["gmo_k_i"] == K_I
    res = replay_file(path)
    assert res.setup.params[0].gmo_k_i == K_I
    _identical(res)
    # the test can fail: with the default K_I the GMO estimates differ
    default = ReplaySetup(
        res.setup.profile, res.setup.ts, [ObserverParams()] * len(ESTIMATE_COLUMNS), res.setup.omegas
    )
    other = replay_records(res.records, default)
    gmo = ESTIMATE_COLUMNS.index("est_gmo_int_nm")
    assert np.abs(other[:, gmo] - res.recorded[:, gmo]).max() > 1e-3


def test_mid_session_parameter_changes_replay_bit_exact(tmp_path):
    s = Session(tmp_path, {})
    s.step(1500)
    assert s.daemon.set_observer_param("gmo_int", "K_I", K_I)[0]
    s.wait_applied()
    k1 = s.k - 1  # the change took effect in this cycle
    s.step(700)
    assert s.daemon.set_observer_param("kf_act", "q", 0.5)[0]
    s.wait_applied()
    k2 = s.k - 1
    s.step(3000)  # past the ramp-in, where the joint sticks and the SAKF holds its estimate
    assert s.daemon.set_observer_param("sakf_int", "q", 1e-2)[0]  # the built-in fourth observer
    s.wait_applied()
    k3 = s.k - 1
    s.step(2000)
    assert not s.daemon.set_observer_param("sakf_act", "hold_s", 5.0)[0]  # out of its bounds
    path = s.close()
    ops = read_session_info(path, topics={"/operator"}).topics["/operator"]
    applied = [m["args"] for m in ops if m["verb"] == "observer_param_applied"]
    assert [(a["cycle"], a["observer"], a["param"], a["field"], a["value"]) for a in applied] == [
        (k1, "gmo_int", "K_I", "gmo_k_i", K_I),
        (k2, "kf_act", "q", "kf_q", 0.5),
        (k3, "sakf_int", "q", "sakf_q", 1e-2),
    ]
    res = replay_file(path)
    sakf = ESTIMATE_COLUMNS.index("est_sakf_int_nm")
    assert res.setup.changes == [(k1, 0, "gmo_k_i", K_I), (k2, 4, "kf_q", 0.5), (k3, sakf, "sakf_q", 1e-2)]
    _identical(res)
    # without the logged changes (the old replay) the estimates after the change differ
    res.setup.changes = []
    stale = replay_records(res.records, res.setup)
    rec = res.records[:, COL["cycle"]]
    for col, k in (("est_gmo_int_nm", k1), ("est_kf_act_nm", k2), ("est_sakf_int_nm", k3)):
        j = ESTIMATE_COLUMNS.index(col)
        before, after = rec < k, rec >= k
        assert np.array_equal(stale[before, j], res.recorded[before, j])
        assert np.abs(stale[after, j] - res.recorded[after, j]).max() > 1e-6, col
