"""Codec tests (cantools-backed): DBC layout, exact round trips at range limits, malformed input, and
property tests against a small independent little-endian bit model of the DBC."""

from __future__ import annotations

import contextlib
import math

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.protocol import (
    DEFAULT_DBC,
    FRAMES,
    DaemonState,
    EncodeFailed,
    FaultBit,
    FwState,
    MalformedFrame,
    MalformedKind,
    MessagePool,
    Protocol,
    ProtocolError,
    counts_to_rad,
    load_dbc,
    rad_to_counts,
    seq_delta,
    to_message,
)

PROTO = Protocol()
DB = PROTO.db

# The wire contract: name -> (frame id, DLC). Changing these breaks deployed firmware.
EXPECTED = {
    "FW_STATUS": (0x080, 6),
    "MOTOR_CMD": (0x100, 4),
    "ENCODER": (0x110, 3),
    "MOTOR_CURRENT": (0x111, 6),
    "LOAD_CELL": (0x112, 4),
    "DAEMON_HEARTBEAT": (0x700, 2),
    "FW_HEARTBEAT": (0x701, 2),
    "SIM_TRUTH_A": (0x7E0, 8),
    "SIM_TRUTH_B": (0x7E1, 8),
    "SIM_DISPLAY": (0x7E8, 6),
}


def _raw_range(sig) -> tuple[int, int]:
    n = sig.length
    return (-(1 << (n - 1)), (1 << (n - 1)) - 1) if sig.is_signed else (0, (1 << n) - 1)


def _raw_of(sig, payload: bytes) -> int:
    """Reference bit model: the raw (signed) integer of a little-endian signal in a payload."""
    r = (int.from_bytes(payload, "little") >> sig.start) & ((1 << sig.length) - 1)
    return r - (1 << sig.length) if sig.is_signed and r >> (sig.length - 1) else r


def _phys(sig, raw: int) -> float | int:
    """Physical value of a raw integer: an int for unscaled signals, ``raw * scale + offset`` otherwise."""
    return raw if (sig.scale, sig.offset) == (1, 0) else raw * sig.scale + sig.offset


def _limits(sig) -> list[float]:
    """min, max and (if inside) zero of a signal, as physical values."""
    vals = [sig.minimum, sig.maximum]
    if sig.minimum <= 0 <= sig.maximum:
        vals.append(0)
    return vals


def _mid(sig) -> float:
    return sig.minimum if sig.minimum == sig.maximum else (sig.minimum + sig.maximum) / 2


def _cases():
    for msg in DB.messages:
        for sig in msg.signals:
            for v in _limits(sig):
                yield pytest.param(msg.name, sig.name, v, id=f"{msg.name}.{sig.name}={v}")


def test_ids_dlcs_and_signals_match_contract():
    assert {m.name: (m.frame_id, m.length) for m in DB.messages} == EXPECTED
    for name, (fid, dlc) in EXPECTED.items():
        assert PROTO.ids[name] == fid == getattr(PROTO.id, name)
        assert PROTO.names[fid] == name
        assert PROTO.lengths[name] == dlc
        assert PROTO.signals(name) == FRAMES[name]
    # every frame's signals carry explicit min/max; sim frames are documented as such
    for msg in DB.messages:
        assert all(s.minimum is not None and s.maximum is not None for s in msg.signals), msg.name
        assert msg.comment
        if msg.name.startswith("SIM_"):
            assert msg.frame_id >= 0x7E0
            assert "emulator only, sim channel, never used for control" in msg.comment


def test_priorities():
    ids = PROTO.id
    assert ids.FW_STATUS < ids.MOTOR_CMD < ids.ENCODER < ids.MOTOR_CURRENT < ids.LOAD_CELL
    assert ids.LOAD_CELL < ids.DAEMON_HEARTBEAT < ids.SIM_TRUTH_A


def test_periods_from_dbc():
    assert PROTO.periods_s["FW_STATUS"] == pytest.approx(0.010)
    assert PROTO.periods_s["DAEMON_HEARTBEAT"] == pytest.approx(0.100)
    assert PROTO.periods_s["FW_HEARTBEAT"] == pytest.approx(0.100)
    assert PROTO.periods_s["MOTOR_CMD"] is None


