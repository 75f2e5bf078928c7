"""Study report: ``report.md`` + PNG figures + ``stats.json`` from the tidy NRMSE frame.

Every number we compute is printed next to the paper's (``paper_values``), and the list of what
reproduces is computed from the data by :func:`reproduction_checks` (criteria stated in the
report), never written as fixed prose.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Mapping
from concurrent.futures import Executor, Future
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from . import claims, new_observers
from .claims import Check
from .markdown import _f, _table
from .report_sections import (
    checks_table,
    kw_dunn_section,
    lag_section,
    nrmse_section,
    rm_section,
    shapiro_section,
    two_way_section,
)
from .stats import clean_observations, extra_estimators
from .study_stats import StudyStats, analyze_all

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


# ---------------------------------------------------------------------------------------------
# Sessions per group (too few: per-session metrics instead of statistics)
# ---------------------------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------------------------
# What reproduces (computed)
# ---------------------------------------------------------------------------------------------


def reproduction_checks(st: StudyStats, observations: pd.DataFrame) -> list[Check]:
    """Test each of the paper's claims (``paper_claims.toml``) on one model's statistics; criteria
    are in the claim text."""
    return claims.evaluate(claims.load(), st, observations)


# ---------------------------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------------------------

#: The statistics sections of each model, in report order.
_SECTIONS: tuple[tuple[str, Callable[[StudyStats], list[str]]], ...] = (
    ("NRMSE per estimator × condition (Figs. 6, 9)", nrmse_section),
    ("Cross-correlation lag (Sec. 4)", lag_section),
    ("Normality: Shapiro–Wilk per group (Sec. 3.3.1)", shapiro_section),
    ("Repeated-measures ANOVA, Experiment 1 (Sec. 3.3.1)", rm_section),
    ("Two-way ANOVA mode × trajectory, cooperative excluded (Sec. 3.3.1, Table 3)", two_way_section),
    ("Kruskal–Wallis and Dunn across estimators (Sec. 3.3.2, Table 4)", kw_dunn_section),
)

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
        lines += checks_table(checks)
        lines.append("")
    if few is None:
        lines += new_observers.section(all_stats, clean, extra_estimators(), meta, diagnostics)

    for model, st in all_stats.items():
        lines += [f"## {_MODEL_TITLES.get(model, model)}", ""]
        lines += [f"- note: {n}" for n in st.notes]
        for i, (heading, section) in enumerate(_SECTIONS):
            lines += [*([""] if i else []), f"### {heading}", "", *section(st)]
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
