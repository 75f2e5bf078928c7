"""Study report: ``report.md`` + PNG figures + ``stats.json`` from the tidy NRMSE frame.

Every number we compute is printed next to the paper's (``paper_values``), and the list of what
reproduces is computed from the data by :func:`reproduction_checks` (criteria stated in the
report), never written as fixed prose.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from concurrent.futures import Executor, Future
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from . import new_observers
from . import paper_values as pv
from .markdown import _cell, _f, _med, _p, _table
from .stats import (
    ALPHA,
    CONDITIONS,
    clean_observations,
    condition_label,
    estimators,
    extra_estimators,
    paper_estimators,
    ranking_by_median,
)
from .study_stats import StudyStats, analyze_all

REPRODUCES = "reproduces"
DOES_NOT = "does not reproduce"
UNTESTABLE = "not testable"
#: Our tolerance for calling a median NRMSE "the paper's value" (relative; our choice).
NUMERIC_REL_TOL = 0.25


#: Sessions (users) per group (one model x experiment x mode x estimator) each statistic needs.
STAT_MIN_N: tuple[tuple[str, int], ...] = (
    ("medians, IQR and the comparison with the paper (what reproduces)", 3),
    ("Shapiro–Wilk normality per group", 3),
    ("repeated-measures ANOVA, Experiment 1 (users with all three modes)", 3),
    ("two-way ANOVA mode × trajectory (per cell)", 2),
    ("Kruskal–Wallis and Dunn across estimators (per estimator)", 5),
)
#: Below this many sessions per group the report gives the per-session metrics, not the statistics.
REPORT_MIN_N = 3


@dataclass(frozen=True)
class Check:
    """One paper claim tested against our data."""

    claim: str
    source: str
    ours: str
    status: str


# ---------------------------------------------------------------------------------------------
# Formatting helpers
# ---------------------------------------------------------------------------------------------


def _F(x: float | None) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return f"{x:.4g}"


def _paper_p(s: pv.PaperStat | None) -> str:
    return "n/a" if s is None else s.p_text


def _paper_F(s: pv.PaperStat | None) -> str:
    return "n/a" if s is None or s.stat is None else f"{s.stat:g}"


def _status(ok: bool | None) -> str:
    return UNTESTABLE if ok is None else (REPRODUCES if ok else DOES_NOT)


def sessions_per_group(clean: pd.DataFrame) -> pd.Series:
    """Distinct users per (experiment, mode): the N of every estimator's group in that condition."""
    if clean.empty:
        return pd.Series(dtype=int)
    return clean.groupby(["experiment", "mode"])["user"].nunique()


def per_session_table(clean: pd.DataFrame) -> list[str]:
    """Markdown: one row per session x mode x estimator, NRMSE and lag per model."""
    wide = clean.pivot_table(
        index=["user", "experiment", "mode", "estimator"], columns="model", values=["nrmse", "lag_s"]
    )
    models = sorted(clean["model"].unique())
    header = ["user", "exp", "mode", "estimator"]
    header += [f"NRMSE {m}" for m in models] + [f"lag {m} (s)" for m in models]
    rows = []
    for (u, e, mode, est), r in wide.iterrows():
        cells = [_f(r.get(("nrmse", m)), 3) for m in models]
        cells += [
            f"{r.get(('lag_s', m)):+.3f}" if np.isfinite(r.get(("lag_s", m), np.nan)) else "–" for m in models
        ]
        rows.append([str(u), str(e), str(mode), str(est), *cells])
    return _table(header, rows)


def too_few_sessions(clean: pd.DataFrame) -> list[str] | None:
    """None when every condition has :data:`REPORT_MIN_N` sessions; else markdown lines: the N per
    condition, which statistics need more, and the per-session metrics (nothing "does not reproduce"
    on N = 1)."""
    per = sessions_per_group(clean)
    n = int(per.min()) if len(per) else 0
    if n >= REPORT_MIN_N:
        return None
    conds = ", ".join(f"Experiment {e} {m}: N = {k}" for (e, m), k in per.items()) or "no observations"
    lines = [
        f"**Too few sessions for the statistics**: {conds} (N = distinct users per experiment × mode, "
        "the size of every estimator's group). The per-session metrics are below; no statistic is "
        "computed and nothing is compared with the paper.",
        "",
    ]
    lines += _table(
        ["statistic", "needs N per group", "have", "status"],
        [[name, str(need), str(n), "needs more" if n < need else "enough"] for name, need in STAT_MIN_N],
    )
    return lines + ["", "### Per-session metrics (NRMSE, Eq. 16; lag)", "", *per_session_table(clean)]


