"""The study across patient forms (``study --patient-forms``): one table per form and the SAKF's ratio.

Pure tables over the tidy observations (with their ``patient_form`` column) plus one figure; the study
appends :func:`forms_section` to its report.
"""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd

from .markdown import _f, _table
from .stats import CONDITIONS, condition_label, extra_estimators, paper_estimators

RATIO_GOAL = 0.7  # issue #41: the SAKF <= 0.7 x the best paper observer on every form
MODEL = "interaction"


def median_table(obs: pd.DataFrame, form: str, model: str = MODEL) -> pd.DataFrame:
    """Median NRMSE per (experiment, mode) x estimator of one form."""
    sub = obs[(obs["patient_form"] == form) & (obs["model"] == model)]
    return sub.pivot_table(
        index=["experiment", "mode"], columns="estimator", values="nrmse", aggfunc="median"
    )


def ratios(obs: pd.DataFrame, forms: list[str], estimator: str = "SAKF", model: str = MODEL) -> pd.DataFrame:
    """Per (form, condition): ``estimator``'s median NRMSE / the best paper observer's median."""
    rows = []
    for form in forms:
        med = median_table(obs, form, model)
        for exp, traj, mode in CONDITIONS:
            if (exp, mode) not in med.index or estimator not in med.columns:
                continue
            row = med.loc[(exp, mode)]
            paper = {e: float(row[e]) for e in paper_estimators() if e in row and math.isfinite(row[e])}
            best = min(paper, key=lambda e: paper[e]) if paper else ""
            ours = float(row[estimator])
            rows.append(
                {
                    "patient_form": form,
                    "condition": condition_label(exp, traj, mode),
                    "experiment": exp,
                    "mode": mode,
                    "estimator": estimator,
                    "median_nrmse": ours,
                    "best_paper": best,
                    "best_paper_median": paper.get(best, math.nan),
                    "ratio": ours / paper[best] if best and paper[best] > 0 else math.nan,
                }
            )
    return pd.DataFrame(rows)


def plot_ratios(df: pd.DataFrame, path: Path) -> Path:
    """Grouped bars: ratio per condition (groups) and form (bars), the 0.7 goal and parity lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    forms = list(dict.fromkeys(df["patient_form"]))
    conds = list(dict.fromkeys(df["condition"]))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(conds)), 3.6))
    w = 0.8 / max(1, len(forms))
    for i, form in enumerate(forms):
        sub = df[df["patient_form"] == form].set_index("condition")
        xs = [c + (i - (len(forms) - 1) / 2) * w for c in range(len(conds))]
        ax.bar(xs, [sub["ratio"].get(c, math.nan) for c in conds], width=w, label=form)
    ax.axhline(RATIO_GOAL, color="k", ls="--", lw=1, label=f"goal {RATIO_GOAL}x")
    ax.axhline(1.0, color="r", ls=":", lw=1, label="parity")
    ax.set_xticks(range(len(conds)), conds, fontsize=8)
    ax.set_ylabel("SAKF / best paper observer")
    ax.set_title("SAKF median NRMSE ratio per patient form (interaction model)")
    ax.legend(fontsize=7, ncol=4)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def forms_section(obs: pd.DataFrame, forms: list[str], fig_path: str) -> list[str]:
    """Markdown: per form the median NRMSE table, then the SAKF's ratio table and figure."""
    ests = [e for e in (*paper_estimators(), *extra_estimators()) if e in set(obs["estimator"])]
    lines = [
        "## Patient forms",
        "",
        f"Median NRMSE ({MODEL} model) per estimator, experiment and mode, one table per emulated "
        "patient form (docs/emulator.md); the same users, robots and seeds on every form.",
        "",
    ]
    for form in forms:
        med = median_table(obs, form)
        lines += [f"### {form}", ""]
        rows = [
            [condition_label(exp, t, mode)] + [_f(med.loc[(exp, mode)].get(e, math.nan)) for e in ests]
            for exp, t, mode in CONDITIONS
            if (exp, mode) in med.index
        ]
        lines += _table(["condition", *ests], rows) + [""]
    rt = ratios(obs, forms)
    lines += [
        "### SAKF / best paper observer",
        "",
        f"Goal (issue #41): <= {RATIO_GOAL} on every form and condition.",
        "",
    ]
    conds = list(dict.fromkeys(rt["condition"])) if len(rt) else []
    rows = [
        [form]
        + [_f(rt[(rt["patient_form"] == form) & (rt["condition"] == c)]["ratio"].max(), 2) for c in conds]
        for form in forms
    ]
    lines += _table(["form", *conds], rows) + ["", f"![SAKF ratio per form]({fig_path})", ""]
    return lines


def flags_section(forms: list[str], flags_by_session: dict[str, list[str]]) -> list[str]:
    """Markdown: per form, the sessions in which each safety flag was raised (``user<u>_exp<e>_<form>``
    keys), so that a limit a spastic catch or a clonus truly exceeds is named, and a false flag seen."""
    lines = ["### Safety flags per form", "", "Sessions in which each flag was raised at least once.", ""]
    rows = []
    for form in forms:
        keys = {k: v for k, v in flags_by_session.items() if k.endswith(f"_{form}")}
        seen: dict[str, list[str]] = {}
        for k, names in sorted(keys.items()):
            for n in names:
                seen.setdefault(n, []).append(k.removesuffix(f"_{form}"))
        cell = "; ".join(f"{n}: {', '.join(s)}" for n, s in sorted(seen.items())) or "none"
        rows.append([form, str(len(keys)), cell])
    return lines + _table(["form", "sessions", "flags (sessions)"], rows) + [""]


def append_forms_section(
    report: Path, obs: pd.DataFrame, forms: list[str], flags_by_session: dict[str, list[str]] | None = None
) -> None:
    """Append :func:`forms_section` (and :func:`flags_section`) to ``report``; write
    ``patient_form_ratios.csv`` and the figure beside it."""
    out = report.parent
    rt = ratios(obs, forms)
    rt.to_csv(out / "patient_form_ratios.csv", index=False)
    fig = plot_ratios(rt, out / "figures" / "patient_form_ratios.png")
    lines = forms_section(obs, forms, str(fig.relative_to(out)))
    if flags_by_session is not None:
        lines += flags_section(forms, flags_by_session)
    with report.open("a", encoding="utf-8") as fh:
        fh.write("\n" + "\n".join(lines) + "\n")