@pytest.mark.parametrize(("frame", "signal", "value"), list(_cases()))
def test_round_trip_at_limits_exact(frame, signal, value):
    msg = DB.get_message_by_name(frame)
    sig = msg.get_signal_by_name(signal)
    values = {s.name: _mid(s) for s in msg.signals}
    if sig.scale == 1:
        values = {k: round(v) for k, v in values.items()}
    values[signal] = value
    data = PROTO.pack(frame, **values)
    assert len(data) == msg.length
    assert PROTO.packer(frame)(*(values[s] for s in FRAMES[frame])) == data
    name, out = PROTO.decode(PROTO.ids[frame], data)
    assert name == frame
    assert list(out) == list(FRAMES[frame])
    for s in msg.signals:
        raw = round((values[s.name] - s.offset) / s.scale)
        assert _raw_of(s, data) == raw
        # exact scaled value (raw integer * scale + offset), numeric type, within half an LSB of the input
        assert out[s.name] == _phys(s, raw)
        assert type(out[s.name]) is type(_phys(s, raw))
        assert abs(out[s.name] - values[s.name]) <= s.scale / 2 + 1e-12


def test_exact_wire_values():
    assert PROTO.pack("MOTOR_CMD", torque_setpoint_nm=-20.0, enable=1, reset_faults=1, seq=255) == bytes(
        [0xE0, 0xB1, 0x03, 0xFF]
    )
    assert PROTO.pack("ENCODER", angle_counts=-32768, seq=0) == b"\x00\x80\x00"
    assert PROTO.decode(0x110, b"\xff\x7f\x07") == ("ENCODER", {"angle_counts": 32767, "seq": 7})
    _, sig = PROTO.decode(0x112, (10000).to_bytes(2, "little") + b"\x01\x09")
    assert sig == {"force_n": 100.0, "saturated": 1, "seq": 9}
    _, sig = PROTO.decode(PROTO.encode("SIM_TRUTH_A", theta_rad=-100, dtheta_rad_s=1.234567, seq=3))
    assert sig == {"theta_rad": -100.0, "dtheta_rad_s": 1234567 * 1e-06, "seq": 3}
    # enum signals stay plain ints (decode_choices=False), not cantools NamedSignalValue
    _, sig = PROTO.decode(0x080, b"\x05\x00\x03\x07\x10\x00")
    assert sig == {"fault_word": 5, "state": FwState.FAULT, "counter": 7, "uptime_s": 16}
    assert all(type(v) is int for v in sig.values())
    assert PROTO.decode(0x110, memoryview(b"\xff\x7f\x07")) == PROTO.decode(0x110, bytearray(b"\xff\x7f\x07"))


def test_encode_returns_standard_can_message():
    m = PROTO.encode("MOTOR_CMD", torque_setpoint_nm=1.5, enable=True, reset_faults=False, seq=42)
    assert isinstance(m, can.Message)
    assert (m.arbitration_id, m.dlc, m.is_extended_id) == (0x100, 4, False)
    assert PROTO.decode(m) == (
        "MOTOR_CMD",
        {"torque_setpoint_nm": 1.5, "enable": 1, "reset_faults": 0, "seq": 42},
    )
    assert to_message(0x100, m.data).data == m.data
    # the positional packer is the same codec
    assert PROTO.packer("MOTOR_CMD")(1.5, 1, 0, 42) == bytes(m.data)


def test_message_pool_rewrites_its_frames_in_turn():
    cmd, hb = PROTO.ids["MOTOR_CMD"], PROTO.ids["DAEMON_HEARTBEAT"]
    pool = MessagePool({cmd: PROTO.lengths["MOTOR_CMD"]}, depth=3)
    pack = PROTO.packer("MOTOR_CMD")
    sent = [pool.message(cmd, pack(0.5 * k, 1, 0, k)) for k in range(7)]
    assert len({id(m) for m in sent}) == 3 and sent[0] is sent[3] is sent[6]  # three, in turn
    # the last three are intact when the next one is written: a peer may lag depth - 1 frames
    for k, m in zip(range(4, 7), sent[4:], strict=True):
        assert (m.arbitration_id, m.dlc, m.is_extended_id, type(m.data)) == (cmd, 4, False, bytearray)
        assert PROTO.decode(m) == (
            "MOTOR_CMD",
            {"torque_setpoint_nm": 0.5 * k, "enable": 1, "reset_faults": 0, "seq": k},
        )
    # an id without a pool gets a new message each time
    a, b = pool.message(hb, b"\x01\x02"), pool.message(hb, b"\x01\x02")
    assert a is not b and a.arbitration_id == hb and bytes(a.data) == b"\x01\x02"
    with pytest.raises(ValueError, match="depth"):
        MessagePool({cmd: 4}, depth=0)


