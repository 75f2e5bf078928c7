"""Per-message codecs compiled from the DBC at start-up (the DBC stays the one definition).

cantools is general (bitstruct formats, per-signal conversion objects, dicts in and out), which costs
~5 µs per encode and ~4 µs per decode on the hot loop. :func:`compile_codec` reads one cantools
message (bit layout, scale, offset, signedness, the DBC [min|max] ranges) and generates two plain
functions for it:

- ``pack(v0, v1, ...) -> bytes``: signals positional in wire order, each checked against the same
  bounds :mod:`anklebot_hil.device.protocol` used before (the DBC range widened by cantools' 1e-6 LSB
  tolerance, isinstance int/float), scaled exactly as cantools scales (same expressions, same
  rounding), masked into one integer and written with ``int.to_bytes`` (little-endian). An exact
  ``int`` for an unscaled signal (flags, counters) inside both its ranges takes one test instead
  (its raw value is itself: the same bytes, a third of the time);
- ``unpack(data) -> dict``: ``int.from_bytes`` once, shift/mask/sign-extend per signal, scaled with
  cantools' own expression ``raw * scale + offset`` (so values are equal, type included).

Messages this compiler does not cover (big-endian or float signals, multiplexing) get ``None`` and
stay on cantools. The tests compare every frame against cantools on range limits and random values.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from cantools.database.can import Message as DbcMessage
from cantools.database.conversion import IdentityConversion, LinearConversion, LinearIntegerConversion


class CodecRangeError(ValueError):
    """A value outside its signal's bounds or not a number (the protocol maps it to EncodeFailed)."""


@dataclass(frozen=True, slots=True)
class CompiledCodec:
    """Generated pack/unpack of one DBC message (see the module docstring)."""

    name: str
    length: int
    signals: tuple[str, ...]
    pack: Callable[..., bytes]
    unpack: Callable[[Any], dict[str, float | int]]


def _conversion(sig: Any) -> Any:
    """The numeric conversion cantools applies with ``decode_choices=False`` (VAL_ tables unwrapped)."""
    conv = sig.conversion
    return getattr(conv, "_conversion", conv)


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


def _raw_expr(conv: Any, v: str, k: int) -> str:
    """Python expression of cantools' ``numeric_scaled_to_raw`` for this conversion (same rounding)."""
    if type(conv) is IdentityConversion:
        return f"round({v})"
    if type(conv) is LinearIntegerConversion:  # cantools avoids float division when it can
        return f"_int_raw({v}, OFF{k}, SC{k})"
    return f"round(({v} - OFF{k}) / SC{k})"


def _identity_int_range(conv: Any, lo: float, hi: float, rmin: int, rmax: int) -> tuple[int, int] | None:
    """For an identity conversion, the ints ``v`` the general path accepts with raw ``round(v) == v``:
    ``lo <= v <= hi`` and ``rmin <= v <= rmax`` (None: no such fast path for this signal)."""
    if type(conv) is not IdentityConversion or not (math.isfinite(lo) and math.isfinite(hi)):
        return None
    a, b = max(math.ceil(lo), rmin), min(math.floor(hi), rmax)
    return (a, b) if a <= b else None


def _int_raw(value: float, offset: int, scale: int) -> int:
    raw = value - offset
    quotient, remainder = divmod(raw, scale)
    return round(quotient if remainder == 0 else raw / scale)


def compile_codec(msg: DbcMessage, bounds: tuple[tuple[float, float], ...]) -> CompiledCodec | None:
    """Generate ``pack``/``unpack`` for ``msg``; ``bounds`` = (lo, hi) per signal in wire order (encode
    checks). Returns ``None`` for layouts left to cantools."""
    if not _supported(msg):
        return None
    ns: dict[str, Any] = {"_int_raw": _int_raw, "_Err": CodecRangeError}
    names = tuple(s.name for s in msg.signals)
    args = [f"v{k}" for k in range(len(names))]
    pack_lines = [f"def pack({', '.join(args)}):"]
    unpack_lines = ["def unpack(data):", "    w = int.from_bytes(data, 'little')"]
    words = []
    items = []
    for k, s in enumerate(msg.signals):
        conv = _conversion(s)
        n, start = s.length, s.start
        mask = (1 << n) - 1
        rmin, rmax = (-(1 << (n - 1)), (1 << (n - 1)) - 1) if s.is_signed else (0, mask)
        lo, hi = bounds[k]
        ns.update({f"LO{k}": lo, f"HI{k}": hi, f"SC{k}": conv.scale, f"OFF{k}": conv.offset})
        ns[f"N{k}"] = s.name
        v = args[k]
        general = [
            f"if not (isinstance({v}, (int, float)) and LO{k} <= {v} <= HI{k}):",
            f"    raise _Err(N{k}, {v}, LO{k}, HI{k})",
            f"r{k} = {_raw_expr(conv, v, k)}",
            f"if not {rmin} <= r{k} <= {rmax}:",
            f"    raise _Err(N{k}, {v}, LO{k}, HI{k})",
        ]
        int_range = _identity_int_range(conv, lo, hi, rmin, rmax)
        if int_range is None:
            pack_lines += ["    " + line for line in general]
        else:  # an exact int inside both ranges is its own raw value (flags, counters): one test
            pack_lines += [
                f"    if type({v}) is int and {int_range[0]} <= {v} <= {int_range[1]}:",
                f"        r{k} = {v}",
                "    else:",
                *("        " + line for line in general),
            ]
        words.append(f"(r{k} & {mask:#x}) << {start}" if start else f"(r{k} & {mask:#x})")
        shifted = f"(w >> {start})" if start else "w"
        unpack_lines.append(f"    r{k} = {shifted} & {mask:#x}")
        if s.is_signed:
            unpack_lines.append(f"    if r{k} > {rmax}: r{k} -= {1 << n}")
        scaled = f"r{k}" if type(conv) is IdentityConversion else f"r{k} * SC{k} + OFF{k}"
        items.append(f"N{k}: {scaled}")
    pack_lines.append(f"    return ({' | '.join(words) or '0'}).to_bytes({msg.length}, 'little')")
    unpack_lines.append(f"    return {{{', '.join(items)}}}")
    source = "\n".join(pack_lines + unpack_lines) + "\n"
    exec(compile(source, f"<codec {msg.name}>", "exec"), ns)  # noqa: S102 - code generated from the DBC
    pack, unpack = ns["pack"], ns["unpack"]
    pack.__name__ = pack.__qualname__ = f"pack_{msg.name}"
    unpack.__name__ = unpack.__qualname__ = f"unpack_{msg.name}"
    return CompiledCodec(msg.name, msg.length, names, pack, unpack)