def _peq(p: float | None) -> str:
    """``p = 0.0123`` or ``p < 0.0001``."""
    text = _p(p)
    return f"p {text}" if text.startswith("<") else f"p = {text}"


def _all_true(flags: list[bool | None]) -> bool | None:
    if not flags or any(f is None for f in flags):
        return None
    return all(flags)


def _lt(a: float, b: float) -> bool | None:
    return None if (math.isnan(a) or math.isnan(b)) else a < b


# ---------------------------------------------------------------------------------------------
# What reproduces (computed)
# ---------------------------------------------------------------------------------------------


def _kfm_lag_check(df: pd.DataFrame, model: str) -> list[Check]:
    sub = df.loc[(df["model"] == model) & (df["experiment"] == 1)]
    lag = {
        e: np.abs(sub.loc[sub["estimator"] == e, "lag_s"].to_numpy(dtype=float)) for e in paper_estimators()
    }
    lag = {e: v[np.isfinite(v)] for e, v in lag.items()}
    kfm = lag["KF-M"]
    tol = pv.KFM_LAG_TOLERANCE_S
    checks = []
    if kfm.size == 0:
        checks.append(
            Check("KF-M lag ≈ 1 s in the sine tests", pv.KFM_LAG_S.source, "no lag data", UNTESTABLE)
        )
    else:
        med = float(np.median(kfm))
        signed = sub.loc[sub["estimator"] == "KF-M", "lag_s"].to_numpy(dtype=float)
        signed = signed[np.isfinite(signed)]
        within = float(np.mean(np.abs(kfm - pv.KFM_LAG_S.value) <= tol))
        ok = abs(med - pv.KFM_LAG_S.value) <= tol and within > 0.5
        sign = "estimate lags" if np.median(signed) > 0 else "estimate leads"
        checks.append(
            Check(
                f"KF-M lag ≈ 1 s in Exp 1 (criterion: median |lag| within ±{tol:g} s of 1 s and "
                "more than half of the observations within it)",
                pv.KFM_LAG_S.source,
                f"median |lag| {med:.3f} s ({sign}); {within:.0%} of {kfm.size} within ±{tol:g} s",
                _status(ok),
            )
        )
    others = [float(np.median(lag[e])) for e in ("KF", "GMO") if lag[e].size]
    if kfm.size and others:
        ratio = float(np.median(kfm)) / max(max(others), 1e-9)
        checks.append(
            Check(
                "KF-M lag much larger than KF and GMO lags (criterion: median |lag| > 2 × the larger)",
                "Sec. 4",
                f"KF-M {np.median(kfm):.3f} s vs max(KF, GMO) {max(others):.3f} s (× {ratio:.1f})",
                _status(ratio > 2.0),
            )
        )
    return checks


