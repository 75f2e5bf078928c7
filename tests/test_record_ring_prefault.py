"""A new record ring has every page mapped: the realtime loop's writes into it never page-fault.

np.zeros leaves a large array's pages unmapped until first written; the loop's first write into each
2 MiB (a transparent huge page) then stalled it ~3 ms, a few late cycles each (docs/hot-path.md,
"Round 12"). Counted with the thread's minor page faults (getrusage), not with a clock.
"""

from __future__ import annotations

import mmap
import resource

import numpy as np

from anklebot_hil.core.record import RecordRing, n_fields
from anklebot_hil.io.shm import SharedCanLog, SharedRecordRing


def _minflt() -> int:
    return resource.getrusage(resource.RUSAGE_THREAD).ru_minflt


def _faults_writing_rows(buf: np.ndarray) -> int:
    """This thread's minor page faults while writing one row in every 64 (18 KB apart: every page)."""
    row = np.arange(buf.shape[1], dtype=np.float64)
    before = _minflt()
    for k in range(0, len(buf), 64):
        buf[k] = row
    return _minflt() - before


def test_writing_every_row_of_a_new_ring_takes_no_page_fault() -> None:
    ring = RecordRing(1 << 16)  # the session's default capacity: 18.9 MB
    assert not ring.buf.any()  # still a zeroed ring
    assert _faults_writing_rows(ring.buf) <= 2


def test_the_shared_ring_and_frame_log_of_a_logged_session_are_mapped_by_their_owner() -> None:
    """The loop's process creates both (io.io_process): its record rows and frames never fault."""
    ring = SharedRecordRing(1 << 14)
    log = SharedCanLog(1 << 14)  # 24-byte slots: 96 pages
    try:
        assert _faults_writing_rows(ring.buf) <= 2
        data = bytes(range(8))
        before = _minflt()
        for k in range(log.capacity - 1):  # a full ring: the slot before the tail stays free
            log.log_rx(k * 5e-4, 0x110, data)
        assert _minflt() - before <= 2
        frames = log.drain()
        assert len(frames) == log.capacity - 1
        assert frames[-1] == ("rx", (log.capacity - 2) * 5e-4, 0x110, data)
    finally:
        ring.close()
        log.close()


def test_the_fault_count_sees_unmapped_pages() -> None:
    """The measurement itself: the same writes into a fresh anonymous mapping do fault."""
    shape = (1 << 16, n_fields())
    mem = mmap.mmap(-1, shape[0] * shape[1] * 8)
    a = np.frombuffer(mem, dtype=np.float64).reshape(shape)
    faults = _faults_writing_rows(a)
    del a  # the mapping can only be closed once no array views it
    mem.close()
    assert faults >= 9  # at least one per 2 MiB, however the kernel backs it
