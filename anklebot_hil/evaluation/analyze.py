"""``anklebot-hil analyze``: the study report from session MCAP files (live or study logs).

Each file is loaded with :func:`~anklebot_hil.io.mcap_recover.load_records` (killed files too); user
and experiment come from the records, the period from the metadata. The observations are computed
exactly as the study computes them
(:func:`~anklebot_hil.evaluation.observations.observations_from_records`), and
the report is :func:`~anklebot_hil.evaluation.report.write_report` with the same figures.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from anklebot_hil.core.record import COL
from anklebot_hil.evaluation.summary import DEFAULT_DROP_S
from anklebot_hil.io.mcap_damage import LogError
from anklebot_hil.io.mcap_recover import load_records, read_metadata, usable_note


class AnalyzeError(ValueError):
    pass


@dataclass
class LoadedSession:
    path: Path
    key: str
    user: int
    experiment: int
    ts: float
    records: np.ndarray
    metadata: dict[str, str]
    note: str | None = None  # what is damaged and how much is used (mcap_recover.usable_note)


def expand_paths(paths: Iterable[str | Path]) -> list[Path]:
    """Files as given; a directory stands for its ``*.mcap`` files (sorted)."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out += sorted(p.glob("*.mcap"))
        elif p.exists():
            out.append(p)
        else:
            raise AnalyzeError(f"{p}: no such file")
    if not out:
        raise AnalyzeError("no MCAP files given")
    return out


def _mode_value(records: np.ndarray, col: str) -> int:
    v = records[:, COL[col]]
    v = v[np.isfinite(v) & (v > 0)]
    if not len(v):
        raise AnalyzeError(f"column {col} has no valid value")
    vals, counts = np.unique(v.astype(np.int64), return_counts=True)
    return int(vals[np.argmax(counts)])


def load_session(path: str | Path) -> LoadedSession:
    from anklebot_hil.evaluation.replay import session_period

    path = Path(path)
    try:  # a damaged or foreign file: one line naming it and what is wrong (issue #16)
        records = load_records(path)
        note = usable_note(path, len(records))
        md = read_metadata(path).get("session", {})
    except LogError as exc:
        raise AnalyzeError(str(exc)) from None
    try:
        user = _mode_value(records, "user")
        experiment = _mode_value(records, "experiment")
    except AnalyzeError as exc:
        raise AnalyzeError(f"{path}: {exc}") from None
    try:
        ts = session_period(md, records)
    except ValueError as exc:
        raise AnalyzeError(f"{path}: {exc}") from None
    key = f"user{user}_exp{experiment}"
    return LoadedSession(path, key, user, experiment, ts, records, dict(md), note)


def analyze_files(
    paths: Iterable[str | Path],
    out_dir: str | Path,
    *,
    drop_s: float = DEFAULT_DROP_S,
    plot_users: Iterable[int] | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    notes: list[str] | None = None,
    profiles: list[str] | None = None,
) -> Path:
    """Write ``out_dir/report.md`` (+ figures, stats.json, observations.csv) from session logs.

    ``plot_users``: whose sessions get a time-response figure (default: every user present);
    ``progress(i, n, key)`` after each session loaded; ``notes`` gets what is damaged, ``profiles`` each
    distinct profile the logs were recorded with (:func:`~anklebot_hil.io.mcap_log.profile_of_log`)."""
    from anklebot_hil.evaluation.observations import figure_frame, observations_from_records
    from anklebot_hil.evaluation.report import write_report
    from anklebot_hil.io.mcap_log import profile_of_log

    files = expand_paths(paths)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    obs: list[dict] = []
    series: dict[str, pd.DataFrame] = {}
    sources: list[str] = []
    rates: set[float] = set()
    synthetic = True
    for i, f in enumerate(files, 1):
        s = load_session(f)
        if s.note is not None and notes is not None:
            notes.append(s.note)
        if profiles is not None and (p := profile_of_log(s.metadata)) not in profiles:
            profiles.append(p)
        key = s.key
        n = 2
        while key in series:  # the same user and experiment twice: keep both
            key = f"{s.key}_{n}"
            n += 1
        try:
            obs += observations_from_records(s.records, s.ts, s.user, s.experiment, drop_s)
            series[key] = figure_frame(s.records)
        except (ValueError, KeyError, IndexError) as exc:  # too little left of a damaged log
            n = len(s.records)
            raise AnalyzeError(f"{f}: not enough usable data for the report ({n} cycles): {exc}") from None
        sources.append(str(f))
        rates.add(round(1.0 / s.ts, 6))
        synthetic &= bool(np.isfinite(s.records[:, COL["true_tau_a_nm"]]).any())
        if progress is not None:
            progress(i, len(files), key)
    df = pd.DataFrame(obs)
    df.to_csv(out / "observations.csv", index=False)
    users = set(plot_users) if plot_users is not None else None
    plot = [k for k in series if users is None or int(k.split("_")[0].removeprefix("user")) in users]
    meta = {
        "drop_initial_s": drop_s,
        "synthetic_users": synthetic,
        "title": "anklebot-hil analyze: the study report from session logs",
        "sessions": len(series),
        "source files": ", ".join(sources) if len(sources) <= 6 else f"{len(sources)} files",
        "rate_hz": ", ".join(f"{r:g}" for r in sorted(rates)),
        "plot_sessions": plot,
    }
    try:
        return write_report(out, df, series, meta)
    except (ValueError, KeyError, IndexError) as exc:
        raise AnalyzeError(f"{', '.join(sources)}: not enough usable data for the report: {exc}") from None