def reproduction_checks(st: StudyStats, observations: pd.DataFrame) -> list[Check]:
    """Test each of the paper's claims on one model's statistics; criteria are in the claim text."""
    s = st.summary
    checks: list[Check] = []
    # numeric medians
    for (traj, mode), ref in pv.KF_MEDIAN_NRMSE.items():
        exp = next(e for e, t, m in CONDITIONS if t == traj and m == mode)
        med = _med(s, exp, mode, "KF")
        ok = None if math.isnan(med) else abs(med - ref.value) <= NUMERIC_REL_TOL * ref.value
        checks.append(
            Check(
                f"KF median NRMSE {traj} {mode} = {ref.value:g} (criterion: within ±{NUMERIC_REL_TOL:.0%})",
                ref.source,
                f"{_f(med)} (ratio {_f(med / ref.value, 2)})",
                _status(ok),
            )
        )
    # rankings
    for (exp, mode), (best, src) in pv.EXPECTED_BEST.items():
        r = ranking_by_median(s, st.model, exp, mode, paper_estimators())
        ok = None if len(r) < 2 else r[0] == best
        label = condition_label(exp, next(t for e, t, m in CONDITIONS if e == exp and m == mode), mode)
        checks.append(
            Check(f"{best} best (lowest median) in {label}", src, " < ".join(r) or "–", _status(ok))
        )
    for (exp, mode), (worst, src) in pv.EXPECTED_WORST.items():
        r = ranking_by_median(s, st.model, exp, mode, paper_estimators())
        ok = None if len(r) < 2 else r[-1] == worst
        label = condition_label(exp, next(t for e, t, m in CONDITIONS if e == exp and m == mode), mode)
        checks.append(
            Check(f"{worst} worst (highest median) in {label}", src, " < ".join(r) or "–", _status(ok))
        )
    worst_count, testable = 0, 0
    for exp, _traj, mode in CONDITIONS:
        r = ranking_by_median(s, st.model, exp, mode, paper_estimators())
        if len(r) == len(paper_estimators()):
            testable += 1
            worst_count += r[-1] == "KF-M"
    checks.append(
        Check(
            "KF-M worst in almost all conditions (criterion: worst in all but at most one)",
            pv.KFM_WORST_SOURCE,
            f"KF-M worst in {worst_count} of {testable} conditions",
            _status(None if testable == 0 else worst_count >= testable - 1),
        )
    )
    checks += _kfm_lag_check(observations, st.model)
    # variability and mode / trajectory ordering
    iqr = {
        (e, m): _med(s, 1, m, e, "iqr")
        for e in paper_estimators()
        for m in ("passive", "resistive", "cooperative")
    }
    coop = [
        _all_true(
            [
                _lt(iqr[(e, "cooperative")], iqr[(e, "passive")]),
                _lt(iqr[(e, "cooperative")], iqr[(e, "resistive")]),
            ]
        )
        for e in paper_estimators()
    ]
    checks.append(
        Check(
            "Cooperative less variable: IQR cooperative < passive and < resistive, every estimator",
            "Sec. 3.1, Sec. 4",
            "IQR coop vs passive/resistive: "
            + ", ".join(
                f"{e} {_f(iqr[(e, 'cooperative')], 3)} vs "
                f"{_f(iqr[(e, 'passive')], 3)}/{_f(iqr[(e, 'resistive')], 3)}"
                for e in paper_estimators()
            ),
            _status(_all_true(coop)),
        )
    )
    res_gt_pas = [_lt(_med(s, 1, "passive", e), _med(s, 1, "resistive", e)) for e in paper_estimators()] + [
        _lt(_med(s, 2, "passive", e), _med(s, 3, "resistive", e)) for e in paper_estimators()
    ]
    checks.append(
        Check(
            "Resistive degrades every estimator: median resistive > passive (sine and gait)",
            "Sec. 4",
            f"{sum(bool(x) for x in res_gt_pas)} of {len(res_gt_pas)} estimator × trajectory pairs",
            _status(_all_true(res_gt_pas)),
        )
    )
    coop_lt_res = [_lt(_med(s, 1, "cooperative", e), _med(s, 1, "resistive", e)) for e in paper_estimators()]
    checks.append(
        Check(
            "Cooperative errors lower than resistive (Exp 1 medians, every estimator)",
            "Sec. 4",
            f"{sum(bool(x) for x in coop_lt_res)} of {len(coop_lt_res)} estimators",
            _status(_all_true(coop_lt_res)),
        )
    )
    sine_lt_gait = [_lt(_med(s, 1, "passive", e), _med(s, 2, "passive", e)) for e in paper_estimators()] + [
        _lt(_med(s, 1, "resistive", e), _med(s, 3, "resistive", e)) for e in paper_estimators()
    ]
    checks.append(
        Check(
            "Sine lower than gait for all approaches (medians, passive and resistive)",
            "Sec. 4",
            f"{sum(bool(x) for x in sine_lt_gait)} of {len(sine_lt_gait)} estimator × mode pairs",
            _status(_all_true(sine_lt_gait)),
        )
    )
    # normality
    testable_sw = [r for r in st.shapiro if not math.isnan(r.p)]
    if testable_sw:
        thr = ALPHA / len(testable_sw)
        rejected = [r for r in testable_sw if r.p < thr]
        raw = sum(r.p < ALPHA for r in testable_sw)
        checks.append(
            Check(
                "Groups normally distributed (criterion: no Shapiro–Wilk rejection at 0.05 / #groups)",
                "Sec. 3.3.1",
                f"{len(rejected)} of {len(testable_sw)} rejected (Bonferroni), {raw} at p < 0.05",
                _status(not rejected),
            )
        )
    else:
        checks.append(Check("Groups normally distributed", "Sec. 3.3.1", "no testable group", UNTESTABLE))
    # RM-ANOVA
    rm = st.rm_anova
    checks.append(
        Check(
            "RM-ANOVA (Exp 1): mode effect significant",
            "Sec. 3.3.1",
            f"F = {_F(rm.mode.F)}, {_peq(rm.mode.p)}",
            _status(rm.mode.significant),
        )
    )
    sig = rm.interaction.significant
    checks.append(
        Check(
            "RM-ANOVA (Exp 1): mode × estimator interaction not significant",
            "Sec. 3.3.1",
            f"F = {_F(rm.interaction.F)}, {_peq(rm.interaction.p)}",
            _status(None if sig is None else not sig),
        )
    )
    # two-way ANOVA
    tw = st.two_way
    modes = [None if math.isnan(tw[e].mode.p) else tw[e].mode.p < 0.01 for e in paper_estimators()]
    checks.append(
        Check(
            "Two-way ANOVA: mode significant (p < 0.01) for every estimator",
            "Sec. 3.3.1",
            ", ".join(f"{e}: {_peq(tw[e].mode.p)}" for e in paper_estimators()),
            _status(_all_true(modes)),
        )
    )
    trajs = [tw[e].trajectory.significant for e in ("KF", "GMO")]
    checks.append(
        Check(
            "Two-way ANOVA: trajectory significant for KF and GMO",
            "Sec. 3.3.1",
            ", ".join(f"{e}: {_peq(tw[e].trajectory.p)}" for e in ("KF", "GMO")),
            _status(_all_true(trajs)),
        )
    )
    inter = [
        None if tw[e].interaction.significant is None else not tw[e].interaction.significant
        for e in paper_estimators()
    ]
    checks.append(
        Check(
            "Two-way ANOVA: mode × trajectory interaction not significant for any estimator",
            "Sec. 3.3.1, Table 3",
            ", ".join(f"{e}: {_peq(tw[e].interaction.p)}" for e in paper_estimators()),
            _status(_all_true(inter)),
        )
    )
    # Kruskal–Wallis and Dunn
    kw = st.kruskal
    checks.append(
        Check(
            "Kruskal–Wallis: estimators differ (p < 0.05)",
            pv.KRUSKAL_WALLIS.source,
            f"H = {_F(kw.H)}, {_peq(kw.p)}, N = {kw.n_total}",
            _status(kw.significant),
        )
    )
    for pair, expected in pv.DUNN_SIGNIFICANT.items():
        a, b = sorted(pair, key=paper_estimators().index)
        dp = st.dunn.pair(a, b)
        verb = "differ" if expected else "do not differ"
        if dp is None or dp.significant is None:
            checks.append(Check(f"Dunn: {a} and {b} {verb}", "Sec. 3.3.2, Table 4", "–", UNTESTABLE))
            continue
        checks.append(
            Check(
                f"Dunn: {a} and {b} {verb}",
                "Sec. 3.3.2, Table 4",
                f"z = {dp.z:.3f}, adjusted ({st.dunn.p_adjust}) {_peq(dp.p_adj)}",
                _status(dp.significant == expected),
            )
        )
    return checks