def test_limit_tolerance_is_cantools_strict():
    # within 1e-6 LSB beyond a limit: accepted and rounded onto the limit; further out: rejected
    data = PROTO.pack("MOTOR_CMD", torque_setpoint_nm=20.0000000005, enable=0, reset_faults=0, seq=0)
    assert PROTO.decode(0x100, data)[1]["torque_setpoint_nm"] == 20.0
    with pytest.raises(EncodeFailed):
        PROTO.pack("MOTOR_CMD", torque_setpoint_nm=20.0004, enable=0, reset_faults=0, seq=0)


@pytest.mark.parametrize(
    "bad",
    [
        {"torque_setpoint_nm": math.nan},
        {"torque_setpoint_nm": math.inf},
        {"torque_setpoint_nm": 20.001},
        {"torque_setpoint_nm": -25},
        {"seq": 256},
        {"seq": -1},
        {"enable": 2},
        {"torque_setpoint_nm": "1.0"},
        {"torque_setpoint_nm": None},
    ],
)
def test_encode_rejects_bad_values(bad):
    values = {"torque_setpoint_nm": 0.0, "enable": 1, "reset_faults": 0, "seq": 0} | bad
    with pytest.raises(EncodeFailed):
        PROTO.pack("MOTOR_CMD", **values)
    with pytest.raises(EncodeFailed):
        PROTO.encode("MOTOR_CMD", **values)


def test_encode_rejects_wrong_signal_names_and_frames():
    with pytest.raises(EncodeFailed):
        PROTO.encode("MOTOR_CMD", torque_setpoint_nm=0.0, enable=1, seq=0)
    with pytest.raises(EncodeFailed):
        PROTO.pack("MOTOR_CMD", torque_setpoint_nm=0.0, enable=1, reset_faults=0, seq=0, extra=1)
    with pytest.raises(EncodeFailed):
        PROTO.encode("NOPE", x=1)
    pack = PROTO.packer("MOTOR_CMD")
    assert (
        pack(0.5, 1, 0, 7)
        == pack(0.5, 1, seq=7, reset_faults=0)
        == PROTO.pack("MOTOR_CMD", torque_setpoint_nm=0.5, enable=1, reset_faults=0, seq=7)
    )
    for args, kwargs in (
        ((0.5, 1, 0), {}),
        ((0.5, 1, 0, 7, 9), {}),
        ((0.5, 1, 0), {"torque_setpoint_nm": 0.5}),  # duplicate, seq missing
        ((0.5, 1, 0), {"sequence": 7}),
    ):
        with pytest.raises(EncodeFailed):
            pack(*args, **kwargs)


@pytest.mark.parametrize("name", list(EXPECTED))
def test_wrong_dlc_is_malformed(name):
    fid, dlc = EXPECTED[name]
    for n in (0, dlc - 1, dlc + 1, 8 if dlc != 8 else 7):
        with pytest.raises(MalformedFrame) as exc:
            PROTO.decode(fid, bytes(n))
        assert exc.value.kind is MalformedKind.DLC
        assert exc.value.frame_id == fid
        with pytest.raises(MalformedFrame):
            PROTO.decode(can.Message(arbitration_id=fid, data=bytes(n), is_extended_id=False))


def test_unknown_ids_are_malformed():
    for fid in (0x000, 0x101, 0x7FF, 0x110 | 0x1000, -1):
        with pytest.raises(MalformedFrame) as exc:
            PROTO.decode(fid, b"\x00\x00\x00")
        assert exc.value.kind is MalformedKind.UNKNOWN_ID
    for fid in (None, "0x110", 1.5, [1]):
        with pytest.raises(MalformedFrame):
            PROTO.decode(fid, b"\x00\x00\x00")


def test_non_protocol_frame_types_are_malformed():
    for m in (
        can.Message(arbitration_id=0x110, data=b"\x00\x00\x00", is_extended_id=True),
        can.Message(arbitration_id=0x110, is_remote_frame=True, dlc=3, is_extended_id=False),
        can.Message(arbitration_id=0x110, is_error_frame=True, is_extended_id=False),
    ):
        with pytest.raises(MalformedFrame) as exc:
            PROTO.decode(m)
        assert exc.value.kind is MalformedKind.FRAME_TYPE


@pytest.mark.parametrize("payload", [None, "abc", 123, object(), [1, 2, 300], [1, 2, -1], 1.5])
def test_garbage_payloads_are_malformed(payload):
    with pytest.raises(MalformedFrame):
        PROTO.decode(0x110, payload)


