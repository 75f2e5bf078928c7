"""The shared-memory CAN link (device/shm_bus.py): python-can semantics across two processes."""

from __future__ import annotations

import multiprocessing as mp
import os

import can
import pytest

from anklebot_hil.device.shm_bus import ShmBus, ShmLinkSpec, attach_link, create_link, shm_pair


def _shm_exists(name: str) -> bool:
    return os.path.exists(f"/dev/shm/{name}")


def _frames() -> list[can.Message]:
    return [
        can.Message(arbitration_id=0x110, data=bytes([1, 2, 3]), is_extended_id=False),
        can.Message(arbitration_id=0x7FF, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDEF0, data=b"\xff\x00\x7f", is_extended_id=True),
        can.Message(
            arbitration_id=0x123, data=bytes(range(64)), is_extended_id=False, is_fd=True, bitrate_switch=True
        ),
        can.Message(arbitration_id=0x18FF00AA, data=bytes(range(100, 112)), is_fd=True, is_extended_id=True),
        can.Message(arbitration_id=0x20000004, data=bytes(8), is_error_frame=True),
        can.Message(arbitration_id=0x100, data=b"", is_extended_id=False),  # no payload
    ]


def _same_frame(a: can.Message, b: can.Message) -> bool:
    return (
        a.arbitration_id == b.arbitration_id
        and bytes(a.data) == bytes(b.data)
        and a.dlc == b.dlc
        and a.is_extended_id == b.is_extended_id
        and a.is_fd == b.is_fd
        and a.is_error_frame == b.is_error_frame
        and a.bitrate_switch == b.bitrate_switch
        and a.is_remote_frame == b.is_remote_frame
    )


def test_frames_round_trip_byte_identical_in_order_both_ways():
    a, b = shm_pair(capacity=16)
    try:
        sent = _frames()
        for m in sent:
            a.send(m)
        assert b.pending() == len(sent)
        got = [b.recv(0.0) for _ in sent]
        assert all(g is not None and _same_frame(g, s) for g, s in zip(got, sent, strict=True))
        assert all(g is not None and g.is_rx and g.timestamp > 0 for g in got)
        assert b.recv(0.0) is None and a.recv(0.0) is None  # nothing echoed to the sender
        for m in reversed(sent):  # and back, through the other ring
            b.send(m)
        back = [a.recv(0.0) for _ in sent]
        assert all(g is not None and _same_frame(g, s) for g, s in zip(back, reversed(sent), strict=True))
        # the rings wrap: many more frames than slots, order kept
        for k in range(100):
            a.send(can.Message(arbitration_id=0x200, data=k.to_bytes(2, "little"), is_extended_id=False))
            msg = b.recv(0.0)
            assert msg is not None and int.from_bytes(msg.data, "little") == k
    finally:
        a.shutdown()
        b.shutdown()


def test_a_pooled_end_rewrites_its_messages_in_turn_and_decodes_every_frame_as_a_fresh_one():
    a, b = shm_pair(capacity=16, rx_pool=3)
    try:
        sent = _frames()
        for m in sent:
            a.send(m)
        got = []
        for s in sent:
            g = b.recv(0.0)
            assert (
                g is not None and _same_frame(g, s) and g.is_rx and g.timestamp > 0
            )  # checked before the next
            got.append(g)
        classic = [
            g for g, s in zip(got, sent, strict=True) if not (s.is_extended_id or s.is_fd or s.is_error_frame)
        ]
        assert len(classic) == 3 and len({id(g) for g in classic}) == 3  # the pool's three, in turn
        others = [g for g in got if g not in classic]
        assert all(o is not p for o in others for p in classic)  # a flagged frame is a new Message
        for k in range(7):  # the fourth classic frame after a message rewrites it
            a.send(can.Message(arbitration_id=0x200 + k, data=bytes([k]), is_extended_id=False))
            g = b.recv(0.0)
            assert (
                g is classic[k % 3]
                and g.arbitration_id == 0x200 + k
                and g.data == bytearray([k])
                and g.dlc == 1
            )
        a.send(can.Message(arbitration_id=0x300, data=b"", is_extended_id=False))
        g = b.recv(0.0)
        assert g is not None and g.dlc == 0 and g.data == bytearray() and not g.is_extended_id
        a2, b2 = shm_pair(capacity=4)  # the default: a new Message per frame
        try:
            for _ in range(2):
                a2.send(sent[0])
            assert b2.recv(0.0) is not b2.recv(0.0)
        finally:
            a2.shutdown()
            b2.shutdown()
    finally:
        a.shutdown()
        b.shutdown()
    with pytest.raises(ValueError, match="rx_pool"):
        ShmBus("anklebot-can-x", rx_pool=-1)