# ---------------------------------------------------------------------------------------------
# Markdown sections
# ---------------------------------------------------------------------------------------------


def _nrmse_section(st: StudyStats) -> list[str]:
    lines = [
        "| condition | estimator | n | median | [Q1, Q3] | IQR | paper median |",
        "|---|---|---|---|---|---|---|",
    ]
    for exp, traj, mode in CONDITIONS:
        for est in estimators():
            c = _cell(st.summary, exp, mode, est)
            ref = pv.KF_MEDIAN_NRMSE.get((traj, mode)) if est == "KF" else None
            paper = f"{ref.value:g} ({ref.source})" if ref else ""
            if c is None:
                lines.append(f"| {condition_label(exp, traj, mode)} | {est} | 0 | – | – | – | {paper} |")
                continue
            lines.append(
                f"| {condition_label(exp, traj, mode)} | {est} | {int(c['n'])} | {_f(c['median'])} | "
                f"[{_f(c['q1'])}, {_f(c['q3'])}] | {_f(c['iqr'])} | {paper} |"
            )
    lines += ["", "Ranking of the paper's three by median NRMSE (best first) and the paper's statement:", ""]
    rows = []
    for exp, traj, mode in CONDITIONS:
        r = ranking_by_median(st.summary, st.model, exp, mode, paper_estimators())
        exp_best = pv.EXPECTED_BEST.get((exp, mode))
        exp_worst = pv.EXPECTED_WORST.get((exp, mode))
        said = []
        if exp_best:
            said.append(f"best {exp_best[0]}")
        if exp_worst:
            said.append(f"worst {exp_worst[0]}")
        rows.append([condition_label(exp, traj, mode), " < ".join(r) or "–", ", ".join(said) or "not stated"])
    lines += _table(["condition", "ours", "paper"], rows)
    return lines


