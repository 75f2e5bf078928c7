"""The codecs compiled from the DBC against cantools, the reference: every frame, limits and random values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from anklebot_hil.device import codec as codec_mod
from anklebot_hil.device import codegen, dbc_codecs
from anklebot_hil.device.codec import CodecRangeError
from anklebot_hil.device.protocol import (
    EncodeFailed,
    MalformedFrame,
    MalformedKind,
    Protocol,
    _all_bounds,
    _range_checks,
)
from anklebot_hil.device.resources import DEFAULT_DBC

PROTO = Protocol()
MESSAGES = {m.name: m for m in PROTO.db.messages}
NAMES = sorted(MESSAGES)


def _limits(sig) -> list[float]:
    """The DBC range ends, one LSB inside them, zero (if in range) and the raw-range ends."""
    n = sig.length
    rmin, rmax = (-(1 << (n - 1)), (1 << (n - 1)) - 1) if sig.is_signed else (0, (1 << n) - 1)
    lo = max(sig.minimum, rmin * sig.scale + sig.offset)
    hi = min(sig.maximum, rmax * sig.scale + sig.offset)
    vals = [lo, hi, lo + sig.scale, hi - sig.scale]
    if lo <= 0 <= hi:
        vals.append(0)
    return vals


def _same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == b[k] and type(a[k]) is type(b[k]), (k, a[k], b[k])


def test_every_frame_is_compiled():
    assert all(PROTO.codecs[name] is not None for name in NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_limits_encode_byte_identical_and_decode_equal(name):
    msg, codec = MESSAGES[name], PROTO.codecs[name]
    for i, sig in enumerate(msg.signals):
        for v in _limits(sig):
            values = [0 if (s.minimum or 0) <= 0 <= (s.maximum or 0) else s.minimum for s in msg.signals]
            values[i] = v
            ref = msg.encode(dict(zip(codec.signals, values, strict=True)), True, False, True)
            assert codec.pack(*values) == ref == PROTO.packer(name)(*values)
            _same(codec.unpack(ref), msg.decode(ref, False))


@st.composite
def in_range(draw, name):
    out = []
    for s in MESSAGES[name].signals:
        n = s.length
        rmin, rmax = (-(1 << (n - 1)), (1 << (n - 1)) - 1) if s.is_signed else (0, (1 << n) - 1)
        lo = max(s.minimum, rmin * s.scale + s.offset)
        hi = min(s.maximum, rmax * s.scale + s.offset)
        if s.scale == 1 and s.offset == 0:
            out.append(draw(st.integers(math.ceil(lo), math.floor(hi))))
        else:
            out.append(draw(st.floats(lo, hi, allow_nan=False)))
    return out


@settings(max_examples=60, deadline=None)
@given(data=st.data())
@pytest.mark.parametrize("name", NAMES)
def test_random_values_encode_byte_identical(name, data):
    msg, codec = MESSAGES[name], PROTO.codecs[name]
    values = data.draw(in_range(name))
    ref = msg.encode(dict(zip(codec.signals, values, strict=True)), True, False, True)
    assert codec.pack(*values) == ref
    _same(codec.unpack(ref), msg.decode(ref, False))


def _reference_decode(msg, payload: bytes):
    """cantools' decode, then the protocol's DBC range check (wire order): the values, or the first
    signal outside its range as ``(name, value)``."""
    ref = msg.decode(payload, False)
    for key, lo, hi in _range_checks(msg):
        if not lo <= ref[key] <= hi:
            return None, (key, ref[key])
    return ref, None


@settings(max_examples=60, deadline=None)
@given(data=st.data())
@pytest.mark.parametrize("name", NAMES)
def test_random_payloads_decode_equal(name, data):
    """Any payload: the generated unpack returns cantools' values, or refuses the first signal the
    reference check refuses (the range check folded into the unpack); the protocol reports it as a
    RANGE frame with the same text as before."""
    msg, codec = MESSAGES[name], PROTO.codecs[name]
    payload = data.draw(st.binary(min_size=msg.length, max_size=msg.length))
    ref, bad = _reference_decode(msg, payload)
    for p in (payload, bytearray(payload), memoryview(payload)):
        if bad is None:
            _same(codec.unpack(p), ref)
            assert PROTO.decode(msg.frame_id, p) == (name, ref)
            continue
        with pytest.raises(CodecRangeError) as err:
            codec.unpack(p)
        assert err.value.args[:2] == bad
        with pytest.raises(MalformedFrame) as mf:
            PROTO.decode(msg.frame_id, p)
        assert mf.value.kind is MalformedKind.RANGE
        assert mf.value.reason == f"{name}.{bad[0]} = {bad[1]} outside its DBC range"


def test_out_of_range_payloads_exist_for_every_checked_frame():
    """The test above sees refusals: each frame with a narrower DBC range has a payload that breaks it."""
    checked = [name for name in NAMES if _range_checks(MESSAGES[name])]
    assert {"MOTOR_CMD", "MOTOR_CURRENT", "LOAD_CELL", "FW_STATUS", "DAEMON_HEARTBEAT"} <= set(checked)
    for name in checked:
        msg = MESSAGES[name]
        key = _range_checks(msg)[0][0]
        sig = msg.get_signal_by_name(key)
        raw_max = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
        payload = (raw_max << sig.start).to_bytes(msg.length, "little")
        assert _reference_decode(msg, payload)[1][0] == key
        with pytest.raises(MalformedFrame, match=rf"{name}\.{key} = .* outside its DBC range"):
            PROTO.decode(msg.frame_id, payload)


@settings(max_examples=80, deadline=None)
@given(data=st.data())
@pytest.mark.parametrize("name", NAMES)
def test_out_of_range_rejected_exactly_as_before(name, data):
    """Any float, int or bool, any signal: the compiled packer refuses a value iff the cantools path
    did (DBC range with cantools' 1e-6 LSB tolerance, then cantools encode), and encodes the same
    bytes otherwise."""
    msg = MESSAGES[name]
    base = [0 if (s.minimum or 0) <= 0 <= (s.maximum or 0) else s.minimum for s in msg.signals]
    i = data.draw(st.integers(0, len(base) - 1))
    s = msg.signals[i]
    span = (s.maximum - s.minimum) or 1.0
    v = data.draw(
        st.one_of(
            st.floats(s.minimum - span, s.maximum + span),
            st.sampled_from([s.minimum - abs(s.scale) * 2e-6, s.maximum + abs(s.scale) * 2e-6]),
            # exact ints and bools (the compiled packer's one-test path for unscaled signals)
            st.integers(math.floor(s.minimum - span), math.ceil(s.maximum + span)),
            st.booleans(),
        )
    )
    base[i] = v
    ref = None
    if all(lo <= x <= hi for (lo, hi), x in zip(_all_bounds(msg), base, strict=True)):
        ref = msg.encode(dict(zip([x.name for x in msg.signals], base, strict=True)), True, False, False)
    try:
        got = PROTO.packer(name)(*base)
    except EncodeFailed:
        got = None
    assert got == ref


def test_generated_module_is_current():
    """anklebot_hil/device/dbc_codecs.py is what the generator writes for the package DBC today."""
    assert codegen.GENERATED.read_text() == codec_mod.module_source(PROTO.db.messages)
    assert codegen.main(["--check"]) == 0


def test_package_dbc_takes_the_prebuilt_functions():
    """Every frame of the package DBC runs the functions of dbc_codecs (the ones a mypyc build compiles)."""
    for name in NAMES:
        codec = PROTO.codecs[name]
        assert codec.prebuilt
        assert codec.pack is getattr(dbc_codecs, f"pack_{name}")
        assert codec.unpack is getattr(dbc_codecs, f"unpack_{name}")


def test_an_edited_dbc_never_uses_a_stale_prebuilt_function(tmp_path):
    """A lab's DBC with MOTOR_CMD's torque scaled 0.002 instead of 0.001: that frame's codec is generated
    from it (not taken from dbc_codecs), and encodes and decodes as cantools does; unchanged frames
    still take the prebuilt ones."""
    text = DEFAULT_DBC.read_text().replace(
        "SG_ torque_setpoint_nm : 0|16@1- (0.001,0) [-20|20]",
        "SG_ torque_setpoint_nm : 0|16@1- (0.002,0) [-40|40]",
    )
    assert text != DEFAULT_DBC.read_text()
    (tmp_path / "lab.dbc").write_text(text)
    proto = Protocol(path=tmp_path / "lab.dbc")
    cmd = proto.codecs["MOTOR_CMD"]
    assert not cmd.prebuilt and cmd.pack is not dbc_codecs.pack_MOTOR_CMD
    assert proto.codecs["ENCODER"].prebuilt
    msg = proto.db.get_message_by_name("MOTOR_CMD")
    for tau in (-40.0, -25.5, 0.0, 0.0031, 33.3, 40.0):
        ref = msg.encode(
            {"torque_setpoint_nm": tau, "enable": 1, "reset_faults": 0, "seq": 7}, True, False, True
        )
        assert proto.packer("MOTOR_CMD")(tau, 1, 0, 7) == ref
        _same(cmd.unpack(ref), msg.decode(ref, False))
    with pytest.raises(EncodeFailed):
        proto.packer("MOTOR_CMD")(40.1, 1, 0, 7)


ODD_VALUES = [
    *(10**400, -(10**400), 2**63, -(2**63) - 1, 2**70),
    *(float("nan"), float("inf"), -float("inf"), 1e308, -1e308, 5e-324),
    *(True, False, np.float64(1.0), np.float64(-0.0), np.int64(1), "1", None, 1 + 0j),
]


@pytest.mark.parametrize("name", NAMES)
def test_odd_values_refused_exactly_as_before(name):
    """Huge ints, infinities, numpy scalars, bools, strings, None, complex, in every signal: the packer
    encodes exactly what the cantools path encodes and refuses the rest with EncodeFailed, nothing else
    (a compiled build must not turn a huge int into an OverflowError)."""
    msg = MESSAGES[name]
    for i, _sig in enumerate(msg.signals):
        for v in ODD_VALUES:
            base = [0 if (s.minimum or 0) <= 0 <= (s.maximum or 0) else s.minimum for s in msg.signals]
            base[i] = v
            ref = None
            numbers = all(isinstance(x, (int, float)) for x in base)
            if numbers and all(lo <= x <= hi for (lo, hi), x in zip(_all_bounds(msg), base, strict=True)):
                values = dict(zip([x.name for x in msg.signals], base, strict=True))
                ref = msg.encode(values, True, False, False)
            try:
                got = PROTO.packer(name)(*base)
            except EncodeFailed:
                got = None
            assert got == ref, (name, i, v)
