"""The study report's per-model sections (paper Sec. 3.2–3.3): NRMSE and lag tables, normality,
the two ANOVAs, Kruskal–Wallis and Dunn, each beside the paper's values, and the table of what
reproduces (:mod:`.claims`)."""

from __future__ import annotations

import math

from . import claims
from . import paper_values as pv
from .claims import DOES_NOT, REPRODUCES, UNTESTABLE, Check
from .markdown import _F, _cell, _f, _p, _table
from .stats import CONDITIONS, condition_label, estimators, paper_estimators, ranking_by_median
from .study_stats import StudyStats


def _paper_p(s: pv.PaperStat | None) -> str:
    return "n/a" if s is None else s.p_text


def _paper_F(s: pv.PaperStat | None) -> str:
    return "n/a" if s is None or s.stat is None else f"{s.stat:g}"


def nrmse_section(st: StudyStats) -> list[str]:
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
        said = claims.stated_ranking(claims.load(), exp, mode)
        rows.append([condition_label(exp, traj, mode), " < ".join(r) or "–", ", ".join(said) or "not stated"])
    lines += _table(["condition", "ours", "paper"], rows)
    return lines


def lag_section(st: StudyStats) -> list[str]:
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


def shapiro_section(st: StudyStats) -> list[str]:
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


def rm_section(st: StudyStats) -> list[str]:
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


def two_way_section(st: StudyStats) -> list[str]:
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


def kw_dunn_section(st: StudyStats) -> list[str]:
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
    expected = claims.dunn_expected(claims.load())
    for p in dn.pairs:
        exp = expected.get(frozenset((p.a, p.b)))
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


def checks_table(checks: list[Check]) -> list[str]:
    icon = {REPRODUCES: "✅ reproduces", DOES_NOT: "❌ does not reproduce", UNTESTABLE: "– not testable"}
    rows = [[str(i + 1), c.claim, c.source, c.ours, icon[c.status]] for i, c in enumerate(checks)]
    tally = {s: sum(c.status == s for c in checks) for s in (REPRODUCES, DOES_NOT, UNTESTABLE)}
    out = [
        f"**{tally[REPRODUCES]} reproduce, {tally[DOES_NOT]} do not, {tally[UNTESTABLE]} not testable.**",
        "",
    ]
    return out + _table(["#", "paper claim (criterion)", "source", "ours", "status"], rows)
