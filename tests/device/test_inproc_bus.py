"""The zero-copy in-process bus: python-can semantics the loop relies on, and sessions unchanged by it."""

from __future__ import annotations

import can
import numpy as np
import pytest

from anklebot_hil.app.session import make_bus_pair, run_lockstep
from anklebot_hil.core.record import RecordRing
from anklebot_hil.device.inproc_bus import inproc_pair
from anklebot_hil.device.profile import load_profile
from anklebot_hil.device.protocol import Protocol
from anklebot_hil.loop.daemon import Daemon
from firmware_sim.faults import FaultPlan
from firmware_sim.firmware import Firmware


def test_frames_cross_in_order_both_ways_without_copy():
    a, b = inproc_pair("t")
    try:
        sent = [
            can.Message(arbitration_id=0x110 + i, data=bytes([i, 2, 3]), is_extended_id=False)
            for i in range(3)
        ]
        for m in sent:
            a.send(m)
        got = [b.recv(0.0) for _ in range(3)]
        assert got == sent and all(g is s for g, s in zip(got, sent, strict=True))  # the same objects
        assert b.recv(0.0) is None and a.recv(0.0) is None  # nothing echoed to the sender
        b.send(sent[0])
        assert a.recv(0.0) is sent[0]
    finally:
        a.shutdown()
        b.shutdown()


def test_filters_timeout_full_queue_and_closed_bus():
    a, b = inproc_pair("t", rx_capacity=2)
    b.set_filters([{"can_id": 0x100, "can_mask": 0x7FF}])
    a.send(can.Message(arbitration_id=0x110, data=b"\x00", is_extended_id=False))
    a.send(can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=False))
    assert b.recv(0.0).arbitration_id == 0x100  # 0x110 filtered out
    assert b.recv(0.01) is None  # waits ~10 ms, then gives up
    a.send(can.Message(arbitration_id=0x100, is_extended_id=False))
    a.send(can.Message(arbitration_id=0x100, is_extended_id=False))
    with pytest.raises(can.CanOperationError, match="full"):  # a peer that stopped reading
        a.send(can.Message(arbitration_id=0x100, is_extended_id=False))
    a.shutdown()
    with pytest.raises(can.CanOperationError):
        a.send(can.Message(arbitration_id=0x100, is_extended_id=False))
    b.shutdown()


def _session(kind: str, compiled: bool, seconds: float = 1.5, faults: list[str] | None = None) -> np.ndarray:
    prof = load_profile()
    proto = Protocol(compiled=compiled)
    d_bus, f_bus, d_sim, f_sim, _ = make_bus_pair(kind)
    ring = RecordRing(1 << 13)
    reader = ring.reader()
    fw = Firmware(prof, 1, f_bus, seed=7, protocol=proto, faults=FaultPlan.parse(faults or []))
    daemon = Daemon(prof, d_bus, duration_s=seconds, sim_link=fw, ring=ring, protocol=proto)
    try:
        run_lockstep(daemon, fw, int(seconds * 2000))
    finally:
        daemon.close()
        for bus in (d_bus, f_bus, d_sim, f_sim):
            bus.shutdown()
    return reader.read()


@pytest.mark.parametrize(
    "faults",
    [
        [],
        [
            "drop:encoder@0.3+0.2",
            "duplicate:current@0.6+0.2",
            "delay:load_cell@0.9+0.2,ms=3",
            "range:current@1.2+0.01",
        ],
    ],
)
def test_inproc_and_compiled_codecs_give_bit_identical_records(faults):
    """Same seed, same faults: the old path (virtual bus + cantools) and the new one record the same bits
    (every estimate, the command, the flags) except the measured compute time."""
    from anklebot_hil.core.record import COL

    old = _session("virtual", compiled=False, faults=faults)
    new = _session("inproc", compiled=True, faults=faults)
    keep = [i for i in range(old.shape[1]) if i not in (COL["compute_s"],)]
    assert old.shape == new.shape and old.shape[0] == 3000
    assert np.array_equal(old[:, keep], new[:, keep], equal_nan=True)
    assert np.isfinite(new[:, COL["est_kfm_int_nm"]]).all() and np.abs(new[:, COL["theta_rad"]]).max() > 0.05


def test_the_packed_record_row_holds_every_column_where_record_fields_says():
    from anklebot_hil.core.record import COL, RECORD_FIELDS
    from anklebot_hil.loop.record_row import record_row
    from anklebot_hil.observers import bank

    rec = _session("inproc", compiled=True, seconds=0.5)
    n = len(rec)
    assert rec.shape[1] == len(RECORD_FIELDS) == record_row(len(RECORD_FIELDS)).size // 8
    assert np.array_equal(rec[:, COL["cycle"]], np.arange(n))
    assert np.allclose(np.diff(rec[:, COL["t_s"]]), 1 / 2000.0)
    assert set(rec[:, COL["experiment"]]) == {1.0} and set(rec[:, COL["user"]]) == {1.0}
    assert np.all(rec[:, COL["compute_s"]] > 0) and np.all(rec[:, COL["lateness_s"]] == 0)
    assert np.all((rec[:, COL["seq_enc"]] >= 0) & (rec[:, COL["seq_enc"]] <= 255))
    for c in bank.columns():  # the paper's six in the middle, the SAKF's after compute_s: all filled
        assert np.isfinite(rec[:, COL[c]]).all() and np.ptp(rec[:, COL[c]]) > 0, c


def test_record_row_refuses_a_layout_it_does_not_pack():
    from anklebot_hil.core.record import RECORD_FIELDS
    from anklebot_hil.loop.record_row import record_row
    from anklebot_hil.observers.catalog import DEFAULT, Catalog

    gmo, kf, *rest = DEFAULT.specs
    with pytest.raises(RuntimeError, match="layout"):  # GMO and KF swapped: not the layout in force
        record_row(len(RECORD_FIELDS), Catalog((kf, gmo, *rest)))
