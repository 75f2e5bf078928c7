"""The session catalogue: one row per session log in an embedded DuckDB database (no CLI here).

Default file: ``<log dir>/sessions.duckdb``; the same schema works on a shared path for a lab.
Tables: ``sessions`` (one row per MCAP file: device, user, profile name and sha256, experiment, mode
segments, start/end, duration, cycles, latched flags, file path and size, whether it is damaged) and
``estimates`` (per session, mode segment and estimator: NRMSE, Eq. 16, and lag). A row is built from
the MCAP file alone (:func:`session_row`), so :meth:`Catalogue.index` rebuilds the catalogue from a
directory of logs, and a command registers its session at its end (:func:`register_session`).

DuckDB lets one process write a database file at a time. Every operation opens the file, does one
short transaction and closes it; while another process holds it, the open is retried until
``timeout_s``, then :class:`CatalogueLocked` says who to wait for.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from anklebot_hil.core.record import COL

DEFAULT_NAME = "sessions.duckdb"

SCHEMA = """
CREATE TABLE IF NOT EXISTS sessions (
    path VARCHAR PRIMARY KEY,
    size_bytes BIGINT,
    device VARCHAR,
    user_id INTEGER,
    profile_name VARCHAR,
    profile_sha256 VARCHAR,
    experiment INTEGER,
    segments VARCHAR,          -- JSON: [{"mode": ..., "start_s": ..., "end_s": ...}, ...]
    start_utc TIMESTAMP,       -- UTC
    end_utc TIMESTAMP,
    duration_s DOUBLE,
    cycles BIGINT,
    flags BIGINT,              -- OR of the flag words of every cycle
    flags_latched VARCHAR[],   -- their names
    complete BOOLEAN,          -- footer reached (closed properly)
    note VARCHAR,              -- what is damaged, if anything
    registered_utc TIMESTAMP
);
CREATE TABLE IF NOT EXISTS estimates (
    path VARCHAR,
    mode VARCHAR,
    estimator VARCHAR,
    model VARCHAR,
    nrmse DOUBLE,
    lag_s DOUBLE
);
"""

SESSION_COLUMNS = (
    "path",
    "size_bytes",
    "device",
    "user_id",
    "profile_name",
    "profile_sha256",
    "experiment",
    "segments",
    "start_utc",
    "end_utc",
    "duration_s",
    "cycles",
    "flags",
    "flags_latched",
    "complete",
    "note",
    "registered_utc",
)


class CatalogueError(Exception):
    """A catalogue that cannot be used (one line, for the CLI)."""


class CatalogueLocked(CatalogueError):
    """Another process holds the database file for longer than the timeout."""


@dataclass
class IndexResult:
    registered: list[Path] = field(default_factory=list)
    damaged: list[tuple[Path, str]] = field(default_factory=list)  # (file, why)


def default_path(log_dir: str | Path) -> Path:
    return Path(log_dir) / DEFAULT_NAME


def _segments(records: np.ndarray) -> list[dict]:
    from anklebot_hil.core.protocol_of_use import Mode

    if not len(records):
        return []
    mode, t = records[:, COL["mode"]], records[:, COL["t_s"]]
    cuts = [0, *(np.flatnonzero(np.diff(mode) != 0) + 1).tolist(), len(records)]
    out = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        m = mode[a]
        name = Mode(int(m)).name.lower() if np.isfinite(m) and int(m) in {x.value for x in Mode} else str(m)
        out.append({"mode": name, "start_s": float(t[a]), "end_s": float(t[b - 1])})
    return out


def _mode_int(records: np.ndarray, col: str) -> int | None:
    """The most frequent integer value of a column (None if it has none)."""
    v = records[:, COL[col]]
    v = v[np.isfinite(v) & (np.abs(v) < 2**31)]
    if not len(v):
        return None
    values, counts = np.unique(v.astype(np.int64), return_counts=True)
    return int(values[counts.argmax()])


def _start(md: dict[str, str], path: Path) -> datetime:
    try:
        return datetime.fromisoformat(md["start_utc"]).astimezone(UTC).replace(tzinfo=None)
    except (KeyError, ValueError):
        return datetime.fromtimestamp(path.stat().st_mtime, UTC).replace(tzinfo=None)


def session_row(path: str | Path) -> tuple[dict[str, Any], list[dict]]:
    """The ``sessions`` row and ``estimates`` rows of one MCAP file.

    Raises :class:`~anklebot_hil.io.mcap_damage.LogError` for a file with no usable cycle."""
    from anklebot_hil.evaluation.replay import session_period
    from anklebot_hil.evaluation.summary import estimator_table
    from anklebot_hil.io.mcap_damage import note_from_info
    from anklebot_hil.io.mcap_recover import read_session_info, records_from_info
    from anklebot_hil.io.streaming.fields import flag_names_of, mcap_row_topics
    from anklebot_hil.safety import MASK_NAMES

    p = Path(path).resolve()
    info = read_session_info(p, topics=set(mcap_row_topics()), expand=False)
    records = records_from_info(info)
    note = note_from_info(p, info, len(records))  # raises LogError without a usable cycle
    md = info.metadata.get("session", {})
    t = records[:, COL["t_s"]]
    duration = float(np.nanmax(t) - np.nanmin(t)) if len(t) else 0.0
    flags = int(np.bitwise_or.reduce(np.nan_to_num(records[:, COL["flags"]]).astype(np.int64)))
    start = _start(md, p)
    profile_text = md.get("profile", "")
    try:
        ts = session_period(md, records)
        est = estimator_table(records, ts)
    except ValueError:
        est = []
    row = {
        "path": str(p),
        "size_bytes": p.stat().st_size,
        "device": md.get("device_id") or None,
        "user_id": _mode_int(records, "user"),
        "profile_name": md.get("profile_name") or None,
        "profile_sha256": hashlib.sha256(profile_text.encode()).hexdigest() if profile_text else None,
        "experiment": _mode_int(records, "experiment"),
        "segments": orjson.dumps(_segments(records)).decode(),
        "start_utc": start,
        "end_utc": start + timedelta(seconds=duration),
        "duration_s": duration,
        "cycles": len(records),
        "flags": flags,
        "flags_latched": flag_names_of(flags, MASK_NAMES),
        "complete": info.complete,
        "note": note,
        "registered_utc": datetime.now(UTC).replace(tzinfo=None),
    }
    return row, [
        {"path": str(p), **{k: e[k] for k in ("mode", "estimator", "model", "nrmse", "lag_s")}} for e in est
    ]


class Catalogue:
    """The database at ``path`` (created on first write)."""

    def __init__(self, path: str | Path, timeout_s: float = 10.0) -> None:
        self.path = Path(path)
        self.timeout_s = timeout_s

    def _connect(self, read_only: bool = False) -> Any:
        import duckdb

        if read_only and not self.path.exists():
            raise CatalogueError(f"{self.path}: no session catalogue (run `anklebot-hil sessions index DIR`)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        deadline = time.monotonic() + self.timeout_s
        delay = 0.02
        while True:
            try:
                con = duckdb.connect(str(self.path), read_only=read_only)
                break
            except duckdb.IOException as exc:
                if "lock" not in str(exc).lower():
                    raise CatalogueError(f"{self.path}: {exc}") from None
                if time.monotonic() >= deadline:
                    raise CatalogueLocked(
                        f"{self.path}: locked by another process for over {self.timeout_s:g} s "
                        f"(DuckDB allows one writer; {str(exc).splitlines()[0]})"
                    ) from None
                time.sleep(delay)
                delay = min(delay * 2, 0.5)
        if not read_only:
            con.execute(SCHEMA)
        return con

    def register(self, row: dict[str, Any], estimates: Iterable[dict]) -> None:
        """Insert or replace one session (one short transaction)."""
        con = self._connect()
        try:
            con.execute("BEGIN")
            con.execute("DELETE FROM sessions WHERE path = ?", [row["path"]])
            con.execute("DELETE FROM estimates WHERE path = ?", [row["path"]])
            cols = ", ".join(SESSION_COLUMNS)
            marks = ", ".join("?" for _ in SESSION_COLUMNS)
            con.execute(f"INSERT INTO sessions ({cols}) VALUES ({marks})", [row[c] for c in SESSION_COLUMNS])  # noqa: S608
            est = [
                [e["path"], e["mode"], e["estimator"], e["model"], e["nrmse"], e["lag_s"]] for e in estimates
            ]
            if est:
                con.executemany("INSERT INTO estimates VALUES (?, ?, ?, ?, ?, ?)", est)
            con.execute("COMMIT")
        finally:
            con.close()

    def register_file(self, path: str | Path) -> dict[str, Any]:
        row, est = session_row(path)
        self.register(row, est)
        return row

    def index(
        self, directory: str | Path, progress: Callable[[int, int, Path], None] | None = None
    ) -> IndexResult:
        """Register every ``*.mcap`` under ``directory``; damaged files are listed, not fatal."""
        from anklebot_hil.io.mcap_damage import LogError

        files = sorted(p for p in Path(directory).rglob("*.mcap") if not p.name.startswith("."))
        out = IndexResult()
        rows = []
        for i, f in enumerate(files):
            try:
                rows.append(session_row(f))
                out.registered.append(f)
            except (LogError, OSError, ValueError) as exc:
                out.damaged.append((f, str(exc)))
            if progress is not None:
                progress(i + 1, len(files), f)
        for row, est in rows:
            self.register(row, est)
        return out

    def find(
        self, user: int | None = None, since: datetime | None = None, flag: str | None = None
    ) -> list[dict]:
        """Sessions, newest first, filtered by user, start on/after ``since``, a latched flag name."""
        where: list[str] = []
        args: list[Any] = []
        if user is not None:
            where.append("user_id = ?")
            args.append(user)
        if since is not None:
            where.append("start_utc >= ?")
            args.append(since.astimezone(UTC).replace(tzinfo=None) if since.tzinfo else since)
        if flag is not None:
            where.append("list_contains(flags_latched, ?)")
            args.append(flag)
        sql = "SELECT * FROM sessions" + (f" WHERE {' AND '.join(where)}" if where else "")
        return self.query(sql + " ORDER BY start_utc DESC, path", args)[1]

    def query(self, sql: str, args: list | None = None) -> tuple[list[str], list[dict]]:
        """Run ``sql`` on a read-only connection: (column names, rows as dicts)."""
        import duckdb

        con = self._connect(read_only=True)
        try:
            cur = con.execute(sql, args or [])
            names = [d[0] for d in cur.description or []]
            return names, [dict(zip(names, r, strict=True)) for r in cur.fetchall()]
        except duckdb.Error as exc:
            raise CatalogueError(f"query: {str(exc).splitlines()[0]}") from None
        finally:
            con.close()


def register_session(mcap: str | Path | None, catalogue: str | Path | None = None) -> str | None:
    """Register a session a command just wrote, in ``catalogue`` (default: beside the log).

    Never raises: returns a one-line warning when it could not (a locked or damaged catalogue must
    not fail the session, whose log is written)."""
    if mcap is None:
        return None
    from anklebot_hil.io.mcap_damage import LogError

    db = Path(catalogue) if catalogue is not None else default_path(Path(mcap).parent)
    try:
        Catalogue(db).register_file(mcap)
    except (CatalogueError, LogError, OSError) as exc:
        return f"session not registered in {db}: {exc}"
    return None
