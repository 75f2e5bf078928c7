"""The shared-memory record ring and CAN frame log the loop hands to the I/O process."""

from __future__ import annotations

import numpy as np
import pytest

from anklebot_hil.io.ports import CanFrameLog
from anklebot_hil.io.shm import SharedCanLog, SharedRecordRing


@pytest.fixture
def can_pair():
    writer = SharedCanLog(8)
    reader = SharedCanLog(8, name=writer.name)  # the I/O process attaches by name
    yield writer, reader
    reader.close()
    writer.close()


def frames(n: int, start: int = 0) -> list[tuple[str, float, int, bytes]]:
    """Frames of every length 0..8 (rx and tx, 11-bit and 29-bit ids)."""
    out = []
    for k in range(start, start + n):
        data = bytes((k * 7 + j) & 0xFF for j in range(k % 9))
        fid = (0x100 + k) | (0x1000000 if k % 4 == 0 else 0)
        out.append(("tx" if k % 3 == 0 else "rx", k * 5e-4, fid, data))
    return out


def test_frames_come_out_as_they_went_in_and_as_the_in_process_log_gives_them(can_pair) -> None:
    writer, reader = can_pair
    ref = CanFrameLog()
    sent = frames(20)
    got = []
    for i, (d, t, fid, data) in enumerate(sent):
        payload = bytearray(data) if i % 2 else data  # the loop logs a received Message's bytearray
        (writer.log_tx if d == "tx" else writer.log_rx)(t, fid, payload)
        ref.log_can_frame(d, t, fid, payload)
        if i % 5 == 4:  # drained in pieces, across the ring's wrap (capacity 8)
            assert len(reader) == 5
            got += reader.drain()
    assert got == sent == ref.drain()
    assert reader.dropped == 0 and len(reader) == 0 and reader.drain() == []


def test_an_overrun_counts_the_lost_frames_and_keeps_the_newest(can_pair) -> None:
    writer, reader = can_pair
    sent = frames(20)
    for d, t, fid, data in sent:
        writer.log_can_frame(d, t, fid, data)
    got = reader.drain()
    assert reader.dropped == 20 - 7  # a slot is kept free, as in the record ring
    assert got == sent[-7:]


def test_a_payload_over_8_bytes_is_cut_to_8(can_pair) -> None:
    writer, reader = can_pair
    writer.log_rx(1.5, 0x123, bytes(range(12)))
    assert reader.drain() == [("rx", 1.5, 0x123, bytes(range(8)))]


def test_the_record_ring_head_and_consumer_tail_are_shared() -> None:
    ring = SharedRecordRing(4)
    other = SharedRecordRing.attach(ring.name, 4)
    try:
        for k in range(6):
            ring.slot()[:] = k
            ring.commit()
        assert other.head == ring.head == 6
        assert np.all(other.buf[(6 - 1) % 4] == 5.0)
        other.consumer_tail = 5
        assert ring.consumer_tail == 5
    finally:
        other.close()
        ring.close()


def test_the_frame_log_slot_size_is_the_literal_the_loop_uses() -> None:
    from anklebot_hil.io import shm

    assert shm._SLOT.size == shm._SLOT_BYTES == 24