def test_out_of_range_raw_is_malformed():
    over = (20001).to_bytes(2, "little", signed=True)
    for fid, dlc in ((0x100, 4), (0x111, 6)):
        with pytest.raises(MalformedFrame) as exc:
            PROTO.decode(fid, over + bytes(dlc - 2))
        assert exc.value.kind is MalformedKind.RANGE
    with pytest.raises(MalformedFrame):
        PROTO.decode(0x112, (-10001).to_bytes(2, "little", signed=True) + b"\x00\x00")
    with pytest.raises(MalformedFrame):  # FW_STATUS.state 4 is not in the enum
        PROTO.decode(0x080, b"\x00\x00\x04\x00\x00\x00")
    with pytest.raises(MalformedFrame):  # SIM_DISPLAY.mode 3
        PROTO.decode(0x7E8, b"\x00\x00\x00\x00\x03\x00")


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(EXPECTED)), st.data())
def test_random_bytes_decode_or_range_error(name, data):
    msg = DB.get_message_by_name(name)
    payload = data.draw(st.binary(min_size=msg.length, max_size=msg.length))
    ref = {s.name: _phys(s, _raw_of(s, payload)) for s in msg.signals}
    in_range = all(
        s.minimum - abs(s.scale) * 1e-6 <= ref[s.name] <= s.maximum + abs(s.scale) * 1e-6 for s in msg.signals
    )
    if in_range:
        assert PROTO.decode(msg.frame_id, payload) == (name, ref)
    else:
        with pytest.raises(MalformedFrame) as exc:
            PROTO.decode(msg.frame_id, payload)
        assert exc.value.kind is MalformedKind.RANGE


@settings(max_examples=300, deadline=None)
@given(st.integers(-10, 0x900), st.binary(max_size=9))
def test_fuzz_only_malformed_frame(fid, payload):
    with contextlib.suppress(MalformedFrame):
        PROTO.decode(fid, payload)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(sorted(EXPECTED)), st.data())
def test_random_in_range_values_round_trip(name, data):
    msg = DB.get_message_by_name(name)
    raws = {}
    for s in msg.signals:
        lo, hi = _raw_range(s)
        raws[s.name] = data.draw(
            st.integers(max(lo, math.ceil(s.minimum / s.scale)), min(hi, math.floor(s.maximum / s.scale)))
        )
    values = {s.name: _phys(s, raws[s.name]) for s in msg.signals}
    payload = PROTO.packer(name)(*values.values())
    assert payload == PROTO.pack(name, **values)
    assert {s.name: _raw_of(s, payload) for s in msg.signals} == raws
    assert PROTO.decode(msg.frame_id, payload) == (name, values)


def test_enums_match_dbc_value_tables():
    def choices(frame, signal):
        sig = DB.get_message_by_name(frame).get_signal_by_name(signal)
        return {int(k): str(v) for k, v in sig.choices.items()}

    fw = {int(s): s.name.lower() for s in FwState}
    assert choices("FW_STATUS", "state") == fw == choices("FW_HEARTBEAT", "state")
    assert choices("DAEMON_HEARTBEAT", "state") == {int(s): s.name.lower() for s in DaemonState}
    assert choices("SIM_DISPLAY", "mode") == {int(m): m.name.lower() for m in Mode}
    comment = DB.get_message_by_name("FW_STATUS").get_signal_by_name("fault_word").comment
    for bit in FaultBit:
        assert f"{bit.value.bit_length() - 1} {bit.name.lower()}," in comment


def test_seq_delta():
    assert seq_delta(0, 1) == 1
    assert seq_delta(255, 0) == 1
    assert seq_delta(7, 7) == 0
    assert seq_delta(250, 3) == 9
    assert seq_delta(1, 0) == 255


def test_counts_conversion():
    assert counts_to_rad(16384) == pytest.approx(math.pi / 2)
    assert rad_to_counts(-math.pi / 2) == -16384
    assert rad_to_counts(math.pi) == -32768  # wraps into int16
    assert rad_to_counts(counts_to_rad(1234)) == 1234


def test_dbc_mismatch_is_refused(tmp_path):
    text = DEFAULT_DBC.read_text().replace("SG_ saturated :", "SG_ clipped :")
    bad = tmp_path / "bad.dbc"
    bad.write_text(text)
    with pytest.raises(ProtocolError, match="LOAD_CELL"):
        Protocol(path=bad)
    with pytest.raises(ProtocolError):
        load_dbc(tmp_path / "missing.dbc")


def test_loads_with_plain_cantools():
    db = cantools.database.load_file(str(DEFAULT_DBC))
    assert db.get_message_by_frame_id(0x110).name == "ENCODER"
