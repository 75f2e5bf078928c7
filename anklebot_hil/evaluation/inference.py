"""Significance tests of the study (paper Sec. 3.3): Shapiro–Wilk, the two ANOVAs, Kruskal–Wallis
and Dunn, each on one ``model`` of the tidy frame (:mod:`.stats`).

Pure functions: they never raise on degenerate data (constant groups, NaN, missing cells) but return
NaN statistics and say why in ``notes``. Departures from the paper are listed in :mod:`.stats`.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from .stats import (
    ALPHA,
    CONDITIONS,
    MODES,
    TRAJECTORIES,
    _finite_or_nan,
    _is_constant,
    _model_rows,
    _tested,
    clean_observations,
    estimators,
    paper_estimators,
)


@dataclass(frozen=True)
class ShapiroResult:
    """Shapiro–Wilk test of one estimator × condition group."""

    model: str
    estimator: str
    experiment: int
    trajectory: str
    mode: str
    n: int
    W: float
    p: float
    note: str = ""

    @property
    def normal(self) -> bool | None:
        """True if normality is not rejected at ``ALPHA``; None if untestable."""
        return None if math.isnan(self.p) else self.p >= ALPHA


def shapiro_by_group(df: pd.DataFrame, model: str) -> list[ShapiroResult]:
    """Shapiro–Wilk (scipy.stats.shapiro) per estimator × condition; n < 3 or constant → NaN + note.
    The paper's estimators always, the others of the bank when the data has them."""
    from scipy import stats as ss

    clean, _ = clean_observations(df)
    sub = _model_rows(clean, model)
    out: list[ShapiroResult] = []
    for exp, traj, mode in CONDITIONS:
        for est in _tested(sub):
            sel = (
                (sub["experiment"] == exp)
                & (sub["trajectory"] == traj)
                & (sub["mode"] == mode)
                & (sub["estimator"] == est)
            )
            v = sub.loc[sel, "nrmse"].to_numpy(dtype=float)
            note = ""
            W = p = math.nan
            if v.size < 3:
                note = f"n = {v.size} < 3: not testable"
            elif _is_constant(v):
                note = "constant group: not testable"
            else:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    res = ss.shapiro(v)
                W, p = _finite_or_nan(res.statistic), _finite_or_nan(res.pvalue)
            out.append(ShapiroResult(model, est, exp, traj, mode, int(v.size), W, p, note))
    return out


# ---------------------------------------------------------------------------------------------
# ANOVA (Sec. 3.3.1, Table 3)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EffectTest:
    """F test of one ANOVA term."""

    effect: str
    F: float
    df_num: float
    df_den: float
    p: float

    @property
    def significant(self) -> bool | None:
        return None if math.isnan(self.p) else self.p < ALPHA


def _nan_effect(name: str) -> EffectTest:
    return EffectTest(name, math.nan, math.nan, math.nan, math.nan)


class _Effects:
    """An ANOVA result's terms by name (the dataclasses below hold ``effects``)."""

    effects: dict[str, EffectTest]

    def effect(self, name: str) -> EffectTest:
        """The term ``name`` (e.g. "mode", "mode:estimator"); NaN when not estimated."""
        return self.effects.get(name, _nan_effect(name))

    @property
    def mode(self) -> EffectTest:
        return self.effect("mode")


@dataclass
class RMAnovaResult(_Effects):
    """Repeated-measures ANOVA on Experiment 1: subject = user, within = [mode, estimator]."""

    model: str
    n_subjects: int
    effects: dict[str, EffectTest]
    notes: list[str] = field(default_factory=list)

    @property
    def interaction(self) -> EffectTest:
        return self.effect("mode:estimator")


