"""End-of-session summary: tracking per mode, estimator NRMSE (Eq. 16) and lag, timing, bus, frames."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.record import COL
from anklebot_hil.hot_path import build_kind
from anklebot_hil.observers import bank

if TYPE_CHECKING:
    from anklebot_hil.device.busload import BusLoad
    from anklebot_hil.loop.daemon import Daemon


def estimators() -> dict[str, tuple[str, str, str]]:
    """Estimate column -> (display name, nominal model, reference column), from the observer bank:
    interaction-model instances first, each group in report order (KF, GMO, KF-M, the others)."""
    rank = {a.name: n for n, a in enumerate(bank.algorithms())}
    insts = sorted(bank.instances(), key=lambda i: (i.kind != "interaction", rank[i.spec.name]))
    return {i.column: (i.spec.display, i.kind, i.reference) for i in insts}


def __getattr__(name: str) -> object:
    """``ESTIMATORS``: :func:`estimators` at the time of the lookup."""
    if name == "ESTIMATORS":
        return estimators()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


DEFAULT_DROP_S = 2.0


@dataclass(frozen=True, slots=True)
class SummaryFigures:
    """What :func:`session_summary` needs from the records."""

    cycles: int
    flags_seen: int
    tracking_rms_rad: dict[str, dict[str, float]]
    estimators: list[dict]
    drop_s: float = DEFAULT_DROP_S


def mode_segments(records: np.ndarray, drop_s: float = DEFAULT_DROP_S) -> list[tuple[Mode, np.ndarray]]:
    """Contiguous runs of one mode while the experiment runs (motor on or off), first drop_s dropped.

    Returns (mode, boolean row mask) per segment, in time order.
    """
    if len(records) == 0:
        return []
    mode = records[:, COL["mode"]]
    running = records[:, COL["kv_nm_per_rad"]] > 0
    t = records[:, COL["t_s"]]
    segs: list[tuple[Mode, np.ndarray]] = []
    start = None
    for i in range(len(records) + 1):
        boundary = i == len(records) or (start is not None and (mode[i] != mode[start] or not running[i]))
        if start is not None and boundary:
            idx = np.arange(start, i)
            keep = idx[t[idx] >= t[start] + drop_s]
            mask = np.zeros(len(records), dtype=bool)
            mask[keep] = True
            segs.append((Mode(int(mode[start])), mask))
            start = None
        if i < len(records) and start is None and running[i]:
            start = i
    return segs


def tracking_by_mode(records: np.ndarray, drop_s: float = DEFAULT_DROP_S) -> dict[str, dict[str, float]]:
    """RMS of theta_ref - theta per mode segment, next to the RMS of theta_ref itself."""
    out: dict[str, dict[str, float]] = {}
    for mode, mask in mode_segments(records, drop_s):
        if not mask.any():
            continue
        ref = records[mask, COL["theta_ref_rad"]]
        th = records[mask, COL["theta_rad"]]
        err = ref - th
        ref_rms = float(np.sqrt(np.mean(ref**2)))
        rms = float(np.sqrt(np.mean(err**2)))
        corr = float(np.corrcoef(ref, th)[0, 1]) if np.std(th) > 0 and np.std(ref) > 0 else float("nan")
        out[mode.name.lower()] = {
            "rms_error_rad": rms,
            "ref_rms_rad": ref_rms,
            "relative_error": rms / ref_rms if ref_rms > 0 else float("nan"),
            "correlation": corr,
            "amplitude_ratio": float(np.std(th) / np.std(ref)) if np.std(ref) > 0 else float("nan"),
        }
    return out


def estimator_table(records: np.ndarray, ts: float, drop_s: float = DEFAULT_DROP_S) -> list[dict]:
    """NRMSE (Eq. 16) and cross-correlation lag per estimator and mode segment (the lags of the
    estimates that share a reference in one :func:`~anklebot_hil.evaluation.metrics.xcorr_lags`)."""
    from anklebot_hil.evaluation.metrics import nrmse, xcorr_lags

    table = estimators()
    rows = []
    for mode, mask in mode_segments(records, drop_s):
        if mask.sum() < 10:
            continue
        seg = records[mask]
        lag_of: dict[str, float] = {}
        for ref_col in dict.fromkeys(r for _, _, r in table.values()):
            ref = seg[:, COL[ref_col]]
            if np.all(np.isfinite(ref)):
                cols = [c for c, (_, _, r) in table.items() if r == ref_col]
                lags = xcorr_lags(ref, [seg[:, COL[c]] for c in cols], ts)
                lag_of.update(zip(cols, lags, strict=True))
        for col, (alg, model, ref_col) in table.items():
            if col not in lag_of:  # its reference is not finite throughout the segment
                continue
            rows.append(
                {
                    "mode": mode.name.lower(),
                    "estimator": alg,
                    "model": model,
                    "reference": "load cell" if ref_col == "tau_lc_nm" else "true active torque",
                    "nrmse": float(nrmse(seg[:, COL[ref_col]], seg[:, COL[col]])),
                    "lag_s": float(lag_of[col]),
                }
            )
    return rows


def bus_load_dict(load: BusLoad) -> dict:
    """A BusLoad as plain data for summaries and status."""
    return {
        "fraction": load.fraction,
        "bits_per_s": load.bits_per_s,
        "rate_hz": load.rate_hz,
        "bitrate": load.bitrate,
        "fd": load.fd,
        "data_bitrate": load.data_bitrate,
        "frames": {f.name: round(f.fraction, 5) for f in load.frames},
        "description": load.describe(),
    }


def figures_from_records(records: np.ndarray, ts: float, drop_s: float = DEFAULT_DROP_S) -> SummaryFigures:
    """The summary figures from all records at once (the batch reference of the streaming path)."""

    flags = int(np.bitwise_or.reduce(records[:, COL["flags"]].astype(np.int64))) if len(records) else 0
    return SummaryFigures(
        int(len(records)),
        flags,
        tracking_by_mode(records, drop_s),
        estimator_table(records, ts, drop_s),
        drop_s,
    )


#: metrics are void above this fraction of overrun cycles (the estimates then miss samples)
OVERRUN_VOID_FRACTION = 0.01
#: a realtime session slower than this (simulated s per wall s) did not run at its rate
REALTIME_FACTOR_MIN = 0.9


def metrics_validity(
    *, stops_latched: list[str], overruns: int, cycles: int, realtime: bool, speed_vs_realtime: float
) -> dict:
    """``{"valid": bool, "void_because": [reason, ...]}``: the session's tracking / NRMSE / lag figures
    stand for the controller and observers only if no stop latched (the torque was ramped to zero), at
    most :data:`OVERRUN_VOID_FRACTION` of the cycles overran and (realtime) the loop kept at least
    :data:`REALTIME_FACTOR_MIN` of real time. Pure."""
    why = []
    if stops_latched:
        why.append(f"a safety stop latched ({', '.join(stops_latched)}): torque ramped to zero")
    if cycles > 0 and overruns > OVERRUN_VOID_FRACTION * cycles:
        why.append(f"{overruns} of {cycles} cycles overran (> {OVERRUN_VOID_FRACTION:.0%})")
    if realtime and speed_vs_realtime < REALTIME_FACTOR_MIN:
        why.append(f"realtime factor {speed_vs_realtime:.2f} < {REALTIME_FACTOR_MIN}")
    return {"valid": not why, "void_because": why}


def session_summary(
    data: SummaryFigures | np.ndarray,
    daemon: Daemon,
    *,
    wall_s: float,
    realtime: bool,
    bus_load: dict | None,
    collector_dropped: int = 0,
    channel: str = "",
    seed: int = 0,
    drop_s: float = DEFAULT_DROP_S,
) -> dict:
    """The end-of-session summary. ``data``: the figures of a
    :class:`~anklebot_hil.evaluation.streaming_summary.StreamingSummary` (no records held; its own
    ``drop_s`` is used) or all records (computed here with the batch functions and ``drop_s``)."""
    from anklebot_hil.safety import STOP_MASK

    fig = figures_from_records(data, daemon.ts, drop_s) if isinstance(data, np.ndarray) else data
    exp = daemon.experiment
    sim_s = fig.cycles * daemon.ts
    speed = (sim_s / wall_s) if wall_s > 0 else math.inf
    timing = daemon.timing.summary()
    sup = daemon.supervisor
    validity = metrics_validity(
        stops_latched=sup.flag_names((fig.flags_seen | sup.latched) & STOP_MASK),
        overruns=int(timing.get("overruns", 0)),
        cycles=fig.cycles,
        realtime=realtime,
        speed_vs_realtime=speed,
    )
    return {
        "experiment": exp.number if exp else None,
        "experiment_name": exp.name if exp else None,
        "user": daemon.user,
        "seed": seed,
        "clock": "realtime" if realtime else "lockstep",
        "hot_path": build_kind(),  # "mypyc" or "python" (anklebot_hil/hot_path.py)
        "rate_hz": daemon.rate_hz,
        "cycles": fig.cycles,
        "simulated_s": sim_s,
        "wall_s": wall_s,
        "speed_vs_realtime": speed,
        "metrics": validity,
        "feedforward": {
            "friction": daemon.ctrl.friction_on,
            "gravity": daemon.ctrl.gravity_on,
        },
        "transient_dropped_s": fig.drop_s,
        "tracking_rms_rad": fig.tracking_rms_rad,
        "estimators": fig.estimators,
        "timing": timing,
        "bus_load": bus_load,
        "frames": daemon.counters.as_dict(),
        "records_dropped": collector_dropped,
        "safety": {
            "flags_seen": daemon.supervisor.flag_names(fig.flags_seen),
            "latched_now": daemon.supervisor.flag_names(daemon.supervisor.latched),
        },
        "channel": channel,
    }
