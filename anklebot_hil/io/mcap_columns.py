"""The columnar MCAP message layout: a block of cycles (or of CAN frames) per message, lossless.

Session logs store the per-cycle record as ``/records`` messages, each a block of up to
``ROWS_PER_SLICE`` consecutive rows, and the raw CAN frames as one ``/can/rx`` / ``/can/tx`` message
per logger drain (docs/streaming.md, "MCAP session logs"). Message encoding :data:`ENCODING`:

- records: header ``<4sHI`` (``b"ABR1"``, number of fields F, number of rows n), then F columns of n
  float64 each, in the order of the schema's ``fields``;
- CAN: header ``<4sI`` (``b"ABC1"``, n frames), the n times (float64 column), n ids (uint32 LE),
  n data lengths (uint8), then the frames' data bytes back to back.

A float64 column is stored as its 64-bit patterns differenced twice along the column (as unsigned
integers, wrapping), split into eight byte planes (all first bytes, then all second bytes, ...): ramps
and smooth signals then leave runs of zero bytes, which the chunk compression (zstd) removes.
Decoding is exact to the bit (NaN payloads too).
The schema record (encoding :data:`SCHEMA_ENCODING`) is JSON: ``{"fields": [...], "codec": ...}``.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

import numpy as np
import orjson

ENCODING = "anklebot.columns.v1"
SCHEMA_ENCODING = "anklebot.columns.v1+json"
RECORDS_TOPIC = "/records"
_REC = struct.Struct("<4sHI")
_CAN = struct.Struct("<4sI")
_REC_MAGIC, _CAN_MAGIC = b"ABR1", b"ABC1"
ORDER = 2  # differences taken twice: a ramp (t_s, cycle, theta_ref) becomes zeros
CODEC = "float64 columns: 64-bit patterns differenced twice (wrapping), split into 8 byte planes"


class ColumnsError(ValueError):
    """A columnar message that cannot be decoded (damaged bytes)."""


def schema_data(fields: Sequence[str], kind: str) -> bytes:
    """The schema record's data: the column names and how they are encoded."""
    return orjson.dumps({"kind": kind, "fields": list(fields), "codec": CODEC})


def schema_fields(data: bytes) -> tuple[str, list[str]]:
    """(kind, fields) of a schema record; :class:`ColumnsError` for a codec this reader does not know."""
    try:
        doc = orjson.loads(data)
        kind, fields, codec = str(doc["kind"]), [str(f) for f in doc["fields"]], doc.get("codec")
    except (ValueError, KeyError, TypeError) as exc:
        raise ColumnsError(f"columns schema undecodable: {exc}") from None
    if codec != CODEC:
        raise ColumnsError(f"columns codec {codec!r} unknown (this reader decodes {CODEC!r})")
    return kind, fields


def _pack(cols: np.ndarray) -> bytes:
    """``(F, n)`` float64 -> second differences of the bit patterns, as byte planes."""
    u = np.ascontiguousarray(cols, dtype=np.float64).view(np.uint64).copy()
    for _ in range(ORDER):
        u[:, 1:] -= u[:, :-1].copy()
    f, n = u.shape
    return u.view(np.uint8).reshape(f, n, 8).transpose(0, 2, 1).tobytes()


def _unpack(buf: bytes | memoryview, f: int, n: int) -> np.ndarray:
    planes = np.frombuffer(buf, dtype=np.uint8, count=f * n * 8).reshape(f, 8, n)
    u = np.ascontiguousarray(planes.transpose(0, 2, 1)).view(np.uint64).reshape(f, n)
    for _ in range(ORDER):
        u = np.cumsum(u, axis=1, dtype=np.uint64)
    return u.view(np.float64)


def encode_rows(rows: np.ndarray) -> bytes:
    """A block of record rows ``(n, F)`` as one message."""
    n, f = rows.shape
    return _REC.pack(_REC_MAGIC, f, n) + _pack(rows.T)


def decode_rows(data: bytes) -> np.ndarray:
    """Inverse of :func:`encode_rows`: ``(n, F)`` float64."""
    if len(data) < _REC.size:
        raise ColumnsError(f"records block of {len(data)} bytes, shorter than its header")
    magic, f, n = _REC.unpack_from(data)
    if magic != _REC_MAGIC or len(data) != _REC.size + 8 * f * n:
        raise ColumnsError(f"records block: bad header or length ({magic!r}, {f} fields, {n} rows)")
    return _unpack(memoryview(data)[_REC.size :], f, n).T


def encode_can(frames: Sequence[tuple[float, int, bytes]]) -> bytes:
    """``[(t_s, id, data), ...]`` as one message."""
    t, ids, data = zip(*frames, strict=True)
    dlc = np.fromiter((len(d) for d in data), dtype=np.uint8, count=len(data))
    return b"".join(
        (
            _CAN.pack(_CAN_MAGIC, len(t)),
            _pack(np.asarray(t, dtype=np.float64)[None, :]),
            np.asarray(ids, dtype="<u4").tobytes(),
            dlc.tobytes(),
            *data,
        )
    )


def decode_can(data: bytes) -> list[tuple[float, int, bytes]]:
    """Inverse of :func:`encode_can`."""
    if len(data) < _CAN.size:
        raise ColumnsError(f"CAN block of {len(data)} bytes, shorter than its header")
    magic, n = _CAN.unpack_from(data)
    off = _CAN.size
    if magic != _CAN_MAGIC or len(data) < off + 13 * n:
        raise ColumnsError(f"CAN block: bad header or length ({magic!r}, {n} frames)")
    mv = memoryview(data)
    t = _unpack(mv[off:], 1, n)[0].tolist()
    off += 8 * n
    ids = np.frombuffer(mv[off:], dtype="<u4", count=n).tolist()
    off += 4 * n
    dlc = np.frombuffer(mv[off:], dtype=np.uint8, count=n)
    off += n
    ends = (off + np.cumsum(dlc, dtype=np.int64)).tolist()
    if n and ends[-1] != len(data):
        raise ColumnsError(f"CAN block: {len(data) - off} data bytes for lengths summing to {ends[-1] - off}")
    out = []
    start = off
    for ti, i, e in zip(t, ids, ends, strict=True):
        out.append((ti, i, bytes(mv[start:e])))
        start = e
    return out