def rm_anova_mode(df: pd.DataFrame, model: str) -> RMAnovaResult:
    """Repeated-measures ANOVA of NRMSE on mode × estimator, Experiment 1 only (Sec. 3.3.1).

    statsmodels ``AnovaRM(depvar="nrmse", subject="user", within=["mode", "estimator"])``; the
    paper reports the mode main effect (F = 20.135) and the mode × estimator interaction
    (F = 2.3032). Duplicate cells are averaged; users without the full 3 × 3 design are dropped.
    The paper's three estimators only (:func:`.stats.paper_estimators`), as its design.
    """
    from statsmodels.stats.anova import AnovaRM

    clean, notes = clean_observations(df)
    sub = _model_rows(clean, model)
    sub = sub.loc[
        (sub["experiment"] == 1) & sub["mode"].isin(MODES) & sub["estimator"].isin(paper_estimators())
    ]
    names = ("mode", "estimator", "mode:estimator")
    empty = {n: _nan_effect(n) for n in names}
    if sub.empty:
        return RMAnovaResult(model, 0, empty, notes + ["no Experiment 1 observations"])
    cells = sub.groupby(["user", "mode", "estimator"], as_index=False)["nrmse"].agg(["mean", "size"])
    if (cells["size"] > 1).any():
        notes.append("duplicate user × mode × estimator cells averaged")
    cells = cells.rename(columns={"mean": "nrmse"})
    levels_m = sorted(set(cells["mode"]))
    levels_e = sorted(set(cells["estimator"]))
    if len(levels_m) < 2 or len(levels_e) < 1:
        return RMAnovaResult(model, 0, empty, notes + ["fewer than two modes in Experiment 1"])
    full = len(levels_m) * len(levels_e)
    per_user = cells.groupby("user")["nrmse"].size()
    complete = per_user.index[per_user == full]
    dropped = sorted(set(per_user.index) - set(complete))
    if dropped:
        notes.append(f"users with an incomplete mode × estimator design dropped: {dropped}")
    cells = cells.loc[cells["user"].isin(complete)]
    n_subj = int(len(complete))
    if n_subj < 2:
        return RMAnovaResult(model, n_subj, empty, notes + ["fewer than two complete subjects"])
    y = cells["nrmse"].to_numpy(dtype=float)
    if _is_constant(y):
        return RMAnovaResult(model, n_subj, empty, notes + ["constant NRMSE: F undefined"])
    within = ["mode", "estimator"] if len(levels_e) > 1 else ["mode"]
    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            table = AnovaRM(cells, "nrmse", "user", within=within).fit().anova_table
    except Exception as exc:  # statsmodels raises ValueError/LinAlgError on odd designs
        return RMAnovaResult(model, n_subj, empty, notes + [f"AnovaRM failed: {exc}"])
    effects: dict[str, EffectTest] = {}
    for name in names:
        if name not in table.index:
            effects[name] = _nan_effect(name)
            continue
        row = table.loc[name]
        F = _finite_or_nan(row["F Value"])
        p = _finite_or_nan(row["Pr > F"])
        if not math.isnan(F) and F < 0:  # numerical noise when an error term is ~0
            notes.append(f"{name}: negative F (error term ~ 0) set to NaN")
            F = p = math.nan
        effects[name] = EffectTest(name, F, _finite_or_nan(row["Num DF"]), _finite_or_nan(row["Den DF"]), p)
    return RMAnovaResult(model, n_subj, effects, notes)


@dataclass
class TwoWayAnovaResult(_Effects):
    """Two-way ANOVA mode × trajectory (no cooperative) for one estimator (Table 3)."""

    model: str
    estimator: str
    n: int
    effects: dict[str, EffectTest]
    residual_shapiro_p: float = math.nan
    notes: list[str] = field(default_factory=list)

    @property
    def trajectory(self) -> EffectTest:
        return self.effect("trajectory")

    @property
    def interaction(self) -> EffectTest:
        return self.effect("mode:trajectory")


