"""Read session MCAP files, including what a killed writer left (no summary, truncated chunk).

Reading streams the records front to back (``mcap.stream_reader.StreamReader``, the reader under
``NonSeekingReader.iter_messages(log_time_order=False)``) and stops quietly at the first incomplete
record, so every chunk that was flushed before the kill is recovered. :func:`recover` rewrites such a
file into a finished, indexed one; :func:`load_records` rebuilds the ``RECORD_FIELDS`` matrix.

Both log layouts read alike: the columnar one (``/records`` blocks and CAN blocks,
:mod:`anklebot_hil.io.mcap_columns`) and the per-cycle JSON one of older logs. For a columnar log,
:class:`SessionInfo` holds the records matrix and, for the per-cycle topics asked for (``/state``,
``/estimates``, ``/commands``, ``/timing``, ``/truth``, ``/can/rx``, ``/can/tx``), the same per-cycle
messages (with their JSON schemas) an older log holds, so callers need not know which layout a file has.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import orjson
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from anklebot_hil.core.record import COL, n_fields, record_fields
from anklebot_hil.io.mcap_columns import (
    ENCODING,
    RECORDS_TOPIC,
    SCHEMA_ENCODING,
    ColumnsError,
    decode_can,
    decode_rows,
    schema_fields,
)
from anklebot_hil.io.mcap_damage import check_magic, note_from_info
from anklebot_hil.io.mcap_log import CAN_TOPICS, pick_compression
from anklebot_hil.io.mcap_writer_patch import pack_chunk_indexes
from anklebot_hil.io.streaming.fields import TRUTH_FIELDS, columns_json, mcap_row_topics, message_builder


@dataclass
class SessionInfo:
    """Everything readable from one file."""

    topics: dict[str, list[dict]] = field(default_factory=dict)
    log_times: dict[str, list[int]] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    schemas: dict[str, dict] = field(default_factory=dict)  # topic -> JSON schema
    complete: bool = False  # footer reached (file was closed properly)
    error: str | None = None  # why reading stopped early (truncated file)
    undecodable: dict[str, int] = field(default_factory=dict)  # topic -> messages skipped (bad JSON)
    first_undecodable: str | None = None  # "message M on topic T: reason"
    records: np.ndarray | None = None  # columnar log: the rows in this process's RECORD_FIELDS order
    columnar: bool = False  # the file has the columnar layout (``/records``)


#: Records between two calls of a reader's ``progress(bytes_read, file_size)``.
PROGRESS_EVERY = 1 << 14


def iter_raw(
    path: str | Path, progress: Callable[[int, int], None] | None = None
) -> Iterator[Schema | Channel | Message | Metadata | Footer]:
    """Schema/Channel/Message/Metadata/Footer records in file order; stops at a truncated record.

    Raises :class:`~anklebot_hil.io.mcap_damage.LogError` at once for an empty or non-MCAP file.
    ``progress(bytes_read, size)`` is called every :data:`PROGRESS_EVERY` records and at the end.
    """

    size = check_magic(path)
    with open(path, "rb") as fh:
        stream = io.BufferedReader(fh)  # type: ignore[arg-type]
        reader = StreamReader(stream, record_size_limit=1 << 30)
        it = reader.records
        good = 0  # end of the last record read whole
        n = 0
        while True:
            try:
                rec = next(it)
            except StopIteration:
                if progress is not None:
                    progress(size, size)
                return
            except Exception as exc:  # EndOfFile, struct.error, bad chunk: the writer was killed
                raise _Truncated(
                    f"truncated or damaged after byte {good} of {size} ({type(exc).__name__}: {exc})"
                ) from None
            good = stream.tell()
            n += 1
            if progress is not None and n % PROGRESS_EVERY == 0:
                progress(good, size)
            if isinstance(rec, Schema | Channel | Message | Metadata | Footer):
                yield rec


class _Truncated(Exception):
    pass


def read_session_info(
    path: str | Path,
    topics: set[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
    *,
    expand: bool = True,
) -> SessionInfo:
    """Every readable record of ``path`` (messages of ``topics`` only, if given); see :func:`iter_raw`.

    ``expand=False``: a columnar log's rows stay in :attr:`SessionInfo.records` only (no per-cycle dicts).
    """
    info = SessionInfo()
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    blocks: list[np.ndarray] = []
    row_fields: list[str] = []
    row_topics = set(mcap_row_topics())
    want_rows = topics is None or bool(topics & (row_topics | {RECORDS_TOPIC}))
    try:
        for rec in iter_raw(path, progress):
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
                sch = schemas.get(rec.schema_id)
                if rec.topic != RECORDS_TOPIC or rec.message_encoding != ENCODING:  # rows: not a list
                    info.topics.setdefault(rec.topic, [])
                    info.log_times.setdefault(rec.topic, [])
                if sch is not None and sch.encoding == "jsonschema":
                    info.schemas[rec.topic] = orjson.loads(sch.data)
                elif sch is not None and sch.encoding == SCHEMA_ENCODING and rec.topic == RECORDS_TOPIC:
                    info.columnar = True
                    try:
                        row_fields = schema_fields(sch.data)[1]
                    except ColumnsError as exc:  # every block then fails its column count: said below
                        row_fields = []
                        info.error = f"{rec.topic}: {exc}"
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None:
                    continue
                if ch.message_encoding == ENCODING:
                    if ch.topic == RECORDS_TOPIC and not want_rows:
                        continue
                    if ch.topic != RECORDS_TOPIC and topics is not None and ch.topic not in topics:
                        continue
                    try:
                        if ch.topic == RECORDS_TOPIC:
                            block = decode_rows(rec.data)
                            if block.shape[1] != len(row_fields):
                                raise ColumnsError(f"{block.shape[1]} columns, schema has {len(row_fields)}")
                            blocks.append(block)
                        else:
                            _add_can(info, ch.topic, decode_can(rec.data))
                    except ColumnsError as exc:
                        _undecodable(info, ch.topic, len(blocks), exc)
                    continue
                if topics is not None and ch.topic not in topics:
                    continue
                try:
                    msg = orjson.loads(rec.data)
                    if not isinstance(msg, dict):
                        raise ValueError(f"a JSON {type(msg).__name__}, not an object")
                except ValueError as exc:  # a flipped byte: skip the message, say which (issue #16)
                    _undecodable(info, ch.topic, len(info.topics[ch.topic]), exc)
                    continue
                info.topics[ch.topic].append(msg)
                info.log_times[ch.topic].append(rec.log_time)
            elif isinstance(rec, Metadata):
                info.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Footer):
                info.complete = True
    except _Truncated as exc:
        info.error = str(exc)
    if info.columnar:
        info.records = _to_layout(blocks, row_fields)
        if expand:
            _expand_rows(info, row_topics if topics is None else row_topics & topics)
    return info


def usable_note(path: str | Path, n_cycles: int) -> str | None:
    """One line on what is damaged and what is used, or None for an intact, finished log.

    Raises :class:`~anklebot_hil.io.mcap_damage.LogError` when no cycle is usable.
    """
    # the cycles' channel: its damage is what counts
    info = read_session_info(path, topics={"/state"}, expand=False)
    return note_from_info(path, info, n_cycles)


def _undecodable(info: SessionInfo, topic: str, n_good: int, exc: Exception) -> None:
    n_bad = info.undecodable.get(topic, 0)
    info.undecodable[topic] = n_bad + 1
    if info.first_undecodable is None:
        info.first_undecodable = f"message {n_good + n_bad} on topic {topic} undecodable: {exc}"


def _to_layout(blocks: list[np.ndarray], fields: list[str]) -> np.ndarray:
    """The blocks' rows in this process's record layout (columns the file lacks are NaN)."""
    rows = np.concatenate(blocks) if blocks else np.empty((0, len(fields)))
    if tuple(fields) == record_fields():
        return rows
    out = np.full((len(rows), n_fields()), np.nan)
    pos = {f: i for i, f in enumerate(record_fields())}
    for j, f in enumerate(fields):
        if f in pos:
            out[:, pos[f]] = rows[:, j]
    return out


def _ns_of(t: np.ndarray) -> list[int]:
    t = np.where(np.isfinite(t) & (t >= 0), t, 0.0)
    return np.rint(t * 1e9).astype(np.int64).tolist()


def _expand_rows(info: SessionInfo, topics: set[str]) -> None:
    """The per-cycle messages of the JSON layout, from a columnar log's records (see the module doc)."""
    from anklebot_hil.io.streaming.schema import build_schemas

    rows = info.records
    assert rows is not None
    schemas = build_schemas()
    truth = np.isfinite(rows[:, [COL[f] for f in TRUTH_FIELDS]]).any(axis=1)
    for topic, fields in mcap_row_topics().items():
        if topic not in topics:
            continue
        sub = rows[truth] if topic == "/truth" else rows
        build = message_builder(fields)
        cols = columns_json(sub, fields)
        info.topics[topic] = [build(*vals) for vals in zip(*cols, strict=True)] if len(sub) else []
        info.log_times[topic] = _ns_of(sub[:, COL["t_s"]])
        info.schemas[topic] = schemas[f"mcap_{topic.strip('/')}.json"]
    for topic in CAN_TOPICS.values():
        if topic in info.topics:
            info.schemas[topic] = schemas["mcap_can.json"]


