"""The emulator process's sim channel over shared memory (device/shm_sim_link.py).

Truth and display cross exactly (the same float64 bits), a reader never keeps a torn copy, a writer
that stopped mid-write is given up on with the last good copy, a lockstep session whose truth and
display go through the block records the same bits as one calling the firmware object, across a real
``spawn`` child too, and the owner's close leaves nothing in /dev/shm.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os

import numpy as np
import pytest

from anklebot_hil.app.session import make_bus_pair, run_lockstep
from anklebot_hil.core.record import COL, RecordRing
from anklebot_hil.device.profile import load_profile
from anklebot_hil.device.shm_sim_link import (
    _DISPLAY_SEQ,
    _TRUTH_SEQ,
    READ_TRIES,
    ShmSimLink,
    ShmSimLinkSpec,
    attach_sim_link,
    create_sim_link,
)
from anklebot_hil.loop.daemon import Daemon
from firmware_sim.firmware import Firmware


@pytest.fixture
def link() -> tuple[ShmSimLink, ShmSimLink]:
    """(the daemon's end, the firmware's end), closed after the test."""
    daemon_end, spec = create_sim_link()
    fw_end = attach_sim_link(spec)
    yield daemon_end, fw_end
    fw_end.close()
    daemon_end.close()


def test_truth_and_display_cross_bit_for_bit(link: tuple[ShmSimLink, ShmSimLink]) -> None:
    d, f = link
    assert all(math.isnan(x) for x in d.truth_sample())  # no tick yet
    assert f.read_display() is None  # the daemon has shown nothing yet
    truth = (0.1 + 0.2, -1.0 / 3.0, 12.345678901234567, -5e-324)
    f.write_truth(*truth)
    assert d.truth_sample() == truth
    d.display(0.17453292519943295, 2)
    assert f.read_display() == (0.17453292519943295, 2, 1)
    assert f.read_display() is None  # nothing new since
    d.display(0.1, 1)
    d.display(-0.2, 3)  # two cycles between two ticks: the newest wins, both are counted
    assert f.read_display() == (-0.2, 3, 2)


def test_a_writer_stopped_mid_write_leaves_the_last_good_copy(link: tuple[ShmSimLink, ShmSimLink]) -> None:
    d, f = link
    f.write_truth(1.0, 2.0, 3.0, 4.0)
    assert d.truth_sample() == (1.0, 2.0, 3.0, 4.0)
    idx = f._idx
    idx[_TRUTH_SEQ] += 1  # odd: the firmware "died" inside write_truth
    f._buf[8:16] = bytes(8)  # and half of the new values are there
    assert d.truth_sample() == (1.0, 2.0, 3.0, 4.0) and d.torn_reads == 1
    d.display(0.5, 1)
    assert f.read_display() == (0.5, 1, 1)
    d._idx[_DISPLAY_SEQ] += 1  # the daemon stopped inside display()
    assert f.read_display() is None and f.torn_reads == 1
    assert READ_TRIES >= 100  # a torn read between two live writers is retried, not given up on


def _child(spec: ShmSimLinkSpec, q: mp.Queue) -> None:
    f = attach_sim_link(spec)
    try:
        f.write_truth(0.25, -0.5, 1.5, math.pi)
        for _ in range(2_000_000):  # until the parent has shown something (bounded: never hangs)
            got = f.read_display()
            if got is not None:
                q.put(got)
                break
        else:
            q.put(None)
    finally:
        f.close()


def test_across_a_spawned_process(link: tuple[ShmSimLink, ShmSimLink]) -> None:
    d, _ = link
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(ShmSimLinkSpec(d.name), q))
    p.start()
    try:
        for _ in range(600):  # the child's imports; a loaded host is slow to spawn
            if not math.isnan(d.truth_sample()[0]):
                break
            p.join(0.1)
        assert d.truth_sample() == (0.25, -0.5, 1.5, math.pi)
        d.display(-0.125, 3)
        assert q.get(timeout=120) == (-0.125, 3, 1)
    finally:
        p.join(30)
        if p.is_alive():
            p.kill()
    assert p.exitcode == 0


def test_the_owner_unlinks_and_a_missing_block_is_named() -> None:
    d, spec = create_sim_link()
    assert os.path.exists(f"/dev/shm/{spec.name}")
    f = attach_sim_link(spec)
    f.close()
    assert os.path.exists(f"/dev/shm/{spec.name}")  # the attaching end only closes its mapping
    d.close()
    d.close()  # twice: nothing happens
    assert not os.path.exists(f"/dev/shm/{spec.name}")
    with pytest.raises(FileNotFoundError, match=spec.name):
        attach_sim_link(spec)


def test_firmware_takes_a_sim_bus_or_a_sim_link_not_both(link: tuple[ShmSimLink, ShmSimLink]) -> None:
    d_bus, f_bus, d_sim, f_sim, _ = make_bus_pair("inproc")
    try:
        with pytest.raises(ValueError, match="sim_bus or sim_link"):
            Firmware(load_profile(), 1, f_bus, sim_bus=f_sim, sim_link=link[1])
    finally:
        for b in (d_bus, f_bus, d_sim, f_sim):
            b.shutdown()


class _ThroughTheBlock:
    """The daemon's SimLink that reads and writes the shared block (as the emulator process's daemon
    end does), here beside an in-process firmware in lockstep."""

    def __init__(self, end: ShmSimLink) -> None:
        self.end = end

    def truth_sample(self) -> tuple[float, float, float, float]:
        return self.end.truth_sample()

    def display(self, theta_ref: float, mode: int) -> None:
        self.end.display(theta_ref, mode)


def _lockstep(seconds: float, via_block: bool) -> np.ndarray:
    prof = load_profile()
    d_bus, f_bus, d_sim, f_sim, _ = make_bus_pair("inproc")
    ring = RecordRing(1 << 14)
    reader = ring.reader()
    ends = create_sim_link() if via_block else None
    fw_end = attach_sim_link(ends[1]) if ends is not None else None
    fw = Firmware(prof, 2, f_bus, seed=3, sim_link=fw_end)
    sim_link = _ThroughTheBlock(ends[0]) if ends is not None else fw
    daemon = Daemon(prof, d_bus, experiment=2, user=2, duration_s=seconds, sim_link=sim_link, ring=ring)
    try:
        run_lockstep(daemon, fw, int(seconds * 2000))
    finally:
        daemon.close()
        for b in (d_bus, f_bus, d_sim, f_sim):
            b.shutdown()
        if ends is not None:
            fw_end.close()
            ends[0].close()
    return reader.read()


def test_a_session_through_the_block_records_the_same_bits_as_one_calling_the_firmware() -> None:
    """Experiment 2 (passive, then resistive and cooperative: the patient follows the displayed
    reference), 3 s: every column but the measured compute time is equal, truth and estimates included."""
    direct, through = _lockstep(3.0, via_block=False), _lockstep(3.0, via_block=True)
    keep = [i for i in range(direct.shape[1]) if i != COL["compute_s"]]
    assert direct.shape == through.shape == (6000, direct.shape[1])
    assert np.array_equal(direct[:, keep], through[:, keep], equal_nan=True)
    truth = through[:, COL["true_theta_rad"]]
    assert np.isfinite(truth).all() and np.abs(truth).max() > 0.05  # the truth is really there