def _lag_section(st: StudyStats) -> list[str]:
    rows = []
    for exp, traj, mode in CONDITIONS:
        for est in estimators():
            c = _cell(st.lags, exp, mode, est)
            paper = (
                f"≈ {pv.KFM_LAG_S.value:g} s ({pv.KFM_LAG_S.source})" if est == "KF-M" and exp == 1 else ""
            )
            if c is None:
                rows.append([condition_label(exp, traj, mode), est, "0", "–", "–", paper])
            else:
                rows.append(
                    [
                        condition_label(exp, traj, mode),
                        est,
                        str(int(c["n"])),
                        _f(c["median"], 3),
                        f"[{_f(c['q1'], 3)}, {_f(c['q3'], 3)}]",
                        paper,
                    ]
                )
    return _table(["condition", "estimator", "n", "median lag (s)", "[Q1, Q3] (s)", "paper"], rows)


def _shapiro_section(st: StudyStats) -> list[str]:
    rows = []
    for r in st.shapiro:
        verdict = "–" if r.normal is None else ("not rejected" if r.normal else "rejected")
        rows.append(
            [
                condition_label(r.experiment, r.trajectory, r.mode),
                r.estimator,
                str(r.n),
                _f(r.W),
                _p(r.p),
                verdict + (f" ({r.note})" if r.note else ""),
            ]
        )
    return _table(["condition", "estimator", "n", "W", "p", "normality at 0.05"], rows)


def _rm_section(st: StudyStats) -> list[str]:
    rm = st.rm_anova
    rows = []
    for name, label in (("mode", "mode"), ("estimator", "estimator"), ("mode:estimator", "mode × estimator")):
        e = rm.effects.get(name)
        ref = pv.RM_ANOVA.get(name)
        if e is None:
            continue
        dof = "–" if math.isnan(e.df_num) else f"({e.df_num:g}, {e.df_den:g})"
        rows.append([label, _F(e.F), dof, _p(e.p), _paper_F(ref), _paper_p(ref)])
    out = [f"Subjects: {rm.n_subjects}; within factors: mode (3 levels) × estimator (3 levels).", ""]
    out += _table(["effect", "F", "df", "p", "paper F", "paper p"], rows)
    out += [f"- note: {n}" for n in rm.notes]
    return out


