"""Statistics of Sec. 3.3 on seeded synthetic data, checked against hand computations."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pandas as pd
import pytest
from scipy import stats as ss

from anklebot_hil.evaluation import inference, stats, study_stats, synthetic


def _frame(values: dict[tuple[int, str, str], list[float]], model: str = "interaction") -> pd.DataFrame:
    traj = {1: "sine", 2: "gait", 3: "gait"}
    rows = []
    for (exp, mode, est), vals in values.items():
        for u, v in enumerate(vals, start=1):
            rows.append(
                dict(
                    user=u,
                    experiment=exp,
                    trajectory=traj[exp],
                    mode=mode,
                    estimator=est,
                    model=model,
                    nrmse=v,
                    lag_s=0.1 * u,
                )
            )
    return pd.DataFrame(rows)


def test_median_iqr_exact_on_hand_made_frame():
    df = _frame(
        {
            (1, "passive", "KF"): [1.0, 2.0, 3.0, 4.0],
            (1, "passive", "GMO"): [10.0, 0.0, 5.0],
            (2, "passive", "KF-M"): [7.0],
        }
    )
    s = stats.summarize_nrmse(df, "interaction")
    kf = s[(s.experiment == 1) & (s["mode"] == "passive") & (s.estimator == "KF")].iloc[0]
    assert (kf["n"], kf["median"], kf["q1"], kf["q3"], kf["iqr"]) == (4, 2.5, 1.75, 3.25, 1.5)
    assert kf["mean"] == 2.5 and kf["sd"] == pytest.approx(np.std([1, 2, 3, 4], ddof=1))
    gmo = s[(s.experiment == 1) & (s["mode"] == "passive") & (s.estimator == "GMO")].iloc[0]
    assert (gmo["median"], gmo["q1"], gmo["q3"], gmo["iqr"]) == (5.0, 2.5, 7.5, 5.0)
    kfm = s[(s.experiment == 2) & (s.estimator == "KF-M")].iloc[0]
    assert (kfm["n"], kfm["median"], kfm["iqr"]) == (1, 7.0, 0.0) and math.isnan(kfm["sd"])
    # 5 conditions x every estimator of the bank, empty cells have n = 0 and NaN
    assert len(s) == 5 * len(stats.estimators())
    empty = s[(s.experiment == 3) & (s.estimator == "KF")].iloc[0]
    assert empty["n"] == 0 and math.isnan(empty["median"])
    lag = stats.summarize_lag(df, "interaction")
    lkf = lag[(lag.experiment == 1) & (lag["mode"] == "passive") & (lag.estimator == "KF")].iloc[0]
    assert lkf["median"] == pytest.approx(0.25)


def test_ranking_by_median():
    df = synthetic.synthetic_observations(seed=2)
    s = stats.summarize_nrmse(df, "interaction")
    assert stats.ranking_by_median(s, "interaction", 3, "resistive")[-1] == "KF-M"
    assert set(stats.ranking_by_median(s, "interaction", 1, "passive")) == {"KF", "GMO", "KF-M"}


def _kfm_worse(seed: int = 0, gap: float = 0.3) -> pd.DataFrame:
    base = {k: {"KF": 0.2, "GMO": 0.2, "KF-M": 0.2 + gap} for k in synthetic.SYNTHETIC_BASE}
    return synthetic.synthetic_observations(
        seed=seed, base=base, noise_sd=0.03, user_sd=0.0, models=("interaction",)
    )


def test_kruskal_and_dunn_flag_only_kfm_pairs():
    df = _kfm_worse()
    kw = inference.kruskal_estimators(df, "interaction")
    assert kw.n_total == 90 and kw.n_per_group == {"KF": 30, "GMO": 30, "KF-M": 30} and kw.dof == 2
    assert kw.p < 1e-8 and kw.significant
    dn = inference.dunn_estimators(df, "interaction")
    assert dn.p_adjust == "bonferroni"
    assert dn.significant_pairs == {frozenset({"KF", "KF-M"}), frozenset({"GMO", "KF-M"})}
    assert dn.pair("KF", "GMO").p_adj > 0.05
    # KF-M holds the 30 largest values: ranks 61..90
    assert dn.rank_sums["KF-M"] == pytest.approx(sum(range(61, 91)))
    assert dn.mean_ranks["KF-M"] == pytest.approx(75.5)
    assert sum(dn.rank_sums.values()) == pytest.approx(90 * 91 / 2)


def test_kruskal_matches_eq17_without_ties():
    rng = np.random.default_rng(5)
    vals = {e: rng.normal(i * 0.05, 0.1, 30) for i, e in enumerate(stats.ESTIMATORS)}
    df = _frame({(1, "passive", e): list(v) for e, v in vals.items()})
    kw = inference.kruskal_estimators(df, "interaction")
    allv = np.concatenate(list(vals.values()))
    ranks = ss.rankdata(allv)
    N = allv.size
    k = len(vals)  # every estimator of the bank: four groups with the SAKF
    R = [ranks[i * 30 : (i + 1) * 30].sum() for i in range(k)]
    H = 12.0 / (N * (N + 1)) * sum(r * r / 30 for r in R) - 3 * (N + 1)
    assert pytest.approx(H, rel=1e-12) == kw.H
    assert kw.dof == k - 1 and kw.p == pytest.approx(ss.chi2.sf(H, k - 1), rel=1e-10)


def test_dunn_z_and_bonferroni_match_hand_computation():
    rng = np.random.default_rng(9)
    vals = {e: rng.normal(i * 0.1, 0.1, 30) for i, e in enumerate(stats.ESTIMATORS)}
    df = _frame({(1, "passive", e): list(v) for e, v in vals.items()})
    dn = inference.dunn_estimators(df, "interaction", p_adjust="bonferroni")
    allv = np.concatenate(list(vals.values()))
    ranks = ss.rankdata(allv)
    N = allv.size
    mr = {e: ranks[i * 30 : (i + 1) * 30].mean() for i, e in enumerate(stats.ESTIMATORS)}
    for a, b in itertools.combinations(stats.ESTIMATORS, 2):
        z = abs(mr[a] - mr[b]) / math.sqrt(N * (N + 1) / 12 * (2 / 30))
        p = dn.pair(a, b)
        assert p.z == pytest.approx(z, rel=1e-12)
        assert p.p_raw == pytest.approx(2 * ss.norm.sf(z), rel=1e-9)
        n_pairs = math.comb(len(stats.ESTIMATORS), 2)  # every pair of the bank's estimators
        assert p.p_adj == pytest.approx(min(1.0, n_pairs * p.p_raw), rel=1e-9)
    holm = inference.dunn_estimators(df, "interaction", p_adjust="holm")
    assert holm.p_adjust == "holm"
    assert all(h.p_adj <= b.p_adj + 1e-15 for h, b in zip(holm.pairs, dn.pairs, strict=True))


def _two_way_frame(seed: int, mode_eff: float, traj_eff: float, inter: float = 0.0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for exp, traj, mode in stats.CONDITIONS:
        if mode == "cooperative":
            continue
        mu = 0.3 + mode_eff * (mode == "resistive") + traj_eff * (traj == "gait")
        mu += inter * (mode == "resistive") * (traj == "gait")
        for u in range(1, 7):
            rows.append(
                dict(
                    user=u,
                    experiment=exp,
                    trajectory=traj,
                    mode=mode,
                    estimator="KF",
                    model="interaction",
                    nrmse=mu + rng.normal(0, 0.02),
                    lag_s=0.0,
                )
            )
    return pd.DataFrame(rows)


def test_two_way_anova_recovers_planted_main_effect():
    df = _two_way_frame(seed=11, mode_eff=0.1, traj_eff=0.0)
    r = inference.two_way_anova(df, "interaction", "KF")
    assert r.n == 24
    assert r.mode.p < 1e-10 and r.mode.significant
    assert r.trajectory.p > 0.05 and r.interaction.p > 0.05
    assert (r.mode.df_num, r.mode.df_den) == (1.0, 20.0)
    # balanced 2x2: F = SS_effect / MSE by hand
    y = df["nrmse"].to_numpy()
    gm = y.mean()
    cell = df.groupby(["mode", "trajectory"])["nrmse"].transform("mean").to_numpy()
    mse = ((y - cell) ** 2).sum() / 20
    ss_mode = sum(
        24 / 2 * (df.loc[df["mode"] == m, "nrmse"].mean() - gm) ** 2 for m in ("passive", "resistive")
    )
    assert pytest.approx(ss_mode / mse, rel=1e-9) == r.mode.F
    # a planted interaction is found too
    r2 = inference.two_way_anova(
        _two_way_frame(seed=12, mode_eff=0.0, traj_eff=0.05, inter=0.1), "interaction", "KF"
    )
    assert r2.interaction.p < 1e-6 and r2.trajectory.p < 1e-6
    assert r2.residual_shapiro_p > 0.0


def test_rm_anova_matches_hand_computation():
    rng = np.random.default_rng(3)
    users = np.arange(1, 7)
    subj = rng.normal(0, 0.05, 6)
    mode_eff = {"passive": 0.0, "resistive": 0.15, "cooperative": 0.02}
    est_eff = {"KF": 0.0, "GMO": 0.01, "KF-M": 0.1}
    rows = []
    for u, m, e in itertools.product(users, stats.MODES, stats.PAPER_ESTIMATORS):
        y = 0.2 + subj[u - 1] + mode_eff[m] + est_eff[e] + rng.normal(0, 0.02)
        rows.append(
            dict(
                user=int(u),
                experiment=1,
                trajectory="sine",
                mode=m,
                estimator=e,
                model="interaction",
                nrmse=y,
                lag_s=0.0,
            )
        )
    df = pd.DataFrame(rows)
    r = inference.rm_anova_mode(df, "interaction")
    assert r.n_subjects == 6 and not r.notes
    assert (r.mode.df_num, r.mode.df_den) == (2.0, 10.0)
    assert (r.interaction.df_num, r.interaction.df_den) == (4.0, 20.0)
    assert r.mode.p < 1e-4 and r.interaction.p > 0.05
    # hand: F_mode = MS_mode / MS_(mode x subject), on subject x mode means over estimators
    t = df.pivot_table(index="user", columns="mode", values="nrmse", aggfunc="mean").to_numpy()
    gm = t.mean()
    ss_mode = 6 * 3 * ((t.mean(axis=0) - gm) ** 2).sum()
    resid = t - t.mean(axis=0, keepdims=True) - t.mean(axis=1, keepdims=True) + gm
    ss_err = 3 * (resid**2).sum()
    assert pytest.approx((ss_mode / 2) / (ss_err / 10), rel=1e-9) == r.mode.F


def test_shapiro_per_group_matches_scipy():
    df = synthetic.synthetic_observations(seed=4)
    res = inference.shapiro_by_group(df, "active")
    assert len(res) == 15 and all(r.n == 6 for r in res)  # the SAKF: absent from these data, not tested
    sub = df[(df.model == "active") & (df.experiment == 3) & (df.estimator == "GMO")]["nrmse"]
    r = next(x for x in res if x.experiment == 3 and x.estimator == "GMO")
    ref = ss.shapiro(sub.to_numpy())
    assert pytest.approx(ref.statistic) == r.W and r.p == pytest.approx(ref.pvalue)


def test_analyze_all_orders_models_and_counts():
    df = synthetic.synthetic_observations(seed=1)
    out = study_stats.analyze_all(df.iloc[::-1])
    assert list(out) == ["interaction", "active"]
    assert all(s.n_observations == 90 for s in out.values())
    assert set(out["interaction"].two_way) == set(stats.PAPER_ESTIMATORS)  # the SAKF: no data here
