"""The hot path's cheaper pieces (issue #11) give the same frames, estimates, lags and logs."""

from __future__ import annotations

import gc
import math
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from anklebot_hil.app.session import run_emulated
from anklebot_hil.core.experiments import get_experiment
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.record import COL
from anklebot_hil.device import protocol
from anklebot_hil.device.inproc_bus import inproc_pair
from anklebot_hil.device.profile import load_profile
from anklebot_hil.evaluation.metrics import xcorr_lag, xcorr_lags
from anklebot_hil.evaluation.summary import estimator_table, figures_from_records
from anklebot_hil.io.mcap_recover import read_session_info
from anklebot_hil.io.outputs import Outputs
from anklebot_hil.observers import default_observers

PROFILE = load_profile()


@pytest.mark.parametrize("data", [b"", b"\x01", b"\x00\x01\x02\x03\x04\x05\x06\x07", bytearray(b"\xff\x7f")])
def test_to_message_is_the_message_pythoncan_builds(data: bytes) -> None:
    assert protocol.to_message is protocol._set_message  # this python-can: the direct path is in use
    fast = protocol.to_message(0x123, data, 2.5)
    ref = can.Message(timestamp=2.5, arbitration_id=0x123, data=data, is_extended_id=False)
    for slot in protocol.message_slots():
        assert getattr(fast, slot) == getattr(ref, slot), slot
    assert type(fast.data) is bytearray and fast.dlc == len(data)
    if isinstance(data, bytearray):
        assert fast.data is data  # as can.Message: a bytearray is kept, not copied


def test_to_message_falls_back_to_the_constructor_on_another_message_layout() -> None:
    assert protocol.message_slots() == protocol._MESSAGE_SLOTS
    m = protocol._construct_message(0x10, b"\x01\x02")
    assert m.arbitration_id == 0x10 and bytes(m.data) == b"\x01\x02" and not m.is_extended_id


def test_inproc_recv_of_an_empty_queue_returns_none_and_a_closed_bus_still_raises() -> None:
    a, b = inproc_pair()
    assert b.recv(0.0) is None
    a.send(protocol.to_message(0x20, b"\x05"))
    assert bytes(b.recv(0.0).data) == b"\x05"
    b.shutdown()
    with pytest.raises(can.CanOperationError):
        b.recv(0.0)
    a.shutdown()


