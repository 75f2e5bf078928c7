"""The codecs compiled from the DBC against cantools, the reference: every frame, limits and random values."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from anklebot_hil.device.protocol import EncodeFailed, Protocol, _all_bounds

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


@settings(max_examples=60, deadline=None)
@given(data=st.data())
@pytest.mark.parametrize("name", NAMES)
def test_random_payloads_decode_equal(name, data):
    msg, codec = MESSAGES[name], PROTO.codecs[name]
    payload = data.draw(st.binary(min_size=msg.length, max_size=msg.length))
    _same(codec.unpack(payload), msg.decode(payload, False))
    _same(codec.unpack(bytearray(payload)), msg.decode(payload, False))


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
