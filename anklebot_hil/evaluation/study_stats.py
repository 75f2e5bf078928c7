"""Every statistic of paper Sec. 3.3 for one model, bundled for the report (:class:`StudyStats`)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import pandas as pd

from .inference import (
    DunnResult,
    KruskalResult,
    RMAnovaResult,
    ShapiroResult,
    TwoWayAnovaResult,
    dunn_estimators,
    kruskal_estimators,
    rm_anova_mode,
    shapiro_by_group,
    two_way_anova,
)
from .stats import (
    MODELS,
    _model_rows,
    _summarize,
    _tested,
    clean_observations,
    extra_estimators,
    paper_estimators,
)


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
