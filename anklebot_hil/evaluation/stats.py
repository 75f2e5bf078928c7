"""The study's tidy NRMSE frame (paper Sec. 3.3): its estimators, conditions and columns, input
cleaning and the descriptive tables (medians, IQR, rankings).

Pure functions: no files, no plotting. Input is the tidy observation frame produced by the study
runner, one row per (user, experiment, mode, estimator, model) with columns ``REQUIRED_COLUMNS``.
Every function works on one ``model`` ("interaction": reference = load cell; "active": reference =
true active torque, emulator only) and never raises on degenerate data. The significance tests are
in :mod:`.inference`, all of them for one model in :mod:`.study_stats`, seeded synthetic frames in
:mod:`.synthetic`.

Departures from the paper (Sec. 3.3.1), stated here because the paper is silent on the details:

- The paper removes "outliers" before ANOVA without saying how. We use every observation; the
  Shapiro–Wilk results are reported so the normality assumption can be judged.
- Dunn's post hoc p values are adjusted (Bonferroni by default). The paper's Table 4 reports Q
  values against a critical value, which is the same family-wise idea; our ``z`` is that Q.
- The repeated-measures ANOVA keeps only users with a complete mode × estimator design (AnovaRM
  requires balance); a dropped user is named in the notes.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
import pandas as pd


def estimators() -> tuple[str, ...]:
    """Estimator display names in report order, from the observer bank (``("KF", "GMO", "KF-M")``
    plus the catalog's others)."""
    from anklebot_hil.observers import bank

    return bank.display_names()


def paper_estimators() -> tuple[str, ...]:
    """The paper's estimators (the observer catalog's ``paper`` ones), in report order: its claims
    (rankings, RM-ANOVA, Kruskal-Wallis on three groups) are tested among these; the others get
    their own comparison with all groups."""
    from anklebot_hil.observers.catalog import current

    return current().paper_displays()


def extra_estimators() -> tuple[str, ...]:
    """The bank's estimators that are not in the paper (``("SAKF",)``), in report order."""
    return tuple(e for e in estimators() if e not in paper_estimators())


def _tested(sub: pd.DataFrame) -> tuple[str, ...]:
    """The estimators to test: the paper's always (its claims name them), the others if in ``sub``."""
    have = set(sub["estimator"])
    return tuple(e for e in estimators() if e in paper_estimators() or e in have)


def __getattr__(name: str) -> object:
    """``ESTIMATORS``, ``PAPER_ESTIMATORS``: :func:`estimators`, :func:`paper_estimators` at the time
    of the lookup."""
    if name == "ESTIMATORS":
        return estimators()
    if name == "PAPER_ESTIMATORS":
        return paper_estimators()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


MODES: tuple[str, ...] = ("passive", "resistive", "cooperative")
MODELS: tuple[str, ...] = ("interaction", "active")
TRAJECTORIES: tuple[str, ...] = ("sine", "gait")
#: The five study conditions (experiment, trajectory, mode), in report order (paper Sec. 2.2.1).
CONDITIONS: tuple[tuple[int, str, str], ...] = (
    (1, "sine", "passive"),
    (1, "sine", "resistive"),
    (1, "sine", "cooperative"),
    (2, "gait", "passive"),
    (3, "gait", "resistive"),
)
REQUIRED_COLUMNS: tuple[str, ...] = (
    "user",
    "experiment",
    "trajectory",
    "mode",
    "estimator",
    "model",
    "nrmse",
    "lag_s",
)
ALPHA = 0.05


def condition_label(experiment: int, trajectory: str, mode: str) -> str:
    """Human label of a condition, e.g. ``"Exp 1 sine passive"``."""
    return f"Exp {int(experiment)} {trajectory} {mode}"


# ---------------------------------------------------------------------------------------------
# Input cleaning
# ---------------------------------------------------------------------------------------------


def clean_observations(df: pd.DataFrame) -> tuple[pd.DataFrame, list[str]]:
    """Validate and normalise the tidy frame; returns (clean copy, notes).

    Missing required columns raise ``ValueError`` (a wrong input, not degenerate data). Rows with a
    non-finite ``nrmse`` are dropped and counted in the notes; unknown estimators/modes are kept but
    noted. ``lag_s`` may be NaN (it is then ignored in the lag tables).
    """
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise ValueError(f"observation frame lacks columns: {', '.join(missing)}")
    notes: list[str] = []
    out = df.loc[:, list(REQUIRED_COLUMNS)].copy()
    out["user"] = out["user"].astype(int)
    out["experiment"] = out["experiment"].astype(int)
    for col in ("trajectory", "mode", "estimator", "model"):
        out[col] = out[col].astype(str)
    out["nrmse"] = pd.to_numeric(out["nrmse"], errors="coerce").astype(float)
    out["lag_s"] = pd.to_numeric(out["lag_s"], errors="coerce").astype(float)
    bad = ~np.isfinite(out["nrmse"].to_numpy())
    if bad.any():
        notes.append(f"{int(bad.sum())} observation(s) with non-finite NRMSE dropped")
        out = out.loc[~bad]
    for col, known in (("estimator", estimators()), ("mode", MODES), ("model", MODELS)):
        unknown = sorted(set(out[col]) - set(known))
        if unknown:
            notes.append(f"unknown {col} value(s) kept: {', '.join(unknown)}")
    return out.reset_index(drop=True), notes


def _model_rows(df: pd.DataFrame, model: str) -> pd.DataFrame:
    return df.loc[df["model"] == model]


def _is_constant(y: np.ndarray) -> bool:
    y = np.asarray(y, dtype=float)
    if y.size == 0:
        return True
    scale = max(1.0, float(np.max(np.abs(y))))
    return bool(np.ptp(y) <= 1e-12 * scale)


def _finite_or_nan(x: object) -> float:
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan
    return v if math.isfinite(v) else math.nan


# ---------------------------------------------------------------------------------------------
# Descriptive tables (Figs. 6, 9)
# ---------------------------------------------------------------------------------------------


def _describe(values: np.ndarray) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        nan = math.nan
        return {"n": 0, "median": nan, "q1": nan, "q3": nan, "iqr": nan, "mean": nan, "sd": nan}
    q1, med, q3 = np.percentile(v, [25.0, 50.0, 75.0])  # numpy "linear" (type 7) quantiles
    return {
        "n": int(v.size),
        "median": float(med),
        "q1": float(q1),
        "q3": float(q3),
        "iqr": float(q3 - q1),
        "mean": float(v.mean()),
        "sd": float(v.std(ddof=1)) if v.size > 1 else math.nan,
    }


def _summarize(df: pd.DataFrame, column: str, model: str | None) -> pd.DataFrame:
    rows = []
    models = [model] if model is not None else [m for m in MODELS if m in set(df["model"])]
    for mdl in models:
        sub = _model_rows(df, mdl)
        for exp, traj, mode in CONDITIONS:
            cond = sub.loc[(sub["experiment"] == exp) & (sub["trajectory"] == traj) & (sub["mode"] == mode)]
            for est in estimators():
                vals = cond.loc[cond["estimator"] == est, column].to_numpy(dtype=float)
                rows.append(
                    {
                        "model": mdl,
                        "experiment": exp,
                        "trajectory": traj,
                        "mode": mode,
                        "estimator": est,
                        **_describe(vals),
                    }
                )
    return pd.DataFrame(
        rows,
        columns=[
            "model",
            "experiment",
            "trajectory",
            "mode",
            "estimator",
            "n",
            "median",
            "q1",
            "q3",
            "iqr",
            "mean",
            "sd",
        ],
    )


def summarize_nrmse(df: pd.DataFrame, model: str | None = None) -> pd.DataFrame:
    """Median, Q1, Q3, IQR (= Q3 − Q1, numpy linear quantiles), mean, SD and n of NRMSE.

    One row per (model, condition, estimator) in ``CONDITIONS`` × ``estimators()`` order; empty cells
    have n = 0 and NaN statistics (Figs. 6 and 9 of the paper show the same quantities).
    """
    clean, _ = clean_observations(df)
    return _summarize(clean, "nrmse", model)


def summarize_lag(df: pd.DataFrame, model: str | None = None) -> pd.DataFrame:
    """Same table as :func:`summarize_nrmse` for the cross-correlation lag ``lag_s`` (s, + = late)."""
    clean, _ = clean_observations(df)
    return _summarize(clean, "lag_s", model)


def ranking_by_median(
    summary: pd.DataFrame, model: str, experiment: int, mode: str, among: Iterable[str] | None = None
) -> list[str]:
    """Estimators of one condition ordered by median NRMSE, best (lowest) first; NaN cells omitted.
    ``among``: only these estimators (default: every one in ``summary``)."""
    sub = summary.loc[
        (summary["model"] == model) & (summary["experiment"] == experiment) & (summary["mode"] == mode)
    ]
    if among is not None:
        sub = sub.loc[sub["estimator"].isin(list(among))]
    sub = sub.loc[np.isfinite(sub["median"].to_numpy(dtype=float))]
    return list(sub.sort_values(["median", "estimator"])["estimator"])
