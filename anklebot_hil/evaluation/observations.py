"""The study's tidy per-session rows and figure columns from one session's records (shared by
``anklebot-hil study`` and ``anklebot-hil analyze``, so both score a session the same way)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from anklebot_hil.core.record import COL
from anklebot_hil.evaluation.summary import DEFAULT_DROP_S, estimator_table

#: Columns kept (decimated) for the time-response figures (Figs. 5, 7, 8), besides every estimate.
FIGURE_BASE_COLUMNS = (
    "t_s",
    "theta_ref_rad",
    "theta_rad",
    "tau_r_nm",
    "tau_lc_nm",
    "mode",
    "true_tau_a_nm",
)


def figure_columns() -> tuple[str, ...]:
    """:data:`FIGURE_BASE_COLUMNS` and every estimate column of the observer bank."""
    from anklebot_hil.observers import bank

    return FIGURE_BASE_COLUMNS + bank.columns()


#: the reference trajectory of each experiment (Sec. IV)
TRAJECTORY = {1: "sine", 2: "gait", 3: "gait"}


def observations_from_records(
    records: np.ndarray,
    ts: float,
    user: int,
    experiment: int,
    drop_s: float = DEFAULT_DROP_S,
    table: list[dict] | None = None,
) -> list[dict]:
    """Tidy NRMSE/lag rows (the report's input) for one session's records (``table``: their
    :func:`estimator_table` with this ``drop_s``, if already computed)."""
    rows = []
    for r in table if table is not None else estimator_table(records, ts, drop_s):
        rows.append(
            {
                "user": user,
                "experiment": experiment,
                "trajectory": TRAJECTORY[experiment],
                "mode": r["mode"],
                "estimator": r["estimator"],
                "model": r["model"],
                "nrmse": r["nrmse"],
                "lag_s": r["lag_s"],
            }
        )
    return rows


def figure_frame(records: np.ndarray, stride: int = 10) -> pd.DataFrame:
    """Decimated columns for plotting (every ``stride``-th cycle)."""
    sl = records[::stride]
    return pd.DataFrame({c: sl[:, COL[c]] for c in figure_columns()})
