"""``anklebot-hil export``: one session log as tables for analysis elsewhere (Parquet, CSV or MATLAB).

The log is read once with the project's reader (:func:`~anklebot_hil.io.mcap_recover.read_session_info`
and :func:`~anklebot_hil.io.mcap_recover.records_from_info`, as ``analyze`` and ``replay``: killed or
damaged files give what is readable, and a note says how much). Three tables:

- ``cycles``: one row per cycle on ``/state`` (sorted by cycle): every ``RECORD_FIELDS`` column in
  record order (reference, θ, θ̇, τ_r, τ_lc, the torque command and feed-forward, gains, every estimate,
  the emulator's truth, ``flags``, ``severity``, sequence numbers, loop timing; units in the names as in
  the log: ``_rad``, ``_rad_s``, ``_nm``, ``_nm_per_rad``, ``_nms_per_rad``, ``_s``), then one boolean
  ``flag_<NAME>`` per safety flag (bit k of ``flags``, :data:`anklebot_hil.safety.flags.FLAGS`);
- ``events``: the ``/safety`` changes and the ``/operator`` commands (applied or refused by the loop),
  in log order, each with its whole message as JSON;
- ``command_audit``: ``/command_audit``, every command the daemon's gate saw (identity, outcome, reply).

Integer-valued columns (``cycle``, ``flags``, ``seq_*`` ...) are int64 (null where a value is missing);
floats are float64 bit for bit as logged (NaN where the log has none, e.g. truth on a real robot).
Parquet: one file per table, units in each field's metadata (``unit``), the ``session`` metadata in the
schema's; CSV: one file per table with a header (floats in shortest round-trip form); ``.mat``: one
file, a struct per table (a column per field; numbers as double, NaN where missing; booleans logical),
plus ``units`` and ``session`` structs. Files are written under temporary names and renamed at the
end: a failed export leaves nothing.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import pyarrow as pa

from anklebot_hil.core.record import COL, record_fields
from anklebot_hil.io.mcap_damage import LogError, check_magic, note_from_info
from anklebot_hil.io.mcap_recover import SessionInfo, read_session_info, records_from_info
from anklebot_hil.io.streaming.fields import INT_FIELDS, mcap_row_topics
from anklebot_hil.io.streaming.schema import unit_of
from anklebot_hil.safety.flags import FLAGS

FORMATS = ("parquet", "csv", "mat")
TABLES = ("cycles", "events", "command_audit")
EVENT_TOPICS = ("/safety", "/operator")
AUDIT_TOPIC = "/command_audit"
MATLAB_NAME_MAX = 63  # namelengthmax

#: ``events`` columns: ``log_t_s`` is the message's MCAP log time (the loop time it was logged at).
EVENT_COLUMNS: tuple[tuple[str, pa.DataType], ...] = (
    ("log_t_s", pa.float64()),
    ("t_s", pa.float64()),
    ("cycle", pa.int64()),  # /safety only
    ("source", pa.string()),  # "/safety" or "/operator"
    ("event", pa.string()),  # /safety: severity name; /operator: the verb
    ("flags", pa.int64()),
    ("severity", pa.int64()),
    ("active", pa.string()),  # active flag names, comma-separated
    ("ok", pa.bool_()),  # /operator: the loop's reply
    ("message_json", pa.string()),
)
AUDIT_COLUMNS: tuple[tuple[str, pa.DataType], ...] = (
    ("log_t_s", pa.float64()),
    ("t_unix_s", pa.float64()),
    ("latency_s", pa.float64()),
    ("user", pa.string()),
    ("zid", pa.string()),
    ("verified", pa.bool_()),
    ("claimed", pa.string()),
    ("verb", pa.string()),
    ("outcome", pa.string()),
    ("ok", pa.bool_()),
    ("error", pa.string()),
    ("args_json", pa.string()),
    ("reply_json", pa.string()),
)


class ExportError(ValueError):
    """A log that cannot be exported, a bad format or an unwritable output (one line)."""


@dataclass
class SessionTables:
    """The three tables of one session log and its ``session`` metadata record."""

    cycles: pa.Table
    events: pa.Table
    command_audit: pa.Table
    session: dict[str, str] = field(default_factory=dict)
    note: str | None = None  # what is damaged and how much is used (mcap_damage.note_from_info)

    def tables(self) -> dict[str, pa.Table]:
        return {name: getattr(self, name) for name in TABLES}


@dataclass
class ExportResult:
    paths: list[Path]
    rows: dict[str, int]
    note: str | None


# ------------------------------------------------------------------------------------------- tables
def _int_or_float(values: np.ndarray) -> pa.Array:
    """int64 (missing -> null) when every finite value is an integer, else float64 as is (damage)."""
    finite = np.isfinite(values)
    if not np.array_equal(values[finite], np.trunc(values[finite])):
        return pa.array(values, pa.float64())
    return pa.array(np.where(finite, values, 0).astype(np.int64), pa.int64(), mask=~finite)


def _field(name: str, typ: pa.DataType, description: str | None = None) -> pa.Field:
    md = {"unit": unit_of(name)}
    if description:
        md["description"] = description
    return pa.field(name, typ, metadata=md)


def cycles_table(records: np.ndarray) -> pa.Table:
    """The per-cycle table of ``records`` (``load_records`` layout) with one bool column per flag."""
    arrays, fields = [], []
    for name in record_fields():
        col = records[:, COL[name]]
        arr = _int_or_float(col) if name in INT_FIELDS else pa.array(col, pa.float64())
        arrays.append(arr)
        fields.append(_field(name, arr.type))
    flags = records[:, COL["flags"]]
    known = np.isfinite(flags)
    bits = np.where(known, flags, 0).astype(np.int64)
    for spec in FLAGS:
        arrays.append(pa.array((bits >> spec.bit) & 1 == 1, pa.bool_(), mask=~known))
        latch = ", latching" if spec.latching else ""
        fields.append(
            _field(f"flag_{spec.name}", pa.bool_(), f"bit {spec.bit} of flags ({spec.severity.name}{latch})")
        )
    return pa.Table.from_arrays(arrays, schema=pa.schema(fields))


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else None


def _int(v: Any) -> int | None:
    return v if isinstance(v, int) and not isinstance(v, bool) else None


def _str(v: Any) -> str | None:
    return v if isinstance(v, str) else None


def _bool(v: Any) -> bool | None:
    return v if isinstance(v, bool) else None


def _json(v: Any) -> str:
    return orjson.dumps(v, default=str).decode()


def _rows_table(rows: list[dict[str, Any]], columns: tuple[tuple[str, pa.DataType], ...]) -> pa.Table:
    schema = pa.schema([_field(name, typ) for name, typ in columns])
    return pa.Table.from_arrays([pa.array([r.get(n) for r in rows], t) for n, t in columns], schema=schema)


def _logged(info: SessionInfo, topic: str) -> Iterable[tuple[int, dict]]:
    return zip(info.log_times.get(topic, []), info.topics.get(topic, []), strict=True)


def events_table(info: SessionInfo) -> pa.Table:
    """``/safety`` changes and ``/operator`` commands, ordered by log time (``/safety`` first on a tie)."""
    rows: list[tuple[int, dict[str, Any]]] = []
    for ns, m in _logged(info, "/safety"):
        active = m.get("active")
        rows.append((ns, {
            "t_s": _num(m.get("t_s")),
            "cycle": _int(m.get("cycle")),
            "source": "/safety",
            "event": _str(m.get("severity_name")),
            "flags": _int(m.get("flags")),
            "severity": _int(m.get("severity")),
            "active": ",".join(map(str, active)) if isinstance(active, list) else None,
        }))  # fmt: skip
    for ns, m in _logged(info, "/operator"):
        reply = m.get("reply")
        rows.append((ns, {
            "t_s": _num(m.get("t_s")),
            "source": "/operator",
            "event": _str(m.get("verb")),
            "ok": _bool(reply.get("ok")) if isinstance(reply, dict) else None,
        }))  # fmt: skip
    msgs = [*info.topics.get("/safety", []), *info.topics.get("/operator", [])]
    for (ns, row), msg in zip(rows, msgs, strict=True):  # the same order as built above
        row.update(log_t_s=ns / 1e9, message_json=_json(msg))
    order = sorted(range(len(rows)), key=lambda i: rows[i][0])  # stable: /safety before /operator
    return _rows_table([rows[i][1] for i in order], EVENT_COLUMNS)


def audit_table(info: SessionInfo) -> pa.Table:
    """``/command_audit``: one row per command the gate saw, identity flattened, args/reply as JSON."""
    rows = []
    for ns, m in _logged(info, AUDIT_TOPIC):
        ident, reply = (v if isinstance(v := m.get(k), dict) else {} for k in ("identity", "reply"))
        rows.append({
            "log_t_s": ns / 1e9,
            "t_unix_s": _num(m.get("t_unix_s")),
            "latency_s": _num(m.get("latency_s")),
            "user": _str(ident.get("user")),
            "zid": _str(ident.get("zid")),
            "verified": _bool(ident.get("verified")),
            "claimed": _str(ident.get("claimed")),
            "verb": _str(m.get("verb")),
            "outcome": _str(m.get("outcome")),
            "ok": _bool(reply.get("ok")),
            "error": _str(reply.get("error")),
            "args_json": _json(m.get("args")),
            "reply_json": _json(m.get("reply")),
        })  # fmt: skip
    return _rows_table(rows, AUDIT_COLUMNS)


def session_tables(path: str | Path, progress: Callable[[int, int], None] | None = None) -> SessionTables:
    """The tables of the log at ``path`` (one read; ``progress(bytes_read, size)`` while reading).

    Raises :class:`ExportError` for a missing, foreign or empty file, or one with no usable cycle."""
    topics = {*mcap_row_topics(), *EVENT_TOPICS, AUDIT_TOPIC}
    try:
        info = read_session_info(path, topics=topics, progress=progress)
        records = records_from_info(info)
        note = note_from_info(path, info, len(records))
    except LogError as exc:
        raise ExportError(str(exc)) from None
    return SessionTables(
        cycles_table(records),
        events_table(info),
        audit_table(info),
        session=dict(info.metadata.get("session", {})),
        note=note,
    )


# ------------------------------------------------------------------------------------------- writers
def matlab_name(name: str, taken: set[str] | None = None) -> str:
    """A valid MATLAB identifier (letter first, ``[A-Za-z0-9_]``, <= 63 characters), unique in ``taken``
    (which it is added to)."""
    out = re.sub(r"\W", "_", name, flags=re.ASCII)
    if not out or not out[0].isalpha():
        out = "x" + out
    out = out[:MATLAB_NAME_MAX]
    if taken is not None:
        base, n = out, 2
        while out in taken:
            suffix = f"_{n}"
            out = base[: MATLAB_NAME_MAX - len(suffix)] + suffix
            n += 1
        taken.add(out)
    return out


def mat_column(col: pa.ChunkedArray) -> np.ndarray:
    """A column as MATLAB likes it: double (NaN where null), logical, or a cell of char (null -> '')."""
    t = col.type
    if pa.types.is_string(t):
        return np.array(["" if v is None else v for v in col.to_pylist()], dtype=object)
    if pa.types.is_boolean(t) and col.null_count == 0:
        return col.to_numpy(zero_copy_only=False).astype(bool)
    return col.cast(pa.float64()).fill_null(np.nan).to_numpy(zero_copy_only=False)


def _struct(columns: Mapping[str, Any]) -> dict[str, Any]:
    taken: set[str] = set()
    return {matlab_name(k, taken): v for k, v in columns.items()}


def _write_mat(st: SessionTables, out: Path, source: str) -> None:
    from scipy.io import savemat

    tables = st.tables()
    data = {name: _struct({c: mat_column(t.column(c)) for c in t.column_names}) for name, t in tables.items()}
    data["units"] = {n: _struct({c: unit_of(c) for c in t.column_names}) for n, t in tables.items()}
    data["session"] = _struct({"source": source, **st.session})
    savemat(out, data, long_field_names=True, do_compression=True, oned_as="column")


def _with_metadata(table: pa.Table, name: str, st: SessionTables, source: str) -> pa.Table:
    md = {
        "anklebot_hil.table": name,
        "anklebot_hil.source": source,
        "anklebot_hil.session": _json(st.session),
    }
    return table.replace_schema_metadata(md)


def output_paths(path: str | Path, fmt: str, out_dir: str | Path | None = None) -> dict[str, Path]:
    """Where :func:`export_session` writes: ``<out_dir>/<stem>.<table>.<fmt>`` (``.mat``: one file)."""
    p = Path(path)
    d = Path(out_dir) if out_dir is not None else p.parent
    if fmt == "mat":
        return {"mat": d / f"{p.stem}.mat"}
    return {name: d / f"{p.stem}.{name}.{fmt}" for name in TABLES}


def check_format(fmt: str) -> str:
    f = fmt.lower().lstrip(".")
    if f not in FORMATS:
        raise ExportError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    return f


def check_input(path: str | Path, fmt: str) -> str:
    """The format (:func:`check_format`), after a cheap look at ``path`` (missing, empty, not MCAP)."""
    f = check_format(fmt)
    try:
        check_magic(path)
    except LogError as exc:
        raise ExportError(str(exc)) from None
    return f


def write_tables(st: SessionTables, targets: Mapping[str, Path], fmt: str, source: str = "") -> list[Path]:
    """Write ``st`` to ``targets`` (:func:`output_paths`), each under a temporary name first, then all
    renamed; on any error the temporary files are removed and :class:`ExportError` raised."""
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    tmp = {k: p.with_name(f".{p.name}.tmp{os.getpid()}") for k, p in targets.items()}
    try:
        next(iter(targets.values())).parent.mkdir(parents=True, exist_ok=True)
        if fmt == "mat":
            _write_mat(st, tmp["mat"], source)
        for name, table in st.tables().items() if fmt != "mat" else ():
            if fmt == "parquet":
                pq.write_table(_with_metadata(table, name, st, source), tmp[name], compression="zstd")
            else:
                pacsv.write_csv(table, tmp[name])
        for k, p in targets.items():
            os.replace(tmp[k], p)
    except OSError as exc:
        where = exc.filename or next(iter(targets.values())).parent
        raise ExportError(f"{where}: cannot write: {exc.strerror or exc}") from None
    finally:
        for t in tmp.values():
            t.unlink(missing_ok=True)
    return list(targets.values())


def export_session(
    path: str | Path,
    fmt: str,
    out_dir: str | Path | None = None,
    progress: Callable[[str, float], None] | None = None,
) -> ExportResult:
    """Export the session log ``path`` as ``fmt`` (``parquet``, ``csv``, ``mat``) into ``out_dir``
    (default: beside the log). ``progress(stage, fraction)`` with stage ``read`` then ``write``."""
    f = check_format(fmt)
    on_read = None if progress is None else (lambda done, size: progress("read", done / max(size, 1)))
    st = session_tables(path, on_read)
    if progress is not None:
        progress("write", 0.0)
    paths = write_tables(st, output_paths(path, f, out_dir), f, source=str(path))
    if progress is not None:
        progress("write", 1.0)
    return ExportResult(paths, {k: t.num_rows for k, t in st.tables().items()}, st.note)
