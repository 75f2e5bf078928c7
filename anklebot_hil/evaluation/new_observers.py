"""The study's comparison of the bank's observers that are not in the paper (the SAKF, issue #14).

Pure functions over the tidy NRMSE frame and the statistics of :mod:`.stats`, plus per-session
diagnostics computed from the records (:func:`stick_diagnostics`): no files, no plotting.

Acceptance of issue #14 (interaction model; the active model is shown for information):

- median NRMSE <= 0.7 x the best median of KF/GMO/KF-M in each of the five conditions, <= 0.5 x in
  Exp 1 sine passive and resistive;
- median |lag| <= 50 ms in every condition.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from .markdown import _f, _med, _p, _table
from .stats import CONDITIONS, condition_label, paper_estimators
from .study_stats import StudyStats

#: (experiment, mode) -> NRMSE ratio to the best paper observer that the issue asks for
RATIO_TARGET: dict[tuple[int, str], float] = {(1, "passive"): 0.5, (1, "resistive"): 0.5}
RATIO_TARGET_DEFAULT = 0.7
LAG_TARGET_S = 0.05


@dataclass(frozen=True)
class ConditionVerdict:
    """One condition of the acceptance: the new observer against the best of the paper's three."""

    experiment: int
    trajectory: str
    mode: str
    median: float
    best: str
    best_median: float
    ratio: float
    ratio_target: float
    median_abs_lag_s: float
    median_lag_s: float

    @property
    def nrmse_met(self) -> bool | None:
        return None if math.isnan(self.ratio) else self.ratio <= self.ratio_target

    @property
    def lag_met(self) -> bool | None:
        return None if math.isnan(self.median_abs_lag_s) else self.median_abs_lag_s <= LAG_TARGET_S


def verdicts(st: StudyStats, observations: pd.DataFrame, estimator: str) -> list[ConditionVerdict]:
    """The acceptance per condition for ``estimator`` on ``st.model``."""
    out = []
    obs = observations.loc[(observations["model"] == st.model) & (observations["estimator"] == estimator)]
    for exp, traj, mode in CONDITIONS:
        ours = _med(st.summary, exp, mode, estimator)
        paper = {e: _med(st.summary, exp, mode, e) for e in paper_estimators()}
        paper = {e: v for e, v in paper.items() if not math.isnan(v)}
        best = min(paper, key=lambda e: paper[e]) if paper else "–"
        best_med = paper.get(best, math.nan)
        lags = obs.loc[(obs["experiment"] == exp) & (obs["mode"] == mode), "lag_s"].to_numpy(dtype=float)
        lags = lags[np.isfinite(lags)]
        out.append(
            ConditionVerdict(
                exp,
                traj,
                mode,
                ours,
                best,
                best_med,
                ours / best_med if best_med > 0 else math.nan,
                RATIO_TARGET.get((exp, mode), RATIO_TARGET_DEFAULT),
                float(np.median(np.abs(lags))) if lags.size else math.nan,
                float(np.median(lags)) if lags.size else math.nan,
            )
        )
    return out


# ------------------------------------------------------------------------------ per-session diagnostics
def stick_diagnostics(
    records: np.ndarray,
    col: Mapping[str, int],
    estimators: Mapping[str, tuple[str, str, str]],
    segments: Iterable[tuple[Any, np.ndarray]],
    stick_velocity_rad_s: float,
) -> list[dict[str, Any]]:
    """Why an NRMSE is what it is, per mode segment and estimator (the report's "why" table).

    ``estimators``: column -> (display, model, reference column), as
    :func:`~anklebot_hil.evaluation.summary.estimators`. Per row: the share of time in Eq. 4's stick
    band (``|dtheta| <= delta``), the share of the estimate's squared error that falls there, the
    load cell's own NRMSE against the true interaction torque (the floor an estimate scored against
    the load cell cannot beat) and, on the interaction model, the estimate's NRMSE against the true
    interaction torque.
    """
    from .metrics import nrmse

    rows: list[dict[str, Any]] = []
    dth = records[:, col["dtheta_rad_s"]]
    lc = records[:, col["tau_lc_nm"]]
    true_int = records[:, col["true_tau_int_nm"]]
    for mode, mask in segments:
        if mask.sum() < 10:
            continue
        stick = np.abs(dth[mask]) <= stick_velocity_rad_s
        floor = float(nrmse(true_int[mask], lc[mask])) if np.isfinite(true_int[mask]).all() else math.nan
        for c, (display, model, ref_col) in estimators.items():
            ref = records[mask, col[ref_col]]
            est = records[mask, col[c]]
            if not np.all(np.isfinite(ref)):
                continue
            e2 = (est - ref) ** 2
            total = float(np.nansum(e2))
            vs_truth = (
                float(nrmse(true_int[mask], est))
                if model == "interaction" and np.isfinite(true_int[mask]).all()
                else math.nan
            )
            rows.append(
                {
                    "mode": mode.name.lower(),
                    "estimator": display,
                    "model": model,
                    "stick_time_share": float(stick.mean()),
                    "stick_error_share": float(np.nansum(e2[stick]) / total) if total > 0 else math.nan,
                    "load_cell_floor_nrmse": floor,
                    "nrmse_vs_true_tau_int": vs_truth,
                }
            )
    return rows


# ------------------------------------------------------------------------------------------ markdown
def _yes(ok: bool | None) -> str:
    return "–" if ok is None else ("✅ met" if ok else "❌ not met")


