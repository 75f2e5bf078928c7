"""The paper's claims as data (``paper_claims.toml``), validated and tested against one model's
statistics.

Each ``[[claim]]`` of the file is one pydantic model chosen by its ``kind``; its ``outcome`` measures
what the claim speaks of and says whether it holds (``None``: not testable), and :func:`evaluate`
turns every claim into one :class:`Check` row of the report. The paper's printed numbers stay in
:mod:`.paper_values`; a claim about one of them (``kf_median``, ``kfm_lag``) reads it there.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from functools import cache
from importlib.resources import files
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import pandas as pd
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator

from . import paper_values as pv
from .markdown import _F, _f, _med, _peq
from .stats import ALPHA, CONDITIONS, condition_label, paper_estimators, ranking_by_median
from .study_stats import StudyStats

REPRODUCES = "reproduces"
DOES_NOT = "does not reproduce"
UNTESTABLE = "not testable"

_CONDITIONS = {(e, m): t for e, t, m in CONDITIONS}


def _paper_estimator(name: str) -> str:
    paper = paper_estimators()
    if name not in paper:
        raise ValueError(f"not one of the paper's estimators {', '.join(paper)}")
    return name


Estimator = Annotated[str, AfterValidator(_paper_estimator)]


@dataclass(frozen=True)
class Check:
    """One paper claim tested against our data."""

    claim: str
    source: str
    ours: str
    status: str


@dataclass(frozen=True)
class Outcome:
    """What a claim measured (``ours``), whether it holds, and ``no_data`` (nothing to measure)."""

    ours: str
    ok: bool | None
    no_data: bool = False


def _status(ok: bool | None) -> str:
    return UNTESTABLE if ok is None else (REPRODUCES if ok else DOES_NOT)


def _all_true(flags: list[bool | None]) -> bool | None:
    if not flags or any(f is None for f in flags):
        return None
    return all(flags)


def _lt(a: float, b: float) -> bool | None:
    return None if (math.isnan(a) or math.isnan(b)) else a < b


def _is_condition(experiment: int, mode: str) -> None:
    if (experiment, mode) not in _CONDITIONS:
        allowed = ", ".join(f"({e}, {m})" for e, m in _CONDITIONS)
        raise ValueError(f"({experiment}, {mode}) is not a study condition; allowed: {allowed}")


class _Claim(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    claim: str
    source: str = ""
    untestable_claim: str | None = None

    @model_validator(mode="after")
    def _template(self) -> _Claim:
        try:
            self.text(), self.text(no_data=True)
        except (KeyError, IndexError, ValueError) as exc:
            raise ValueError(f"the claim text names {exc}, not a field of this kind") from None
        return self

    def fields(self) -> dict[str, object]:
        """What the ``claim`` template may name: the claim's fields (kinds add derived ones)."""
        return self.model_dump()

    def text(self, no_data: bool = False) -> str:
        template = self.untestable_claim if no_data and self.untestable_claim else self.claim
        return template.format(**self.fields())

    def where(self) -> str:
        return self.source

    def outcome(self, st: StudyStats, obs: pd.DataFrame) -> Outcome | None:
        raise NotImplementedError


class KfMedian(_Claim):
    """KF's median NRMSE in a condition is the paper's (``paper_values.KF_MEDIAN_NRMSE``)."""

    kind: Literal["kf_median"]
    trajectory: str
    mode: str
    rel_tol: float = Field(gt=0.0, lt=1.0)

    @model_validator(mode="after")
    def _known(self) -> KfMedian:
        if (self.trajectory, self.mode) not in pv.KF_MEDIAN_NRMSE:
            raise ValueError(f"paper_values.KF_MEDIAN_NRMSE has no ({self.trajectory}, {self.mode})")
        return self

    def fields(self) -> dict[str, object]:
        ref = pv.KF_MEDIAN_NRMSE.get((self.trajectory, self.mode))
        return super().fields() | {"value": math.nan if ref is None else ref.value}

    def where(self) -> str:
        return pv.KF_MEDIAN_NRMSE[(self.trajectory, self.mode)].source

    def outcome(self, st: StudyStats, obs: pd.DataFrame) -> Outcome:
        ref = pv.KF_MEDIAN_NRMSE[(self.trajectory, self.mode)].value
        exp = next(e for e, t, m in CONDITIONS if t == self.trajectory and m == self.mode)
        med = _med(st.summary, exp, self.mode, "KF")
        ok = None if math.isnan(med) else abs(med - ref) <= self.rel_tol * ref
        return Outcome(f"{_f(med)} (ratio {_f(med / ref, 2)})", ok)