def test_full_ring_raises_and_counts_then_recovers():
    a, b = shm_pair(capacity=4)
    try:
        m = can.Message(arbitration_id=0x110, data=b"\x01", is_extended_id=False)
        for _ in range(4):
            a.send(m)
        for _ in range(3):
            with pytest.raises(can.CanOperationError, match="full"):
                a.send(m)
        assert a.tx_full == 3 and b.pending() == 4  # the refused frames were not written
        assert b.recv(0.0) is not None
        a.send(m)  # one slot free again
        assert [b.recv(0.0) is not None for _ in range(5)] == [True] * 4 + [False]
        with pytest.raises(can.CanOperationError):  # more than 64 data bytes: refused, not truncated
            a.send(can.Message(arbitration_id=0x1, data=bytes(65), is_fd=True, check=False))
    finally:
        a.shutdown()
        b.shutdown()


def test_filters_timeout_and_closed_bus():
    a, b = shm_pair(capacity=8)
    try:
        b.set_filters([{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}])
        for fid in (0x200, 0x105, 0x300, 0x10A):
            a.send(can.Message(arbitration_id=fid, data=b"\x00", is_extended_id=False))
        got = [b.recv(0.0), b.recv(0.0), b.recv(0.0)]
        assert [m.arbitration_id if m else None for m in got] == [0x105, 0x10A, None]
        assert b.pending() == 0  # the non-matching frames were consumed
        assert b.recv(timeout=0.01) is None  # a short poll that times out
        b.set_filters(None)
    finally:
        a.shutdown()
        b.shutdown()
    with pytest.raises(can.CanOperationError):
        a.send(can.Message(arbitration_id=0x1, data=b"", is_extended_id=False))
    with pytest.raises(can.CanOperationError):
        b.recv(0.0)
    a.shutdown()  # twice is harmless


def test_creator_unlinks_the_block_attacher_does_not():
    a, spec = create_link(capacity=8)
    b = attach_link(spec)
    assert _shm_exists(spec.name)
    b.shutdown()
    assert _shm_exists(spec.name)  # the peer only closed its mapping
    a.shutdown()
    assert not _shm_exists(spec.name)
    with pytest.raises(FileNotFoundError):
        attach_link(spec)


def test_attach_refuses_a_block_too_small_for_the_capacity():
    a, spec = create_link(capacity=4)
    try:
        with pytest.raises(can.CanInitializationError, match="capacity"):
            attach_link(ShmLinkSpec(spec.name, capacity=4096))
    finally:
        a.shutdown()


def _echo_child(spec: ShmLinkSpec, n: int, done: object) -> None:
    """In a spawned child: add 1 to each frame's id and first byte and send it back; then say hello."""
    bus = attach_link(spec)
    try:
        for _ in range(n):
            msg = bus.recv(timeout=10.0)
            assert msg is not None
            data = bytearray(msg.data)
            data[0] = (data[0] + 1) & 0xFF
            bus.send(
                can.Message(
                    arbitration_id=msg.arbitration_id + 1,
                    data=data,
                    is_extended_id=msg.is_extended_id,
                    is_fd=msg.is_fd,
                )
            )
        bus.send(can.Message(arbitration_id=0x7FF, data=b"bye", is_extended_id=False))
        done.wait(10.0)  # type: ignore[attr-defined]  # the parent reads before this end closes
    finally:
        bus.shutdown()


def test_spawned_child_attaches_and_exchanges_frames_both_ways():
    ctx = mp.get_context("spawn")
    a, spec = create_link(capacity=32)
    done = ctx.Event()
    child = ctx.Process(target=_echo_child, args=(spec, 3, done))
    try:
        child.start()
        sent = [
            can.Message(arbitration_id=0x110, data=b"\x01\x02", is_extended_id=False),
            can.Message(arbitration_id=0x1000, data=bytes(range(20)), is_extended_id=True, is_fd=True),
            can.Message(arbitration_id=0x300, data=b"\xff", is_extended_id=False),
        ]
        for m in sent:
            a.send(m)
        got = [a.recv(timeout=15.0) for _ in range(4)]
        assert all(g is not None for g in got)
        for g, s in zip(got, sent, strict=False):
            assert g is not None and g.arbitration_id == s.arbitration_id + 1
            assert bytes(g.data) == bytes([(s.data[0] + 1) & 0xFF]) + bytes(s.data[1:])
            assert g.is_extended_id == s.is_extended_id and g.is_fd == s.is_fd
        assert got[3] is not None and bytes(got[3].data) == b"bye"
        done.set()
        child.join(15.0)
        assert child.exitcode == 0
    finally:
        done.set()
        if child.is_alive():
            child.kill()
            child.join(5.0)
        a.shutdown()
    assert not _shm_exists(spec.name)


def test_is_a_python_can_bus():
    a, b = shm_pair(capacity=4)
    try:
        assert isinstance(a, can.BusABC) and isinstance(b, ShmBus)
        with b:  # context manager shuts down
            a.send(can.Message(arbitration_id=0x42, data=b"\x2a", is_extended_id=False))
            msg = b.recv(0.0)
            assert msg is not None and msg.channel == a.channel
    finally:
        a.shutdown()