def _seeds_text(estimator: str, meta: Mapping[str, Any]) -> str:
    tuned = dict(meta.get("tuning_seeds") or {}).get(estimator)
    seed = meta.get("seed")
    if tuned is None:
        return f"Emulator study seed of this run: {seed}; the seeds {estimator} was tuned on are not stated."
    tuned_s = ", ".join(str(s) for s in tuned)
    if seed is None:
        kind = "the run's seed is not stated"
    elif int(seed) in {int(s) for s in tuned}:
        kind = "**this run uses a tuning seed: the numbers below are in-sample**"
    else:
        kind = "**this run's seed was not used for tuning: the numbers below are an evaluation**"
    return (
        f"{estimator} was developed and tuned on emulator study seed(s) {tuned_s}; this run uses study "
        f"seed {seed} ({kind})."
    )


def section(
    stats_by_model: Mapping[str, StudyStats],
    observations: pd.DataFrame,
    extras: Iterable[str],
    meta: Mapping[str, Any],
    diagnostics: pd.DataFrame | None = None,
) -> list[str]:
    """Markdown: each non-paper observer against the paper's three (acceptance, lag, four-group
    Kruskal-Wallis / Dunn, where its error comes from)."""
    lines: list[str] = []
    for est in extras:
        lines += [f"## {est} against the paper's three (not in the paper)", ""]
        lines += [_seeds_text(est, meta), ""]
        lines += [
            f"Acceptance (issue #14, interaction model): median NRMSE ≤ {RATIO_TARGET_DEFAULT:g} × the best "
            f"of {'/'.join(paper_estimators())} in every condition and ≤ {RATIO_TARGET[(1, 'passive')]:g} × "
            f"in Exp 1 sine passive and resistive; median |lag| ≤ {LAG_TARGET_S * 1e3:g} ms in every "
            "condition. The active model is shown for information.",
            "",
        ]
        for model, st in stats_by_model.items():
            vs = verdicts(st, observations, est)
            rows = [
                [
                    condition_label(v.experiment, v.trajectory, v.mode),
                    _f(v.median, 3),
                    f"{v.best} {_f(v.best_median, 3)}",
                    _f(v.ratio, 2),
                    f"≤ {v.ratio_target:g}",
                    _yes(v.nrmse_met),
                    _f(v.median_lag_s, 3),
                    _f(v.median_abs_lag_s, 3),
                    _yes(v.lag_met),
                ]
                for v in vs
            ]
            n_met = sum(bool(v.nrmse_met) for v in vs) + sum(bool(v.lag_met) for v in vs)
            lines += [f"### {model} model", ""]
            lines += _table(
                [
                    "condition",
                    f"{est} median NRMSE",
                    "best of the paper's (median)",
                    "ratio",
                    "target",
                    "NRMSE",
                    "median lag (s)",
                    "median |lag| (s)",
                    "lag",
                ],
                rows,
            )
            lines += ["", f"{n_met} of {2 * len(vs)} targets met on the {model} model.", ""]
            kw, dn = st.kruskal_all, st.dunn_all
            if kw is not None and dn is not None:
                lines += [
                    f"Kruskal–Wallis over {len(kw.n_per_group)} groups "
                    f"({', '.join(kw.n_per_group)}): H = {_f(kw.H, 3)}, df = {kw.dof}, p = {_p(kw.p)}, "
                    f"N = {kw.n_total}. Dunn's test, p adjusted by {dn.p_adjust}:",
                    "",
                ]
                lines += _table(
                    ["pair", "Δ mean rank", "z", "p adj", "significant"],
                    [
                        [
                            f"{p.a} vs {p.b}",
                            _f(p.mean_rank_diff, 2),
                            _f(p.z, 3),
                            _p(p.p_adj),
                            "–" if p.significant is None else ("yes" if p.significant else "no"),
                        ]
                        for p in dn.pairs
                        if est in (p.a, p.b)
                    ],
                )
                lines += [f"- note: {n}" for n in kw.notes + dn.notes]
                lines.append("")
        if diagnostics is not None and not diagnostics.empty:
            lines += _why_lines(diagnostics, est)
    return lines


def _why_lines(diag: pd.DataFrame, est: str) -> list[str]:
    d = diag.loc[diag["model"] == "interaction"]
    rows = []
    for exp, traj, mode in CONDITIONS:
        c = d.loc[(d["experiment"] == exp) & (d["mode"] == mode)]
        if c.empty:
            continue
        ours = c.loc[c["estimator"] == est]
        paper = c.loc[c["estimator"].isin(paper_estimators())]
        rows.append(
            [
                condition_label(exp, traj, mode),
                _f(float(np.median(c["load_cell_floor_nrmse"])), 3),
                _f(float(np.median(ours["stick_time_share"])), 3) if len(ours) else "–",
                _f(float(np.median(ours["stick_error_share"])), 3) if len(ours) else "–",
                _f(float(np.median(paper["stick_error_share"])), 3) if len(paper) else "–",
                _f(float(np.median(ours["nrmse_vs_true_tau_int"])), 3) if len(ours) else "–",
            ]
        )
    if not rows:
        return []
    out = [
        f"Where the {est}'s error comes from (interaction model, medians over users): the load cell's "
        "own NRMSE against the true interaction torque (a floor for any estimate scored against the "
        "load cell), the time share of Eq. 4's stick band, the share of the squared error that falls "
        "in it, and the estimate's NRMSE against the true interaction torque.",
        "",
    ]
    out += _table(
        [
            "condition",
            "load-cell floor",
            "stick time share",
            f"{est} error share in stick",
            "paper observers' error share in stick",
            f"{est} NRMSE vs true τ_int",
        ],
        rows,
    )
    return out + [""]