def _two_way_section(st: StudyStats) -> list[str]:
    rows = []
    for est in st.two_way:
        r = st.two_way[est]
        for name, label in (
            ("mode", "mode"),
            ("trajectory", "trajectory"),
            ("mode:trajectory", "mode × trajectory"),
        ):
            e = r.effects[name]
            ref = pv.TWO_WAY_ANOVA.get((est, name))
            dof = "–" if math.isnan(e.df_num) else f"({e.df_num:g}, {e.df_den:g})"
            rows.append([est, label, _F(e.F), dof, _p(e.p), _paper_F(ref), _paper_p(ref)])
    out = _table(["estimator", "effect", "F", "df", "p", "paper F", "paper p"], rows)
    out.append("")
    out.append(
        "Residual Shapiro–Wilk p: "
        + ", ".join(f"{e} {_p(st.two_way[e].residual_shapiro_p)}" for e in st.two_way)
        + ". n per estimator: "
        + ", ".join(f"{e} {st.two_way[e].n}" for e in st.two_way)
        + "."
    )
    for est in st.two_way:
        out += [f"- note ({est}): {n}" for n in st.two_way[est].notes]
    return out


def _kw_dunn_section(st: StudyStats) -> list[str]:
    kw, dn = st.kruskal, st.dunn
    ref = pv.KRUSKAL_WALLIS
    out = _table(
        ["", "H", "df", "p", "N"],
        [
            ["ours", _F(kw.H), str(kw.dof), _p(kw.p), str(kw.n_total)],
            ["paper", f"{ref.stat:g}", "2", ref.p_text, str(pv.KRUSKAL_N)],
        ],
    )
    out += [f"- note: {n}" for n in kw.notes]
    out += ["", f"Dunn's test, tie-corrected, p adjusted by **{dn.p_adjust}**, α = {dn.alpha:g}:", ""]
    out += _table(
        ["group", "n", "rank sum", "mean rank"],
        [[g, str(dn.n[g]), _f(dn.rank_sums.get(g), 1), _f(dn.mean_ranks.get(g), 2)] for g in dn.n],
    )
    out.append("")
    rows = []
    for p in dn.pairs:
        exp = pv.DUNN_SIGNIFICANT.get(frozenset((p.a, p.b)))
        sig = "–" if p.significant is None else ("yes" if p.significant else "no")
        rows.append(
            [
                f"{p.a} vs {p.b}",
                _f(p.mean_rank_diff, 2),
                _f(p.z, 3),
                _p(p.p_raw),
                _p(p.p_adj),
                sig,
                "n/a" if exp is None else ("yes" if exp else "no"),
            ]
        )
    out += _table(
        ["pair", "Δ mean rank", "z (Q)", "p raw", "p adj", "significant", "paper significant"], rows
    )
    out += [f"- note: {n}" for n in dn.notes]
    return out


def _checks_table(checks: list[Check]) -> list[str]:
    icon = {REPRODUCES: "✅ reproduces", DOES_NOT: "❌ does not reproduce", UNTESTABLE: "– not testable"}
    rows = [[str(i + 1), c.claim, c.source, c.ours, icon[c.status]] for i, c in enumerate(checks)]
    tally = {s: sum(c.status == s for c in checks) for s in (REPRODUCES, DOES_NOT, UNTESTABLE)}
    out = [
        f"**{tally[REPRODUCES]} reproduce, {tally[DOES_NOT]} do not, {tally[UNTESTABLE]} not testable.**",
        "",
    ]
    return out + _table(["#", "paper claim (criterion)", "source", "ours", "status"], rows)


# ---------------------------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------------------------

_MODEL_TITLES = {
    "interaction": "Interaction model (reference = load cell τ_lc)",
    "active": "Active model (reference = true active torque τ_a, emulator only)",
}


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", str(s)).strip("_") or "session"


def _json_default(o: Any) -> Any:
    if isinstance(o, pd.DataFrame):
        return o.to_dict(orient="records")
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


def _nan_to_none(o: Any) -> Any:
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {str(k): _nan_to_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_nan_to_none(v) for v in o]
    return o


