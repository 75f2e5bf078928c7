"""Markdown helpers shared by the study report (:mod:`~anklebot_hil.evaluation.report`) and its
sections (:mod:`~anklebot_hil.evaluation.new_observers`, :mod:`~anklebot_hil.evaluation.patient_forms`)."""

from __future__ import annotations

import math

import pandas as pd


def _f(x: float | None, nd: int = 4) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return f"{x:.{nd}f}"


def _p(p: float | None) -> str:
    if p is None or (isinstance(p, float) and math.isnan(p)):
        return "–"
    return "< 0.0001" if p < 1e-4 else f"{p:.4f}"


def _F(x: float | None) -> str:
    """A test statistic to four significant digits, "–" when missing."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return f"{x:.4g}"


def _peq(p: float | None) -> str:
    """``p = 0.0123`` or ``p < 0.0001``."""
    text = _p(p)
    return f"p {text}" if text.startswith("<") else f"p = {text}"


def _esc(cell: str) -> str:
    return str(cell).replace("|", "\\|")


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    """Markdown table; ``|`` inside cells is escaped."""
    out = ["| " + " | ".join(_esc(h) for h in header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(_esc(c) for c in r) + " |" for r in rows]
    return out


def _cell(summary: pd.DataFrame, exp: int, mode: str, est: str) -> pd.Series | None:
    sel = summary.loc[
        (summary["experiment"] == exp) & (summary["mode"] == mode) & (summary["estimator"] == est)
    ]
    if sel.empty or int(sel.iloc[0]["n"]) == 0:
        return None
    return sel.iloc[0]


def _med(summary: pd.DataFrame, exp: int, mode: str, est: str, col: str = "median") -> float:
    c = _cell(summary, exp, mode, est)
    return math.nan if c is None else float(c[col])
