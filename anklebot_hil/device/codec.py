"""Per-message codecs generated from the DBC (the DBC stays the one definition).

cantools is general (bitstruct formats, per-signal conversion objects, dicts in and out), which costs
~5 µs per encode and ~4 µs per decode on the hot loop. :func:`codec_source` reads one cantools message
(bit layout, scale, offset, signedness, the DBC [min|max] ranges) and writes two typed functions for it:

- ``pack_<NAME>(v0, v1, ...) -> bytes``: signals positional in wire order, each checked against the
  same bounds :mod:`anklebot_hil.device.protocol` used before (the DBC range widened by cantools' 1e-6
  LSB tolerance, isinstance int/float), scaled exactly as cantools scales (same expressions, same
  rounding), masked into one integer and written with ``int.to_bytes`` (little-endian). An exact
  ``int`` for an unscaled signal (flags, counters) inside both its ranges takes one test instead (its
  raw value is itself: the same bytes). A ``float`` goes through a typed local, which a compiled build
  keeps as a C double;
- ``unpack_<NAME>(data) -> dict``: ``int.from_bytes`` once, shift/mask/sign-extend per signal, scaled
  with cantools' own expression ``raw * scale + offset`` (so values are equal, type included), and the
  decode range check of every signal whose DBC range is narrower than its bits (the protocol's
  ``MalformedKind.RANGE``) folded in, in wire order.

Two ways to run that source, the same text either way (:func:`compile_codec`):

- :mod:`anklebot_hil.device.dbc_codecs` holds it for the package's DBC, written by
  ``python -m anklebot_hil.device.codegen`` (a test fails when it is stale), so the mypyc build compiles
  it with the rest of the hot path (``anklebot_hil.hot_path.COMPILED_MODULES``). Each message's
  source is stored with its digest, and a message is taken from there only when the loaded DBC
  generates exactly that source: a lab's own DBC, or an edited signal, never uses a stale function;
- otherwise the source is ``exec``-ed at start-up (any other DBC).

Messages this generator does not cover (big-endian or float signals, multiplexing) get ``None`` and
stay on cantools. The tests compare every frame against cantools on range limits and random values.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from cantools.database.can import Message as DbcMessage
from cantools.database.conversion import (
    BaseConversion,
    IdentityConversion,
    LinearConversion,
    LinearIntegerConversion,
    NamedSignalConversion,
)


class CodecRangeError(ValueError):
    """A value outside its signal's bounds or not a number: ``args = (signal, value, lo, hi)`` (the
    protocol maps it to EncodeFailed on a pack, to a RANGE MalformedFrame on an unpack)."""


@dataclass(frozen=True, slots=True)
class CompiledCodec:
    """Generated pack/unpack of one DBC message (see the module docstring)."""

    name: str
    length: int
    signals: tuple[str, ...]
    pack: Callable[..., bytes]
    unpack: Callable[[Any], dict[str, float | int]]
    prebuilt: bool = False
    """Taken from :mod:`~anklebot_hil.device.dbc_codecs` (compiled in a mypyc build), not exec-ed."""


def _conversion(sig: Any) -> Any:
    """The numeric conversion cantools applies with ``decode_choices=False`` (VAL_ tables unwrapped:
    the one cantools' public factory builds from the same scale, offset and float flag)."""
    conv = sig.conversion
    if isinstance(conv, NamedSignalConversion):
        return BaseConversion.factory(
            scale=conv.scale, offset=conv.offset, choices=None, is_float=conv.is_float
        )
    return conv


def _raw_range(sig: Any) -> tuple[int, int]:
    """(rmin, rmax): the raw integers the signal's bits hold (two's complement when signed)."""
    n = sig.length
    return (-(1 << (n - 1)), (1 << (n - 1)) - 1) if sig.is_signed else (0, (1 << n) - 1)


def signal_bounds(sig: Any) -> tuple[float, float, bool]:
    """(lo, hi, narrower): the DBC [min|max] within the raw range, with the same 1e-6 LSB tolerance
    as cantools' strict encode; ``narrower`` when that is tighter than what the raw bits can hold."""
    scale, offset = sig.scale, sig.offset
    rmin, rmax = _raw_range(sig)
    smin, smax = sorted((rmin * scale + offset, rmax * scale + offset))
    tol = abs(scale) * 1e-6
    lo = smin - tol if sig.minimum is None else max(sig.minimum, smin) - tol
    hi = smax + tol if sig.maximum is None else min(sig.maximum, smax) + tol
    narrower = bool(sig.is_float or lo > smin - tol or hi < smax + tol)
    return lo, hi, narrower


def _supported(msg: DbcMessage) -> bool:
    if msg.is_multiplexed() or msg.is_container or msg.length > 8:
        return False
    for s in msg.signals:
        conv = _conversion(s)
        if s.byte_order != "little_endian" or s.is_float or conv.is_float:
            return False
        if type(conv) not in (IdentityConversion, LinearConversion, LinearIntegerConversion):
            return False
    return True


def int_raw(value: float, offset: int, scale: int) -> int:
    """cantools' ``numeric_scaled_to_raw`` for a LinearIntegerConversion (no float division if exact)."""
    raw = value - offset
    quotient, remainder = divmod(raw, scale)
    return round(quotient if remainder == 0 else raw / scale)


def _raw_expr(conv: Any, v: str) -> str:
    """Python expression of cantools' ``numeric_scaled_to_raw`` for this conversion (same rounding)."""
    if type(conv) is IdentityConversion:
        return f"round({v})"
    if type(conv) is LinearIntegerConversion:
        return f"int_raw({v}, {conv.offset!r}, {conv.scale!r})"
    return f"round(({v} - {conv.offset!r}) / {conv.scale!r})"


def _identity_int_range(conv: Any, lo: float, hi: float, rmin: int, rmax: int) -> tuple[int, int] | None:
    """For an identity conversion, the ints ``v`` the general path accepts with raw ``round(v) == v``:
    ``lo <= v <= hi`` and ``rmin <= v <= rmax`` (None: no such fast path for this signal)."""
    if type(conv) is not IdentityConversion or not (math.isfinite(lo) and math.isfinite(hi)):
        return None
    a, b = max(math.ceil(lo), rmin), min(math.floor(hi), rmax)
    return (a, b) if a <= b else None


def _pack_signal(k: int, sig: Any, lo: float, hi: float) -> list[str]:
    """The lines (indented for the function body) that check signal ``k`` and set its raw ``r<k>``."""
    conv = _conversion(sig)
    rmin, rmax = _raw_range(sig)
    v, err = f"v{k}", f'raise CodecRangeError("{sig.name}", v{k}, {lo!r}, {hi!r})'
    general = [
        f"if isinstance({v}, float):",
        f"    f{k}: float = {v}",
        f"    if not {lo!r} <= f{k} <= {hi!r}:",
        f"        {err}",
        f"    r{k} = {_raw_expr(conv, f'f{k}')}",
        # an int against the int bounds: exact as Python's int/float comparison, and a compiled build
        # would convert the int to a C double for a float bound (OverflowError for a huge int)
        f"elif isinstance({v}, int) and {math.ceil(lo)} <= {v} <= {math.floor(hi)}:",
        f"    r{k} = {_raw_expr(conv, v)}",
        "else:",
        f"    {err}",
        f"if not {rmin} <= r{k} <= {rmax}:",
        f"    {err}",
    ]
    int_range = _identity_int_range(conv, lo, hi, rmin, rmax)
    if int_range is None:
        return ["    " + line for line in general]
    return [  # an exact int inside both ranges is its own raw value (flags, counters): one test
        f"    if type({v}) is int and {int_range[0]} <= {v} <= {int_range[1]}:",
        f"        r{k} = {v}",
        "    else:",
        *("        " + line for line in general),
    ]


def _unpack_signal(k: int, sig: Any, lo: float, hi: float, checked: bool) -> tuple[list[str], str]:
    """The lines that extract signal ``k`` as ``x<k>``, and the expression of its value in the dict."""
    conv = _conversion(sig)
    n, start = sig.length, sig.start
    mask = (1 << n) - 1
    shifted = f"(w >> {start})" if start else "w"
    lines = [f"    r{k} = {shifted} & {mask:#x}"]
    if sig.is_signed:  # sign-extend: above the raw maximum is negative
        lines += [f"    if r{k} > {_raw_range(sig)[1]}:", f"        r{k} -= {1 << n}"]
    if type(conv) is IdentityConversion:
        value = f"r{k}"
    else:
        lines.append(f"    x{k} = r{k} * {conv.scale!r} + {conv.offset!r}")
        value = f"x{k}"
    if checked:
        lines += [
            f"    if not {lo!r} <= {value} <= {hi!r}:",
            f'        raise CodecRangeError("{sig.name}", {value}, {lo!r}, {hi!r})',
        ]
    return lines, value


def codec_source(msg: DbcMessage) -> str | None:
    """The typed source of ``pack_<NAME>`` and ``unpack_<NAME>`` for ``msg`` (None: a layout left to
    cantools). It uses two names besides builtins: :class:`CodecRangeError` and :func:`int_raw`."""
    if not _supported(msg):
        return None
    args = ", ".join(f"v{k}: object" for k in range(len(msg.signals)))
    pack = [f"def pack_{msg.name}({args}) -> bytes:"]
    unpack = [
        f"def unpack_{msg.name}(data: Any) -> dict[str, float | int]:",
        '    w: int = int.from_bytes(data, "little")',
    ]
    words, items = [], []
    for k, s in enumerate(msg.signals):
        lo, hi, narrower = signal_bounds(s)
        pack += _pack_signal(k, s, lo, hi)
        lines, value = _unpack_signal(k, s, lo, hi, narrower)
        unpack += lines
        mask = (1 << s.length) - 1
        words.append(f"(r{k} & {mask:#x}) << {s.start}" if s.start else f"(r{k} & {mask:#x})")
        items.append(f'        "{s.name}": {value},')
    pack.append(f'    return ({" | ".join(words) or "0"}).to_bytes({msg.length}, "little")')
    unpack += ["    return {", *items, "    }"]
    return "\n".join(pack) + "\n\n\n" + "\n".join(unpack) + "\n"


def source_digest(source: str) -> str:
    """The digest :mod:`~anklebot_hil.device.dbc_codecs` stores per message (its source's sha256)."""
    return hashlib.sha256(source.encode()).hexdigest()[:16]


def compile_codec(msg: DbcMessage, prebuilt: Mapping[str, Any] | None = None) -> CompiledCodec | None:
    """``pack``/``unpack`` of ``msg``: from ``prebuilt`` (the namespace of
    :mod:`~anklebot_hil.device.dbc_codecs`) when it holds this message's source by digest, else the
    source exec-ed. Returns ``None`` for layouts left to cantools."""
    source = codec_source(msg)
    if source is None:
        return None
    names = tuple(s.name for s in msg.signals)
    p, u = f"pack_{msg.name}", f"unpack_{msg.name}"
    if prebuilt is not None and prebuilt.get("DIGESTS", {}).get(msg.name) == source_digest(source):
        return CompiledCodec(msg.name, msg.length, names, prebuilt[p], prebuilt[u], prebuilt=True)
    ns: dict[str, Any] = {"int_raw": int_raw, "CodecRangeError": CodecRangeError, "Any": Any}
    exec(compile(source, f"<codec {msg.name}>", "exec"), ns)  # noqa: S102 - code generated from the DBC
    return CompiledCodec(msg.name, msg.length, names, ns[p], ns[u])


_HEADER = '''"""Codecs of the package's DBC (``device_profiles/anklebot.dbc``), generated by
:mod:`anklebot_hil.device.codec`: do not edit; run ``python -m anklebot_hil.device.codegen`` after a
DBC change (tests/device/test_protocol_compiled.py fails while this file is stale).

A plain module so that the mypyc build compiles it with the hot path. The protocol takes a message's
functions from here only when the loaded DBC generates the same source (``DIGESTS``); any other DBC
gets its codecs exec-ed at start-up.
"""

# ruff: noqa: E501
# fmt: off
from __future__ import annotations

from typing import Any

from anklebot_hil.device.codec import CodecRangeError, int_raw

__all__ = ["DIGESTS", "CodecRangeError", "int_raw"]
'''


def module_source(messages: Iterable[DbcMessage]) -> str:
    """The text of :mod:`~anklebot_hil.device.dbc_codecs` for these messages."""
    sources = [(m.name, s) for m in messages if (s := codec_source(m)) is not None]
    digests = "".join(f'    "{name}": "{source_digest(s)}",\n' for name, s in sources)
    body = "\n\n".join(s for _, s in sources)
    return f"{_HEADER}\nDIGESTS: dict[str, str] = {{\n{digests}}}\n\n\n{body}"
