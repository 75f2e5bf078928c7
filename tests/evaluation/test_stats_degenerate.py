"""Degenerate inputs never crash: NaN statistics and a note instead."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from anklebot_hil.evaluation import inference, stats, study_stats, synthetic


def test_constant_frame_gives_nan_and_notes():
    df = synthetic.synthetic_observations(seed=0)
    df["nrmse"] = 0.25
    st = study_stats.analyze(df, "interaction")
    assert math.isnan(st.rm_anova.mode.F) and any("constant" in n for n in st.rm_anova.notes)
    for r in st.two_way.values():
        assert math.isnan(r.mode.p) and r.notes
    assert math.isnan(st.kruskal.H) and st.kruskal.significant is None and st.kruskal.notes
    assert all(p.significant is None for p in st.dunn.pairs) and st.dunn.notes
    assert all(math.isnan(r.p) and "constant" in r.note for r in st.shapiro)
    paper = st.summary["estimator"].isin(stats.PAPER_ESTIMATORS)  # the SAKF's cells: n = 0, NaN
    assert (st.summary.loc[paper, "iqr"] == 0).all() and (st.summary.loc[~paper, "n"] == 0).all()


def test_nan_rows_dropped_with_note():
    df = synthetic.synthetic_observations(seed=0)
    hit = df.index[(df.user == 1) & (df.model == "interaction") & (df.experiment == 1)][:3]
    df.loc[hit, "nrmse"] = np.nan
    clean, notes = stats.clean_observations(df)
    assert len(clean) == len(df) - 3 and "3 observation(s)" in notes[0]
    st = study_stats.analyze(df, "interaction")
    assert st.n_observations == 87
    # user 1 lost cells in Exp 1 -> dropped from the RM-ANOVA, which still runs
    assert st.rm_anova.n_subjects == 5 and any("dropped" in n for n in st.rm_anova.notes)
    assert np.isfinite(st.rm_anova.mode.F)


def test_missing_column_is_an_error():
    with pytest.raises(ValueError, match="lag_s"):
        stats.clean_observations(synthetic.synthetic_observations().drop(columns="lag_s"))


def test_empty_and_tiny_inputs():
    empty = synthetic.synthetic_observations().iloc[:0]
    st = study_stats.analyze(empty, "interaction")
    assert st.n_observations == 0 and math.isnan(st.kruskal.p) and math.isnan(st.rm_anova.mode.F)
    one = synthetic.synthetic_observations(n_users=1)
    st1 = study_stats.analyze(one, "interaction")
    assert "fewer than two complete subjects" in " ".join(st1.rm_anova.notes)
    assert all(math.isnan(r.p) for r in st1.shapiro)
    assert all("no residual" in " ".join(r.notes) for r in st1.two_way.values())
    # one estimator only
    only_kf = synthetic.synthetic_observations()
    only_kf = only_kf[only_kf.estimator == "KF"]
    st2 = study_stats.analyze(only_kf, "interaction")
    assert "fewer than two estimators" in st2.kruskal.notes and st2.dunn.pairs == []
    assert np.isfinite(st2.rm_anova.mode.F)  # RM-ANOVA with mode only


def test_missing_condition_and_unknown_labels():
    df = synthetic.synthetic_observations()
    df = df[df.experiment != 3]
    st = study_stats.analyze(df, "interaction")
    assert all("fewer than 4" in " ".join(r.notes) for r in st.two_way.values())
    syn = synthetic.synthetic_observations
    df2 = pd.concat([syn(), syn().assign(estimator="EKF")])
    _, notes = stats.clean_observations(df2)
    assert any("EKF" in n for n in notes)
    assert inference.kruskal_estimators(df2, "interaction").n_total == 90
