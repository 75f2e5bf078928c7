"""Write a complete session MCAP from an in-memory records array (lockstep runs, written after the run).

The study and ``replay`` run faster than real time and hold all records in memory; they write
their logs afterwards through the *same* :class:`~anklebot_hil.io.mcap_log.McapLogger` as the live
daemon (same channels, schemas, message layout and ``session`` metadata builder), fed from a
:class:`~anklebot_hil.core.record.RecordRing` block by block. So a study log and a live log read alike
(:func:`anklebot_hil.io.mcap_recover.load_records`) and replay alike (:mod:`anklebot_hil.evaluation.replay`).

Extra ``session`` metadata keys written here (JSON strings):

- ``observers``: the six observers' :meth:`~anklebot_hil.observers.Observer.describe` (algorithm,
  column, ``ts_s``, parameters, model at start, KF ``omegas_rad_s``), in ``ESTIMATE_COLUMNS`` order;
- ``observer_params``: ``{observer name (bank.names()): ObserverParams fields}``;
- ``ts_s``, ``rate_hz``, ``summary`` (the session summary), ``profile_path``, ``writer``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ, LoopRate
from anklebot_hil.core.record import COL, RecordRing, n_fields
from anklebot_hil.device.profile import Profile
from anklebot_hil.io.mcap_log import McapLogger, build_session_metadata
from anklebot_hil.observers import bank

#: Rows handed to the logger per block (bounded memory for the ring, whatever the session length).
BLOCK_ROWS = 1 << 14


def _first_int(records: np.ndarray, col: str, default: int) -> int:
    v = records[:, COL[col]] if len(records) else np.empty(0)
    v = v[np.isfinite(v)]
    return int(v[0]) if len(v) else default


def default_describe(
    profile: Profile,
    user: int,
    experiment: int,
    ts: float,
    duration_s: float | None = None,
    params: Mapping[str, Any] | None = None,
) -> list[dict]:
    """``describe()`` of the observer set the daemon builds for this session (default parameters)."""
    from anklebot_hil.core.experiments import get_experiment
    from anklebot_hil.observers import ObserverParams, default_observers

    exp = get_experiment(experiment, duration_s)
    obs = default_observers(
        profile,
        user,
        exp.segments[0].mode,
        exp.make_trajectory().omegas,
        ts,
        ObserverParams.model_validate(dict(params or {})),
    )
    return [o.describe() for o in obs]


def write_records_mcap(
    path: str | Path,
    records: np.ndarray,
    profile: Profile,
    summary: Mapping[str, Any],
    profile_path: str | Path | None = None,
    observers_describe: Sequence[Mapping[str, Any]] | None = None,
    *,
    device_id: str = "emulator",
    extra: Mapping[str, Any] | None = None,
    compression: str = "auto",
) -> Path:
    """Write ``records`` (``(n, N_FIELDS)``, ``RECORD_FIELDS`` order) as a finished session MCAP ``path``.

    ``summary`` is the session summary (``run_emulated(...).summary``); its ``rate_hz`` gives the
    period (default 2 kHz). ``observers_describe`` defaults to the describe() of the set the daemon
    builds for this user and experiment with default parameters; pass the daemon's own
    (``[o.describe() for o in daemon.observers]``) when parameters were changed.
    """
    path = Path(path)
    records = np.asarray(records, dtype=np.float64)
    if records.ndim != 2 or records.shape[1] != n_fields():
        raise ValueError(f"records must have shape (n, {n_fields()}), got {records.shape}")
    rate_hz = float(summary.get("rate_hz") or DEFAULT_RATE_HZ)
    ts = LoopRate(rate_hz).period_s
    user = int(summary.get("user") or _first_int(records, "user", 1))
    experiment = int(summary.get("experiment") or _first_int(records, "experiment", 1))
    if observers_describe is None:
        duration = len(records) * ts if len(records) else None
        observers_describe = default_describe(profile, user, experiment, ts, duration)
    describe = [dict(d) for d in observers_describe]
    md_extra: dict[str, Any] = {
        "writer": "anklebot_hil.io.offline_log.write_records_mcap (written after a lockstep run)",
        "ts_s": repr(ts),
        "rate_hz": repr(rate_hz),
        "observers": describe,
        "observer_params": {
            name: d.get("params", {}) for name, d in zip(bank.names(), describe, strict=False)
        },
        "summary": dict(summary),
        "profile_path": "" if profile_path is None else str(profile_path),
    }
    md_extra.update(extra or {})
    md = build_session_metadata(
        profile,
        user=user,
        experiment=experiment,
        config={"rate_hz": rate_hz, "clock": summary.get("clock", "lockstep"), "seed": summary.get("seed")},
        device_id=device_id,
        friction_feedforward=(summary.get("feedforward") or {}).get("friction"),
        gravity_feedforward=(summary.get("feedforward") or {}).get("gravity"),
        extra=md_extra,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    ring = RecordRing(BLOCK_ROWS + 1)
    # A private directory: the logger names its file itself, and parallel writers must not collide.
    tmp_dir = Path(tempfile.mkdtemp(prefix=".offline_log_", dir=path.parent))
    # The logger's thread only wakes on close (poll period of an hour): all writing happens in drain().
    logger = McapLogger(
        ring,
        tmp_dir,
        device_id,
        md,
        compression=compression,
        poll_period_s=3600.0,
        flush_period_s=3600.0,
        start_time=datetime.now(UTC),
    )
    logger.start()
    try:
        for start in range(0, len(records), BLOCK_ROWS):
            for row in records[start : start + BLOCK_ROWS]:
                ring.slot()[:] = row
                ring.commit()
            logger.drain()
        written = logger.close()
        if logger.errors:
            raise RuntimeError(f"writing {path} failed: {logger.last_error}")
        if logger.reader.dropped:
            raise RuntimeError(f"writing {path}: {logger.reader.dropped} rows dropped")
        assert written is not None
        os.replace(written, path)
    finally:
        logger.close()
        shutil.rmtree(tmp_dir, ignore_errors=True)
    return path
