"""Study statistics over the tidy NRMSE frame (paper Sec. 3.3).

Pure functions: no files, no plotting. Input is the tidy observation frame produced by the study
runner, one row per (user, experiment, mode, estimator, model) with columns ``REQUIRED_COLUMNS``.
Every function works on one ``model`` ("interaction": reference = load cell; "active": reference =
true active torque, emulator only) and never raises on degenerate data (constant groups, NaN,
missing cells): it returns NaN statistics and says why in ``notes``.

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
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, field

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


# ---------------------------------------------------------------------------------------------
# Normality (Sec. 3.3.1)
# ---------------------------------------------------------------------------------------------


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


@dataclass
class RMAnovaResult:
    """Repeated-measures ANOVA on Experiment 1: subject = user, within = [mode, estimator]."""

    model: str
    n_subjects: int
    effects: dict[str, EffectTest]
    notes: list[str] = field(default_factory=list)

    @property
    def mode(self) -> EffectTest:
        return self.effects.get("mode", _nan_effect("mode"))

    @property
    def interaction(self) -> EffectTest:
        return self.effects.get("mode:estimator", _nan_effect("mode:estimator"))


def rm_anova_mode(df: pd.DataFrame, model: str) -> RMAnovaResult:
    """Repeated-measures ANOVA of NRMSE on mode × estimator, Experiment 1 only (Sec. 3.3.1).

    statsmodels ``AnovaRM(depvar="nrmse", subject="user", within=["mode", "estimator"])``; the
    paper reports the mode main effect (F = 20.135) and the mode × estimator interaction
    (F = 2.3032). Duplicate cells are averaged; users without the full 3 × 3 design are dropped.
    The paper's three estimators only (:func:`paper_estimators`), as its design.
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
class TwoWayAnovaResult:
    """Two-way ANOVA mode × trajectory (no cooperative) for one estimator (Table 3)."""

    model: str
    estimator: str
    n: int
    effects: dict[str, EffectTest]
    residual_shapiro_p: float = math.nan
    notes: list[str] = field(default_factory=list)

    @property
    def mode(self) -> EffectTest:
        return self.effects.get("mode", _nan_effect("mode"))

    @property
    def trajectory(self) -> EffectTest:
        return self.effects.get("trajectory", _nan_effect("trajectory"))

    @property
    def interaction(self) -> EffectTest:
        return self.effects.get("mode:trajectory", _nan_effect("mode:trajectory"))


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


# ---------------------------------------------------------------------------------------------
# Everything for one model
# ---------------------------------------------------------------------------------------------


@dataclass
class StudyStats:
    """All statistics of Sec. 3.3 for one model."""

    model: str
    n_observations: int
    summary: pd.DataFrame
    lags: pd.DataFrame
    shapiro: list[ShapiroResult]
    rm_anova: RMAnovaResult
    two_way: dict[str, TwoWayAnovaResult]
    kruskal: KruskalResult  # the paper's three groups (Sec. 3.3.2)
    dunn: DunnResult
    notes: list[str] = field(default_factory=list)
    #: every estimator of the bank (four groups with the SAKF); None when the bank has only the paper's
    kruskal_all: KruskalResult | None = None
    dunn_all: DunnResult | None = None


def analyze(df: pd.DataFrame, model: str, p_adjust: str = "bonferroni") -> StudyStats:
    """Run every test of Sec. 3.3 on one model's observations."""
    clean, notes = clean_observations(df)
    sub = _model_rows(clean, model)
    paper = paper_estimators()
    extra = bool(extra_estimators())
    return StudyStats(
        model=model,
        n_observations=int(len(sub)),
        summary=_summarize(clean, "nrmse", model),
        lags=_summarize(clean, "lag_s", model),
        shapiro=shapiro_by_group(clean, model),
        rm_anova=rm_anova_mode(clean, model),
        two_way={e: two_way_anova(clean, model, e) for e in _tested(sub)},
        kruskal=kruskal_estimators(clean, model, among=paper),
        dunn=dunn_estimators(clean, model, p_adjust=p_adjust, among=paper),
        notes=notes,
        kruskal_all=kruskal_estimators(clean, model) if extra else None,
        dunn_all=dunn_estimators(clean, model, p_adjust=p_adjust) if extra else None,
    )


def analyze_all(
    df: pd.DataFrame, models: Iterable[str] | None = None, p_adjust: str = "bonferroni"
) -> dict[str, StudyStats]:
    """:func:`analyze` for every model present (interaction first, then active)."""
    clean, _ = clean_observations(df)
    present = set(clean["model"])
    order = list(models) if models is not None else [m for m in MODELS if m in present]
    return {m: analyze(clean, m, p_adjust=p_adjust) for m in order}


# ---------------------------------------------------------------------------------------------
# Synthetic data (tests, demos, the report's self-check) — not a model of the emulator
# ---------------------------------------------------------------------------------------------

#: Default cell means (experiment, mode) -> {estimator: NRMSE}, loosely shaped like Figs. 6 and 9.
SYNTHETIC_BASE: dict[tuple[int, str], dict[str, float]] = {
    (1, "passive"): {"KF": 0.18, "GMO": 0.21, "KF-M": 0.30},
    (1, "resistive"): {"KF": 0.32, "GMO": 0.31, "KF-M": 0.42},
    (1, "cooperative"): {"KF": 0.19, "GMO": 0.21, "KF-M": 0.31},
    (2, "passive"): {"KF": 0.38, "GMO": 0.40, "KF-M": 0.48},
    (3, "resistive"): {"KF": 0.50, "GMO": 0.45, "KF-M": 0.60},
}
SYNTHETIC_LAG_S: dict[str, float] = {"KF": 0.03, "GMO": 0.12, "KF-M": 1.0}


def synthetic_observations(
    seed: int = 0,
    n_users: int = 6,
    base: dict[tuple[int, str], dict[str, float]] | None = None,
    noise_sd: float = 0.03,
    user_sd: float = 0.02,
    lag_s: dict[str, float] | None = None,
    models: Iterable[str] = MODELS,
) -> pd.DataFrame:
    """Seeded tidy frame with ``REQUIRED_COLUMNS``: base + user effect + noise (cooperative: half).

    For tests and demonstrations only; the users are synthetic and the numbers are not the
    emulator's.
    """
    rng = np.random.default_rng(seed)
    base = SYNTHETIC_BASE if base is None else base
    lag_s = SYNTHETIC_LAG_S if lag_s is None else lag_s
    rows = []
    for model in models:
        user_eff = rng.normal(0.0, user_sd, size=n_users)
        for exp, traj, mode in CONDITIONS:
            if (exp, mode) not in base:
                continue
            scale = 0.5 if mode == "cooperative" else 1.0
            for est, mu in base[(exp, mode)].items():
                for u in range(n_users):
                    y = mu + user_eff[u] + rng.normal(0.0, noise_sd * scale)
                    lag_mu = lag_s.get(est, 0.0) * (1.0 if traj == "sine" else 0.6)
                    rows.append(
                        {
                            "user": u + 1,
                            "experiment": exp,
                            "trajectory": traj,
                            "mode": mode,
                            "estimator": est,
                            "model": model,
                            "nrmse": max(1e-4, float(y)),
                            "lag_s": float(lag_mu + rng.normal(0.0, 0.03)),
                        }
                    )
    return pd.DataFrame(rows, columns=list(REQUIRED_COLUMNS))
