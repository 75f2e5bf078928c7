"""A new record ring, frame log or shared-memory CAN link has every page mapped: the realtime loop's
writes into them (and reads from the link) never page-fault.

np.zeros leaves a large array's pages unmapped until first written; the loop's first write into each
2 MiB (a transparent huge page) then stalled it ~3 ms, a few late cycles each (docs/hot-path.md,
"Rules"). Counted with the thread's minor page faults (getrusage), not with a clock.

The interpreter's own memory can fault too (a new obmalloc arena's first pages, a kernel busy with
memory work: a full suite on a loaded VM counted 3-5 once). So each check builds a fresh object up to
three times and keeps its fewest faults: an unmapped ring faults at least once per 2 MiB (9 per ring
here) on every attempt, the interpreter's strays do not repeat.
"""

from __future__ import annotations

import gc
import mmap
import resource
from collections.abc import Callable

import can
import numpy as np

from anklebot_hil.core.record import RecordRing, n_fields
from anklebot_hil.device.shm_bus import attach_link, create_link
from anklebot_hil.io.shm import SharedCanLog, SharedRecordRing


def _minflt() -> int:
    return resource.getrusage(resource.RUSAGE_THREAD).ru_minflt


def _fewest_faults(attempt: Callable[[], int], tries: int = 3) -> int:
    """The fewest faults of up to ``tries`` calls of ``attempt`` (each on a fresh object), the
    collector off meanwhile; stops at the first call within the checks' bound of 2."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        best = attempt()
        for _ in range(tries - 1):
            if best <= 2:
                break
            best = min(best, attempt())
        return best
    finally:
        if enabled:
            gc.enable()


def _faults_writing_rows(buf: np.ndarray) -> int:
    """This thread's minor page faults while writing one row in every 64 (18 KB apart: every page)."""
    row = np.arange(buf.shape[1], dtype=np.float64)
    before = _minflt()
    for k in range(0, len(buf), 64):
        buf[k] = row
    return _minflt() - before


def test_writing_every_row_of_a_new_ring_takes_no_page_fault() -> None:
    def attempt() -> int:
        ring = RecordRing(1 << 16)  # the session's default capacity: 18.9 MB
        assert not ring.buf.any()  # still a zeroed ring
        return _faults_writing_rows(ring.buf)

    assert _fewest_faults(attempt) <= 2


def test_the_shared_ring_and_frame_log_of_a_logged_session_are_mapped_by_their_owner() -> None:
    """The loop's process creates both (io.io_process): its record rows and frames never fault."""

    def rows() -> int:
        ring = SharedRecordRing(1 << 14)
        try:
            return _faults_writing_rows(ring.buf)
        finally:
            ring.close()

    def frames() -> int:
        log = SharedCanLog(1 << 14)  # 24-byte slots: 96 pages
        try:
            data = bytes(range(8))
            before = _minflt()
            for k in range(log.capacity - 1):  # a full ring: the slot before the tail stays free
                log.log_rx(k * 5e-4, 0x110, data)
            faults = _minflt() - before
            got = log.drain()
            assert len(got) == log.capacity - 1
            assert got[-1] == ("rx", (log.capacity - 2) * 5e-4, 0x110, data)
            return faults
        finally:
            log.close()

    assert _fewest_faults(rows) <= 2
    assert _fewest_faults(frames) <= 2


def test_a_new_shm_link_is_mapped_at_both_ends() -> None:
    """The daemon's end (the creator) and the emulator's (attached by name): a full ring of frames each
    way, sent and received, without a fault (pooled received messages: no allocation either)."""
    msg = can.Message(arbitration_id=0x110, data=bytes(range(8)), is_extended_id=False)

    def attempt() -> int:
        a, spec = create_link(rx_pool=4)
        b = attach_link(spec, rx_pool=4)
        try:
            before = _minflt()
            for tx, rx in ((a, b), (b, a)):
                for _ in range(spec.capacity):
                    tx.send(msg)
                got = 0
                while rx.recv(0) is not None:
                    got += 1
                assert got == spec.capacity
            return _minflt() - before
        finally:
            b.shutdown()
            a.shutdown()

    assert _fewest_faults(attempt) <= 2


def test_the_fault_count_sees_unmapped_pages() -> None:
    """The measurement itself: the same writes into a fresh anonymous mapping do fault."""
    shape = (1 << 16, n_fields())

    def attempt() -> int:
        mem = mmap.mmap(-1, shape[0] * shape[1] * 8)
        a = np.frombuffer(mem, dtype=np.float64).reshape(shape)
        faults = _faults_writing_rows(a)
        del a  # the mapping can only be closed once no array views it
        mem.close()
        return faults

    assert _fewest_faults(attempt) >= 9  # at least one per 2 MiB, however the kernel backs it