def _add_can(info: SessionInfo, topic: str, frames: list[tuple[float, int, bytes]]) -> None:
    """A CAN block as the per-frame messages of the JSON layout."""
    msgs = info.topics[topic]
    for t, arb_id, data in frames:
        msgs.append(
            {"t_s": t, "id": arb_id, "id_hex": f"0x{arb_id:X}", "dlc": len(data), "data_hex": data.hex()}
        )
    info.log_times[topic].extend(_ns_of(np.array([f[0] for f in frames], dtype=np.float64)))


def read_session(path: str | Path) -> dict[str, list[dict]]:
    """``{topic: [decoded JSON message, ...]}`` in file order (works on killed files too)."""
    return read_session_info(path).topics


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    return read_session_info(path, topics=set()).metadata


@dataclass
class RecoveryReport:
    out_path: Path
    messages: dict[str, int]
    complete: bool
    error: str | None
    rows: int = 0  # cycles recovered (``/records`` rows, or ``/state`` messages of a JSON-layout log)


def recover(path: str | Path, out_path: str | Path, compression: str = "auto") -> RecoveryReport:
    """Copy every readable record of ``path`` into a finished, indexed MCAP at ``out_path``."""
    out_path = Path(out_path)
    counts: dict[str, int] = {}
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    topic_of: dict[int, str] = {}
    complete, error = False, None
    rows = 0
    with open(out_path, "wb") as fh:
        w = Writer(fh, compression=pick_compression(compression))
        index = pack_chunk_indexes(w, spill_dir=out_path.parent)
        w.start(library="anklebot-hil/mcap_recover")
        try:
            for rec in iter_raw(path):
                if isinstance(rec, Schema):
                    schema_map[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    channel_map[rec.id] = w.register_channel(
                        rec.topic, rec.message_encoding, schema_map.get(rec.schema_id, 0), dict(rec.metadata)
                    )
                    topic_of[rec.id] = rec.topic
                    counts.setdefault(rec.topic, 0)
                elif isinstance(rec, Message):
                    if rec.channel_id in channel_map:
                        w.add_message(
                            channel_map[rec.channel_id],
                            rec.log_time,
                            rec.data,
                            rec.publish_time,
                            rec.sequence,
                        )
                        counts[topic_of[rec.channel_id]] += 1
                        if topic_of[rec.channel_id] == RECORDS_TOPIC:
                            rows += _block_rows(rec.data)
                elif isinstance(rec, Metadata):
                    w.add_metadata(rec.name, dict(rec.metadata))
                elif isinstance(rec, Footer):
                    complete = True
        except _Truncated as exc:
            error = str(exc)
        w.finish()
        if index is not None:
            index.close()
    return RecoveryReport(out_path, counts, complete, error, rows or counts.get("/state", 0))


def _block_rows(data: bytes) -> int:
    try:
        return len(decode_rows(data))
    except ColumnsError:
        return 0


def _numeric_row(msg: dict, fields: tuple[str, ...] | list[str]) -> list[float] | None:
    """The message's fields as floats (missing -> NaN); None if one is not a number (damaged)."""
    try:
        row = [np.nan if (v := msg.get(f)) is None else float(v) for f in fields]
    except (TypeError, ValueError):
        return None
    return row if row[0] == row[0] else None  # the cycle must be there


def load_records(path: str | Path, progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """The logged records as a ``(n, N_FIELDS)`` float64 array in ``RECORD_FIELDS`` order
    (``progress(bytes_read, size)`` while reading).

    Rows are the cycles present on ``/state`` (sorted by cycle); columns of other channels that are
    missing for a cycle (e.g. ``/truth`` on a real robot, or the torn tail of a killed file) are NaN.
    """
    return records_from_info(
        read_session_info(path, topics=set(mcap_row_topics()), progress=progress, expand=False)
    )


def records_from_info(info: SessionInfo) -> np.ndarray:
    """:func:`load_records` of an already read file (``info`` must hold the per-cycle row topics)."""
    if info.records is not None:
        return _sorted_by_cycle(info.records)
    topics = mcap_row_topics()
    state = info.topics.get("/state", [])
    if not state:
        return np.empty((0, n_fields()))
    tables: dict[str, np.ndarray] = {}
    for topic, fields in topics.items():
        rows = [r for m in info.topics.get(topic, []) if (r := _numeric_row(m, fields)) is not None]
        tables[topic] = np.array(rows, dtype=np.float64).reshape(len(rows), len(fields))
    if not len(tables["/state"]):
        return np.empty((0, n_fields()))
    st = tables["/state"]
    order = np.argsort(st[:, 0], kind="stable")
    st = st[order]
    cycles = st[:, 0]
    out = np.full((len(st), n_fields()), np.nan)
    for topic, fields in topics.items():
        arr = st if topic == "/state" else tables[topic]
        if not len(arr):
            continue
        idx = np.searchsorted(cycles, arr[:, 0])
        idx_c = np.minimum(idx, len(cycles) - 1)
        ok = cycles[idx_c] == arr[:, 0]
        cols = [COL[f] for f in fields]
        out[np.ix_(idx_c[ok], cols)] = arr[ok]
    return out


def _sorted_by_cycle(rows: np.ndarray) -> np.ndarray:
    """A columnar log's rows sorted by cycle (blocks are written in order: normally a no-op)."""
    cyc = rows[:, COL["cycle"]]
    if len(cyc) > 1 and not (np.diff(cyc) >= 0).all():
        return rows[np.argsort(cyc, kind="stable")]
    return rows