class _InCondition(_Claim):
    experiment: int
    mode: str

    @model_validator(mode="after")
    def _condition(self) -> _InCondition:
        _is_condition(self.experiment, self.mode)
        return self

    def fields(self) -> dict[str, object]:
        traj = _CONDITIONS.get((self.experiment, self.mode), "?")
        label = condition_label(self.experiment, traj, self.mode)
        return super().fields() | {"label": label}


class Rank(_InCondition):
    """``estimator`` has the lowest (best) or highest (worst) median of the paper's three."""

    kind: Literal["rank"]
    position: Literal["best", "worst"]
    estimator: Estimator

    def outcome(self, st: StudyStats, obs: pd.DataFrame) -> Outcome:
        r = ranking_by_median(st.summary, st.model, self.experiment, self.mode, paper_estimators())
        ok = None if len(r) < 2 else r[0 if self.position == "best" else -1] == self.estimator
        return Outcome(" < ".join(r) or "–", ok)


class WorstInMost(_Claim):
    """``estimator`` has the highest median in all conditions but ``max_exceptions``."""

    kind: Literal["worst_in_most"]
    estimator: Estimator
    max_exceptions: int = Field(ge=0)

    def outcome(self, st: StudyStats, obs: pd.DataFrame) -> Outcome:
        worst, testable = 0, 0
        for exp, _traj, mode in CONDITIONS:
            r = ranking_by_median(st.summary, st.model, exp, mode, paper_estimators())
            if len(r) == len(paper_estimators()):
                testable += 1
                worst += r[-1] == self.estimator
        ok = None if testable == 0 else worst >= testable - self.max_exceptions
        return Outcome(f"{self.estimator} worst in {worst} of {testable} conditions", ok)


def _lags(obs: pd.DataFrame, model: str, experiment: int) -> dict[str, np.ndarray]:
    """Signed finite lags (s) per paper estimator, one model and experiment."""
    sub = obs.loc[(obs["model"] == model) & (obs["experiment"] == experiment)]
    out = {e: sub.loc[sub["estimator"] == e, "lag_s"].to_numpy(dtype=float) for e in paper_estimators()}
    return {e: v[np.isfinite(v)] for e, v in out.items()}


class KfmLag(_Claim):
    """KF-M's cross-correlation lag is the paper's (``paper_values.KFM_LAG_S``) within a tolerance,
    for more than half of the observations too."""

    kind: Literal["kfm_lag"]
    experiment: int
    tolerance_s: float = Field(gt=0.0)

    def fields(self) -> dict[str, object]:
        return super().fields() | {"value": pv.KFM_LAG_S.value}

    def where(self) -> str:
        return pv.KFM_LAG_S.source

    def outcome(self, st: StudyStats, obs: pd.DataFrame) -> Outcome:
        signed = _lags(obs, st.model, self.experiment)["KF-M"]
        if signed.size == 0:
            return Outcome("no lag data", None, no_data=True)
        kfm, tol = np.abs(signed), self.tolerance_s
        med = float(np.median(kfm))
        within = float(np.mean(np.abs(kfm - pv.KFM_LAG_S.value) <= tol))
        ok = abs(med - pv.KFM_LAG_S.value) <= tol and within > 0.5
        sign = "estimate lags" if np.median(signed) > 0 else "estimate leads"
        return Outcome(f"median |lag| {med:.3f} s ({sign}); {within:.0%} of {kfm.size} within ±{tol:g} s", ok)


class LagRatio(_Claim):
    """``estimator``'s median |lag| exceeds ``factor`` times the largest of ``others``' (no row when
    either side has no lag data)."""

    kind: Literal["lag_ratio"]
    estimator: Estimator
    others: list[Estimator] = Field(min_length=1)
    experiment: int
    factor: float = Field(gt=0.0)

    def outcome(self, st: StudyStats, obs: pd.DataFrame) -> Outcome | None:
        lag = {e: np.abs(v) for e, v in _lags(obs, st.model, self.experiment).items()}
        others = [float(np.median(lag[e])) for e in self.others if lag[e].size]
        if not lag[self.estimator].size or not others:
            return None
        med = float(np.median(lag[self.estimator]))
        ratio = med / max(max(others), 1e-9)
        names = ", ".join(self.others)
        return Outcome(
            f"{self.estimator} {med:.3f} s vs max({names}) {max(others):.3f} s (× {ratio:.1f})",
            ratio > self.factor,
        )