def two_way_anova(df: pd.DataFrame, model: str, estimator: str) -> TwoWayAnovaResult:
    """``ols("nrmse ~ C(mode) * C(trajectory)")`` + ``anova_lm(typ=2)``, passive/resistive only.

    Treatment groups passive–sine, passive–gait, resistive–sine, resistive–gait (Sec. 3.3.1); the
    cooperative mode is excluded because it exists only for the sine trajectory. Also reports the
    Shapiro–Wilk p of the model residuals.
    """
    import statsmodels.formula.api as smf
    from scipy import stats as ss
    from statsmodels.stats.anova import anova_lm

    clean, notes = clean_observations(df)
    sub = _model_rows(clean, model)
    sub = sub.loc[
        (sub["estimator"] == estimator)
        & sub["mode"].isin(("passive", "resistive"))
        & sub["trajectory"].isin(TRAJECTORIES)
    ]
    names = ("mode", "trajectory", "mode:trajectory")
    empty = {n: _nan_effect(n) for n in names}
    n = int(len(sub))
    cells = sub.groupby(["mode", "trajectory"])["nrmse"].size()
    if len(cells) < 4:
        return TwoWayAnovaResult(model, estimator, n, empty, notes=notes + ["fewer than 4 treatment groups"])
    if n - 4 < 1:
        return TwoWayAnovaResult(model, estimator, n, empty, notes=notes + ["no residual degrees of freedom"])
    if cells.nunique() > 1:
        notes.append(f"unbalanced groups {dict(cells)}; type-2 sums of squares used")
    y = sub["nrmse"].to_numpy(dtype=float)
    if _is_constant(y):
        return TwoWayAnovaResult(model, estimator, n, empty, notes=notes + ["constant NRMSE: F undefined"])
    data = sub.rename(columns={"mode": "op_mode"})
    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            fit = smf.ols("nrmse ~ C(op_mode) * C(trajectory)", data=data).fit()
            table = anova_lm(fit, typ=2)
    except Exception as exc:
        return TwoWayAnovaResult(model, estimator, n, empty, notes=notes + [f"anova_lm failed: {exc}"])
    df_res = _finite_or_nan(table.loc["Residual", "df"])
    terms = {
        "mode": "C(op_mode)",
        "trajectory": "C(trajectory)",
        "mode:trajectory": "C(op_mode):C(trajectory)",
    }
    effects = {}
    for name, term in terms.items():
        if term not in table.index:
            effects[name] = _nan_effect(name)
            continue
        effects[name] = EffectTest(
            name,
            _finite_or_nan(table.loc[term, "F"]),
            _finite_or_nan(table.loc[term, "df"]),
            df_res,
            _finite_or_nan(table.loc[term, "PR(>F)"]),
        )
    if float(table.loc["Residual", "sum_sq"]) <= 1e-24:
        notes.append("residual sum of squares ~ 0: F values are not meaningful")
    resid = np.asarray(fit.resid, dtype=float)
    sw_p = math.nan
    if resid.size >= 3 and not _is_constant(resid):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sw_p = _finite_or_nan(ss.shapiro(resid).pvalue)
    return TwoWayAnovaResult(model, estimator, n, effects, sw_p, notes)


# ---------------------------------------------------------------------------------------------
# Kruskal–Wallis and Dunn (Sec. 3.3.2, Eq. 17, Table 4)
# ---------------------------------------------------------------------------------------------


@dataclass
class KruskalResult:
    """Kruskal–Wallis H test across estimators over all observations of one model."""

    model: str
    H: float
    dof: int
    p: float
    n_total: int
    n_per_group: dict[str, int]
    notes: list[str] = field(default_factory=list)

    @property
    def significant(self) -> bool | None:
        return None if math.isnan(self.p) else self.p < ALPHA


def _groups(
    df: pd.DataFrame, model: str, among: Iterable[str] | None = None
) -> tuple[dict[str, np.ndarray], list[str]]:
    clean, notes = clean_observations(df)
    sub = _model_rows(clean, model)
    groups = {
        e: sub.loc[sub["estimator"] == e, "nrmse"].to_numpy(dtype=float)
        for e in (estimators() if among is None else tuple(among))
        if (sub["estimator"] == e).any()
    }
    return groups, notes


def kruskal_estimators(df: pd.DataFrame, model: str, among: Iterable[str] | None = None) -> KruskalResult:
    """scipy.stats.kruskal over the estimator groups (paper: N = 90, H = 12.13, p = 0.0023).
    ``among``: these estimators' groups only (default: every estimator of the bank)."""
    from scipy import stats as ss

    groups, notes = _groups(df, model, among)
    n_per = {k: int(v.size) for k, v in groups.items()}
    n_tot = int(sum(n_per.values()))
    if len(groups) < 2:
        return KruskalResult(
            model, math.nan, 0, math.nan, n_tot, n_per, notes + ["fewer than two estimators"]
        )
    allv = np.concatenate(list(groups.values()))
    if _is_constant(allv):
        return KruskalResult(
            model, math.nan, len(groups) - 1, math.nan, n_tot, n_per, notes + ["all NRMSE equal: H undefined"]
        )
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        res = ss.kruskal(*groups.values())
    return KruskalResult(
        model, _finite_or_nan(res.statistic), len(groups) - 1, _finite_or_nan(res.pvalue), n_tot, n_per, notes
    )