def _signals(n: int = 6000, seed: int = 2) -> tuple[np.ndarray, list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 5e-4
    ref = np.sin(2 * np.pi * 0.7 * t) + 0.1 * rng.standard_normal(n)
    ests = [np.roll(ref, k) + 0.2 * rng.standard_normal(n) for k in (0, 30, 90, 200)]
    ests[2][1000:1040] = np.nan  # a gap: another pattern of finite samples
    ests[3][:] = 1.0  # flat: NaN
    return ref, ests


def test_xcorr_lags_equals_xcorr_lag_of_each_estimate() -> None:
    ref, ests = _signals()
    many = xcorr_lags(ref, ests, 5e-4)
    one = [xcorr_lag(ref, e, 5e-4) for e in ests]
    assert many[:3] == one[:3]  # the same floats, not approximately
    assert math.isnan(many[3]) and math.isnan(one[3])
    assert many[1] == pytest.approx(30 * 5e-4) and many[2] == pytest.approx(90 * 5e-4)
    gappy = ref.copy()
    gappy[:2000] = np.nan  # a reference with non-finite samples too
    assert xcorr_lags(gappy, ests[:3], 5e-4) == [xcorr_lag(gappy, e, 5e-4) for e in ests[:3]]
    with pytest.raises(ValueError):
        xcorr_lags(ref, [ref[:-1]], 5e-4)


def _bank():  # noqa: ANN202
    exp = get_experiment(1)
    return default_observers(PROFILE, 1, Mode.PASSIVE, exp.make_trajectory().omegas, 5e-4)


def test_bank_step_with_shared_gravity_and_friction_equals_each_observers_own_update() -> None:
    """The bank computes G and tau_f once per nominal model; every estimate is the float that the
    observer's own update() gives, through model switches and non-finite inputs."""
    shared, alone = _bank(), _bank()
    assert sum(o.shares_known_torque for o in shared) == 6  # GMO, KF, KF-M on both models
    rng = np.random.default_rng(7)
    for k in range(3000):
        if k in (1000, 2000):
            mode = Mode.RESISTIVE if k == 1000 else Mode.COOPERATIVE
            shared.set_mode(mode)
            alone.set_mode(mode)
        theta = 0.3 * math.sin(k * 0.004) + 0.001 * rng.standard_normal()
        dtheta = 1.2 * math.cos(k * 0.004) if k % 97 else 0.0  # now and then inside the stick band
        tau_r = 2.0 * math.sin(k * 0.003) + 0.05 * rng.standard_normal()
        if k % 500 == 499:
            tau_r = float("nan")
        ref, dref = 0.3 * math.sin(k * 0.004), 1.2 * math.cos(k * 0.004)
        got = shared.step(theta, dtheta, tau_r, ref, dref)
        for o in alone.referenced:
            o.reference(ref, dref)
        want = [o.update(theta, dtheta, tau_r) for o in alone]
        assert got == want, k


def test_an_instance_with_its_own_update_is_stepped_through_it() -> None:
    bank = _bank()
    kf = bank[1]
    assert kf.shares_known_torque
    kf.update = lambda theta, dtheta, tau_r: 42.0  # a wrapper or a fault injection on one instance
    assert bank.step(0.1, 0.2, 0.3)[1] == 42.0


def test_a_bound_update_of_another_instance_is_not_taken_for_its_own() -> None:
    bank = _bank()
    kf, kf_act = bank[1], bank[4]
    assert type(kf) is type(kf_act)
    kf.update = kf_act.update  # as a wrapper: the bank calls it, not kf's own update_known
    for k in range(3):
        got = bank.step(0.1 + 0.01 * k, 0.2, 0.3)
    assert kf.d_hat == 0.0  # kf's own update never ran
    assert got[1] != 0.0 and kf_act.d_hat != 0.0  # kf_act's ran through kf's slot (and its own)


@pytest.mark.skipif(sys.version_info[:2] != (3, 11), reason="CPython 3.11's inline attribute values")
def test_stepping_leaves_the_observers_attributes_inline() -> None:
    # Reading an instance's __dict__ makes CPython 3.11 move its attributes into a dict for good, and
    # every attribute access in its update() slower (22k more instructions per step of this set):
    # the bank tells a replaced update() without reading it. gc.get_referents shows the dict once made.
    def inline(obs: object) -> bool:
        return not any(isinstance(r, dict) and "d_hat" in r for r in gc.get_referents(obs))

    bank = _bank()
    before = [inline(o) for o in bank]
    assert sum(before) == 6  # the paper's six; the SAKF has more attributes than 3.11 keeps inline
    for k in range(5):
        bank.step(0.1 + k * 1e-3, 0.2, 0.3, 0.05, 0.1)
    assert [inline(o) for o in bank] == before
    bank[0].__dict__  # noqa: B018  # the check itself can fail
    assert not inline(bank[0])


def test_update_known_is_refused_by_an_observer_that_does_not_share() -> None:
    sakf = next(o for o in _bank() if not o.shares_known_torque)
    with pytest.raises(NotImplementedError):
        sakf.update_known(0.0, 0.0, 0.0, 0.0, 0.0)


def test_a_kept_session_takes_its_figures_from_its_records() -> None:
    res = run_emulated(PROFILE, experiment=2, user=2, duration_s=8.0, seed=5)
    fig = res.extras["figures"]
    ref = figures_from_records(res.records, 5e-4)
    assert fig.estimators == ref.estimators == estimator_table(res.records, 5e-4)
    assert fig.tracking_rms_rad == ref.tracking_rms_rad and fig.cycles == len(res.records) == 16000
    assert res.summary["tracking_rms_rad"] == ref.tracking_rms_rad


def test_firmware_truth_sample_is_the_truth() -> None:
    res = run_emulated(PROFILE, experiment=1, user=1, duration_s=1.0, seed=1)
    fw = res.extras["firmware"]
    tr = fw.truth
    assert fw.truth_sample() == (tr.theta, tr.dtheta, tr.tau_int, tr.tau_a)
    last = res.records[-1]
    assert last[COL["true_theta_rad"]] == tr.theta and last[COL["true_tau_a_nm"]] == tr.tau_a


class _StubDaemon:
    log_health = None

    def status(self) -> dict:
        return {"stub": True}


def test_a_deferred_attach_logs_the_rows_written_before_the_io_process_was_up(tmp_path: Path) -> None:
    out = Outputs(
        device_id="defer",
        log_dir=tmp_path,
        metadata={"friction_feedforward": "true", "gravity_feedforward": "true"},
    )
    daemon = _StubDaemon()
    out.attach(daemon, wait=False)  # returns at once: the spawned child is still importing
    assert daemon.log_health is None and out.io is not None and not out.io.started()
    for k in range(500):  # rows written before the child can read them
        row = out.ring.slot()
        row[:] = np.nan
        row[COL["cycle"]] = k
        row[COL["t_s"]] = k * 5e-4
        out.ring.commit()
    res = out.close()  # completes the attach, then finishes the log
    assert "error" not in res and daemon.log_health is not None
    cycles = [m["cycle"] for m in read_session_info(res["mcap"]).topics["/state"]]
    assert cycles == list(range(500))