def write_report(
    out_dir: str | Path,
    observations_df: pd.DataFrame,
    timeseries_by_session: Mapping[str, pd.DataFrame | Mapping[str, np.ndarray]] | None = None,
    meta: Mapping[str, Any] | None = None,
    diagnostics: pd.DataFrame | None = None,
    executor: Executor | None = None,
) -> Path:
    """Write ``out_dir/report.md``, ``out_dir/figures/*.png`` and ``out_dir/stats.json``.

    ``meta`` keys used: ``drop_initial_s`` (seconds dropped at the start of each mode segment),
    ``synthetic_users`` (default True), ``title``, ``p_adjust`` (default "bonferroni"),
    ``plot_sessions`` (subset of session keys to plot; default all). Every other key is listed in
    the report's run-information table (``seed`` and ``tuning_seeds`` also in the comparison of the
    observers not in the paper). ``diagnostics``: the study's per-session stick-band rows
    (:func:`~anklebot_hil.evaluation.new_observers.stick_diagnostics`). Returns the path of ``report.md``.
    ``executor`` (e.g. the study's worker pool): the figures are drawn there, beside the statistics and
    the text (the same files; half the report's time went to drawing them one after the other).
    """
    from . import figures

    drawing: list[Future] = []

    def draw(fn: Any, *args: Any, path: Path, title: str) -> Path:  # fn returns the path it was given
        if executor is None:
            return fn(*args, path=path, title=title)
        drawing.append(executor.submit(fn, *args, path=path, title=title))
        return path

    out = Path(out_dir)
    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    meta = dict(meta or {})
    ts_map = dict(timeseries_by_session or {})
    p_adjust = str(meta.get("p_adjust", "bonferroni"))
    clean, input_notes = clean_observations(observations_df)
    wanted = meta.get("plot_sessions")
    sessions = [k for k in ts_map if wanted is None or k in set(wanted)]
    ts_figs: list[tuple[str, Path]] = []
    for key in sessions:  # first: they need no statistics
        path = fig_dir / f"timeseries_{_slug(key)}.png"
        title = f"time response: {key}"
        ts_figs.append((str(key), draw(figures.plot_time_response, ts_map[key], path=path, title=title)))
    few = too_few_sessions(clean)
    per_group = sessions_per_group(clean)
    n_min = int(per_group.min()) if len(per_group) else 0
    all_stats = analyze_all(clean, p_adjust=p_adjust) if few is None else {}

    # figures
    fig_paths: dict[str, list[tuple[str, Path]]] = {}
    for model in all_stats:
        fig_paths[model] = [
            (
                "Experiment 1 NRMSE (like Fig. 6)",
                draw(
                    figures.plot_nrmse_boxes,
                    clean,
                    model,
                    (1,),
                    path=fig_dir / f"nrmse_exp1_{model}.png",
                    title=f"Experiment 1 NRMSE, {model} model",
                ),
            ),
            (
                "Experiments 2 and 3 NRMSE (like Fig. 9)",
                draw(
                    figures.plot_nrmse_boxes,
                    clean,
                    model,
                    (2, 3),
                    path=fig_dir / f"nrmse_exp23_{model}.png",
                    title=f"Experiments 2 and 3 NRMSE, {model} model",
                ),
            ),
            (
                "mode × trajectory interaction (like Fig. 10)",
                draw(
                    figures.plot_interaction,
                    clean,
                    model,
                    path=fig_dir / f"interaction_{model}.png",
                    title="",
                ),
            ),
        ]

    # markdown
    drop = meta.get("drop_initial_s")
    drop_text = (
        f"The first **{float(drop):g} s** of every mode segment were dropped before computing NRMSE and lag."
        if drop is not None
        else "**meta did not state how many seconds were dropped at the start of each segment** "
        "(the study default is 2 s; check the run configuration)."
    )
    synthetic = bool(meta.get("synthetic_users", True))
    lines: list[str] = [
        f"# {meta.get('title', 'Ankle-torque disturbance-observer study')}",
        "",
        f"Generated {datetime.now(UTC).strftime('%Y-%m-%d %H:%M:%S')} UTC"
        " by `anklebot_hil.evaluation.report`.",
        "",
        "> " + drop_text,
        ">",
        "> "
        + (
            "The six users are **synthetic stand-ins** (design-notes patient table), simulated on the "
            "emulator; they are not measurements of people, and agreement with the paper is agreement "
            "of a simulation with a study of six healthy volunteers."
            if synthetic
            else "meta states the users are not synthetic."
        ),
        ">",
        "> NRMSE = RMSE / (max − min of the reference in the segment) (Eq. 16), dimensionless (the paper "
        "writes 'N.m'). Lag = cross-correlation lag of the estimate against its reference, positive = "
        "estimate lags.",
        "",
        "## Run information",
        "",
    ]
    meta_rows = [[str(k), str(v)] for k, v in meta.items() if k != "plot_sessions"]
    meta_rows.append(
        [
            "observations",
            f"{len(clean)} (" + ", ".join(f"{m}: {s.n_observations}" for m, s in all_stats.items()) + ")",
        ]
    )
    meta_rows.append(["sessions plotted", str(len(ts_figs))])
    meta_rows.append(["Dunn p adjustment", p_adjust])
    lines += _table(["key", "value"], meta_rows)
    lines += [f"- input note: {n}" for n in input_notes]
    lines += [
        "",
        "Departures from the paper: no outlier removal before ANOVA (the paper does not say how it removed "
        "outliers); Dunn p values adjusted by the method above instead of Q against a critical value; "
        "RM-ANOVA drops users without the full design. Paper values marked n/a are not printed in its text.",
        "",
    ]
    all_checks: dict[str, list[Check]] = {}
    if few is not None:
        lines += ["## Per-session metrics (too few sessions for the statistics)", "", *few, ""]
    else:
        lines += ["## What reproduces and what doesn't", ""]
        lines += [
            "Computed from the data below; each row states its criterion. The paper compared estimates "
            "with the load cell, so the **interaction model** is the primary comparison.",
            "",
        ]
    for model, st in all_stats.items():
        checks = reproduction_checks(st, clean)
        all_checks[model] = checks
        lines += [f"### {_MODEL_TITLES.get(model, model)}", ""]
        lines += _checks_table(checks)
        lines.append("")
    if few is None:
        lines += new_observers.section(all_stats, clean, extra_estimators(), meta, diagnostics)

    for model, st in all_stats.items():
        lines += [f"## {_MODEL_TITLES.get(model, model)}", ""]
        lines += [f"- note: {n}" for n in st.notes]
        lines += ["### NRMSE per estimator × condition (Figs. 6, 9)", ""]
        lines += _nrmse_section(st)
        lines += ["", "### Cross-correlation lag (Sec. 4)", ""]
        lines += _lag_section(st)
        lines += ["", "### Normality: Shapiro–Wilk per group (Sec. 3.3.1)", ""]
        lines += _shapiro_section(st)
        lines += ["", "### Repeated-measures ANOVA, Experiment 1 (Sec. 3.3.1)", ""]
        lines += _rm_section(st)
        lines += ["", "### Two-way ANOVA mode × trajectory, cooperative excluded (Sec. 3.3.1, Table 3)", ""]
        lines += _two_way_section(st)
        lines += ["", "### Kruskal–Wallis and Dunn across estimators (Sec. 3.3.2, Table 4)", ""]
        lines += _kw_dunn_section(st)
        lines += ["", "### Figures", ""]
        for caption, path in fig_paths[model]:
            lines += [
                f"![{caption}]({path.relative_to(out).as_posix()})",
                "",
                f"*{caption}, {model} model.*",
                "",
            ]
    if ts_figs:
        lines += ["## Time responses (like Figs. 5, 7, 8)", ""]
        lines += ["Decimated for plotting; background colour = mode.", ""]
        for key, path in ts_figs:
            lines += [f"### {key}", "", f"![{key}]({path.relative_to(out).as_posix()})", ""]

    report = out / "report.md"
    report.write_text("\n".join(lines) + "\n", encoding="utf-8")

    payload = {
        "meta": {k: str(v) for k, v in meta.items()},
        "input_notes": input_notes,
        "sessions_per_group": {f"exp{e}_{m}": int(k) for (e, m), k in per_group.items()},
        "statistics_need_more": [
            {"statistic": name, "needs_n": need, "have_n": n_min} for name, need in STAT_MIN_N if n_min < need
        ],
        "models": {
            m: {
                "stats": asdict(st) | {"summary": st.summary, "lags": st.lags},
                "checks": [asdict(c) for c in all_checks[m]],
            }
            for m, st in all_stats.items()
        },
    }
    plain = _nan_to_none(json.loads(json.dumps(payload, default=_json_default)))
    (out / "stats.json").write_text(json.dumps(plain, indent=1, allow_nan=False), encoding="utf-8")
    for fut in drawing:  # every figure is on disk (a drawing error is raised here)
        fut.result()
    return report