@dataclass(frozen=True)
class DunnPair:
    """One pairwise Dunn comparison; ``z`` is the paper's Q statistic (Table 4)."""

    a: str
    b: str
    mean_rank_diff: float
    z: float
    p_raw: float
    p_adj: float
    significant: bool | None


@dataclass
class DunnResult:
    """Dunn's post hoc test across estimators (scikit_posthocs.posthoc_dunn)."""

    model: str
    p_adjust: str
    alpha: float
    n: dict[str, int]
    rank_sums: dict[str, float]
    mean_ranks: dict[str, float]
    pairs: list[DunnPair]
    notes: list[str] = field(default_factory=list)

    def pair(self, a: str, b: str) -> DunnPair | None:
        for p in self.pairs:
            if {p.a, p.b} == {a, b}:
                return p
        return None

    @property
    def significant_pairs(self) -> set[frozenset[str]]:
        return {frozenset((p.a, p.b)) for p in self.pairs if p.significant}


def dunn_estimators(
    df: pd.DataFrame,
    model: str,
    p_adjust: str = "bonferroni",
    alpha: float = ALPHA,
    among: Iterable[str] | None = None,
) -> DunnResult:
    """Dunn's test (tie-corrected, Glantz 2012) with ``p_adjust`` over every estimator pair.

    Ranks are over all observations of the model (as in Table 4: rank sums and mean ranks per
    group). ``z`` is recomputed with the same formula as scikit-posthocs so it can be compared with
    the paper's Q values; p values come from ``posthoc_dunn``.
    """
    import scikit_posthocs as sp
    from scipy import stats as ss

    groups, notes = _groups(df, model, among)
    n = {k: int(v.size) for k, v in groups.items()}
    if len(groups) < 2:
        return DunnResult(model, p_adjust, alpha, n, {}, {}, [], notes + ["fewer than two estimators"])
    labels = np.concatenate([[k] * v.size for k, v in groups.items()])
    values = np.concatenate(list(groups.values()))
    ranks = ss.rankdata(values)
    rank_sums = {k: float(ranks[labels == k].sum()) for k in groups}
    mean_ranks = {k: rank_sums[k] / n[k] for k in groups}
    N = values.size
    _, counts = np.unique(ranks, return_counts=True)
    ties = float(np.sum(counts.astype(float) ** 3 - counts)) / (12.0 * (N - 1)) if N > 1 else 0.0
    var_base = N * (N + 1) / 12.0 - ties
    constant = _is_constant(values)
    if constant:
        notes.append("all NRMSE equal: Dunn z undefined")
    frame = pd.DataFrame({"nrmse": values, "estimator": labels})
    p_raw_tab = p_adj_tab = None
    if not constant:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore")
            p_raw_tab = sp.posthoc_dunn(frame, val_col="nrmse", group_col="estimator")
            p_adj_tab = sp.posthoc_dunn(frame, val_col="nrmse", group_col="estimator", p_adjust=p_adjust)
    keys = list(groups)
    pairs: list[DunnPair] = []
    for i, a in enumerate(keys):
        for b in keys[i + 1 :]:
            diff = mean_ranks[a] - mean_ranks[b]
            if constant or var_base <= 0:
                pairs.append(DunnPair(a, b, diff, math.nan, math.nan, math.nan, None))
                continue
            z = abs(diff) / math.sqrt(var_base * (1.0 / n[a] + 1.0 / n[b]))
            pr = _finite_or_nan(p_raw_tab.loc[a, b])  # type: ignore[union-attr]
            pa = _finite_or_nan(p_adj_tab.loc[a, b])  # type: ignore[union-attr]
            pairs.append(DunnPair(a, b, diff, z, pr, pa, None if math.isnan(pa) else pa < alpha))
    return DunnResult(model, p_adjust, alpha, n, rank_sums, mean_ranks, pairs, notes)