class SpreadLower(_Claim):
    """Every paper estimator's IQR in mode ``lower`` is below its IQR in each ``higher`` mode."""

    kind: Literal["spread_lower"]
    label: str
    experiment: int
    lower: str
    higher: list[str] = Field(min_length=1)

    @model_validator(mode="after")
    def _conditions(self) -> SpreadLower:
        for mode in (self.lower, *self.higher):
            _is_condition(self.experiment, mode)
        return self

    def outcome(self, st: StudyStats, obs: pd.DataFrame) -> Outcome:
        iqr = {
            (e, m): _med(st.summary, self.experiment, m, e, "iqr")
            for e in paper_estimators()
            for m in (self.lower, *self.higher)
        }
        flags = [
            _all_true([_lt(iqr[(e, self.lower)], iqr[(e, h)]) for h in self.higher])
            for e in paper_estimators()
        ]
        cells = ", ".join(
            f"{e} {_f(iqr[(e, self.lower)], 3)} vs " + "/".join(_f(iqr[(e, h)], 3) for h in self.higher)
            for e in paper_estimators()
        )
        return Outcome(f"{self.label}: {cells}", _all_true(flags))


class _Pair(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    lower: tuple[int, str]
    higher: tuple[int, str]

    @model_validator(mode="after")
    def _conditions(self) -> _Pair:
        _is_condition(*self.lower)
        _is_condition(*self.higher)
        return self


class MedianOrder(_Claim):
    """For every pair and paper estimator, the median in ``lower`` is below the one in ``higher``."""

    kind: Literal["median_order"]
    counted: str
    pairs: list[_Pair] = Field(min_length=1)

    def outcome(self, st: StudyStats, obs: pd.DataFrame) -> Outcome:
        s = st.summary
        flags = [
            _lt(_med(s, *p.lower, e), _med(s, *p.higher, e)) for p in self.pairs for e in paper_estimators()
        ]
        return Outcome(f"{sum(bool(x) for x in flags)} of {len(flags)} {self.counted}", _all_true(flags))


class Normality(_Claim):
    """No Shapiro–Wilk group rejects normality at ALPHA / number of testable groups (Bonferroni)."""

    kind: Literal["normality"]

    def outcome(self, st: StudyStats, obs: pd.DataFrame) -> Outcome:
        testable = [r for r in st.shapiro if not math.isnan(r.p)]
        if not testable:
            return Outcome("no testable group", None, no_data=True)
        rejected = sum(r.p < ALPHA / len(testable) for r in testable)
        raw = sum(r.p < ALPHA for r in testable)
        return Outcome(
            f"{rejected} of {len(testable)} rejected (Bonferroni), {raw} at p < 0.05", not rejected
        )


def _agrees(p: float, p_below: float, significant: bool) -> bool | None:
    return None if math.isnan(p) else (p < p_below) == significant


class RmAnova(_Claim):
    """One term of the Experiment-1 repeated-measures ANOVA is (not) significant."""

    kind: Literal["rm_anova"]
    effect: Literal["mode", "estimator", "mode:estimator"]
    significant: bool

    def outcome(self, st: StudyStats, obs: pd.DataFrame) -> Outcome:
        e = st.rm_anova.effect(self.effect)
        return Outcome(f"F = {_F(e.F)}, {_peq(e.p)}", _agrees(e.p, ALPHA, self.significant))


class TwoWay(_Claim):
    """One term of the two-way ANOVA is (not) significant at ``p_below`` for each estimator listed
    (default: the paper's three)."""

    kind: Literal["two_way"]
    effect: Literal["mode", "trajectory", "mode:trajectory"]
    significant: bool
    estimators: list[Estimator] | None = None
    p_below: float = Field(default=ALPHA, gt=0.0, lt=1.0)

    def outcome(self, st: StudyStats, obs: pd.DataFrame) -> Outcome:
        ests = paper_estimators() if self.estimators is None else self.estimators
        ps = {e: st.two_way[e].effect(self.effect).p for e in ests}
        flags = [_agrees(p, self.p_below, self.significant) for p in ps.values()]
        return Outcome(", ".join(f"{e}: {_peq(p)}" for e, p in ps.items()), _all_true(flags))


class Kruskal(_Claim):
    """The Kruskal–Wallis test across the paper's three estimators is (not) significant."""

    kind: Literal["kruskal"]
    significant: bool

    def outcome(self, st: StudyStats, obs: pd.DataFrame) -> Outcome:
        kw = st.kruskal
        return Outcome(
            f"H = {_F(kw.H)}, {_peq(kw.p)}, N = {kw.n_total}", _agrees(kw.p, ALPHA, self.significant)
        )


class Dunn(_Claim):
    """Dunn's test finds the pair ``a``, ``b`` (not) significantly different (adjusted p)."""

    kind: Literal["dunn"]
    a: Estimator
    b: Estimator
    significant: bool

    @model_validator(mode="after")
    def _distinct(self) -> Dunn:
        if self.a == self.b:
            raise ValueError("a Dunn pair needs two different estimators")
        return self

    def outcome(self, st: StudyStats, obs: pd.DataFrame) -> Outcome:
        dp = st.dunn.pair(self.a, self.b)
        if dp is None or dp.significant is None:
            return Outcome("–", None)
        ours = f"z = {dp.z:.3f}, adjusted ({st.dunn.p_adjust}) {_peq(dp.p_adj)}"
        return Outcome(ours, dp.significant == self.significant)


Claim = Annotated[
    KfMedian
    | Rank
    | WorstInMost
    | KfmLag
    | LagRatio
    | SpreadLower
    | MedianOrder
    | Normality
    | RmAnova
    | TwoWay
    | Kruskal
    | Dunn,
    Field(discriminator="kind"),
]


class PaperClaims(BaseModel):
    """The file: its ``[[claim]]`` list."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    claim: list[Claim] = Field(min_length=1)


DEFAULT_PATH = Path(str(files("anklebot_hil.evaluation") / "paper_claims.toml"))


def load(path: str | Path | None = None) -> tuple[Claim, ...]:
    """The claims of ``path`` (default: the packaged ``paper_claims.toml``).

    Raises ``ValueError`` with one line naming the file, the claim's number and kind, the field,
    the value and what is allowed.
    """
    if path is None:
        return _default()
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{p}: {exc}") from None
    try:
        return tuple(PaperClaims.model_validate(data).claim)
    except ValidationError as exc:
        raise ValueError(f"{p}: {_one_line(exc, data)}") from None


def _one_line(exc: ValidationError, data: dict) -> str:
    err = exc.errors()[0]
    loc = list(err["loc"])
    where = ""
    if len(loc) >= 2 and loc[0] == "claim" and isinstance(loc[1], int):
        raw = data["claim"][loc[1]]
        kind = raw.get("kind", "?") if isinstance(raw, dict) else "?"
        where = f"claim {loc[1] + 1} (kind {kind!r})"
        loc = [x for x in loc[2:] if x != kind]
    msg = err["msg"].removeprefix("Value error, ")
    if err["type"] == "union_tag_invalid":
        return f"{where}: field 'kind': {msg}"
    if not loc:  # a check across fields: the message names them
        return f"{where}: {msg}"
    return f"{where}: field {'.'.join(str(x) for x in loc)!r} = {err.get('input')!r}: {msg}"


@cache
def _default() -> tuple[Claim, ...]:
    return load(DEFAULT_PATH)


def evaluate(claims: tuple[Claim, ...], st: StudyStats, observations: pd.DataFrame) -> list[Check]:
    """One :class:`Check` per claim (a claim with nothing to compare gives none)."""
    checks = []
    for c in claims:
        out = c.outcome(st, observations)
        if out is not None:
            checks.append(Check(c.text(out.no_data), c.where(), out.ours, _status(out.ok)))
    return checks


def stated_ranking(claims: tuple[Claim, ...], experiment: int, mode: str) -> list[str]:
    """What the paper says of a condition's ranking, e.g. ``["best KF", "worst KF-M"]``."""
    return [
        f"{c.position} {c.estimator}"
        for c in sorted(
            (c for c in claims if isinstance(c, Rank) and (c.experiment, c.mode) == (experiment, mode)),
            key=lambda c: c.position,
        )
    ]


def dunn_expected(claims: tuple[Claim, ...]) -> dict[frozenset[str], bool]:
    """The Dunn pairs the paper reports as (not) significant."""
    return {frozenset((c.a, c.b)): c.significant for c in claims if isinstance(c, Dunn)}
