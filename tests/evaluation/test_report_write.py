"""write_report: report.md with the paper's values, computed reproduction list, non-empty PNGs."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd

from anklebot_hil.evaluation import claims, figures, paper_values, report, study_stats, synthetic


def _sessions(n: int = 2, duration_s: float = 8.0) -> dict[str, pd.DataFrame]:
    return {
        f"user{u}_exp1": figures.synthetic_timeseries(seed=u, duration_s=duration_s, fs_hz=500.0)
        for u in range(1, n + 1)
    }


def test_write_report_contents_and_files(tmp_path):
    df = synthetic.synthetic_observations(seed=3)
    path = report.write_report(tmp_path / "rep", df, _sessions(), {"drop_initial_s": 2.0, "seed": 3})
    assert path == tmp_path / "rep" / "report.md"
    text = path.read_text()
    for paper in (
        "0.1792",
        "0.384",
        "20.135",
        "2.3032",
        "0.0815",
        "32.24",
        "26.25",
        "11.96",
        "12.13",
        "0.0023",
        "0.0958",
        "0.2611",
        "0.8981",
    ):
        assert paper in text, paper
    assert "first **2 s**" in text and "synthetic stand-ins" in text
    assert "bonferroni" in text
    assert text.index("Interaction model") < text.index("Active model")
    assert "What reproduces" in text and "✅ reproduces" in text
    pngs = sorted((tmp_path / "rep" / "figures").glob("*.png"))
    names = {p.name for p in pngs}
    assert {
        "nrmse_exp1_interaction.png",
        "nrmse_exp23_active.png",
        "interaction_interaction.png",
        "timeseries_user1_exp1.png",
        "timeseries_user2_exp1.png",
    } <= names
    assert all(p.stat().st_size > 5000 for p in pngs)
    for p in pngs:
        assert f"figures/{p.name}" in text
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads((tmp_path / "rep" / "stats.json").read_text())
    assert data["models"]["interaction"]["stats"]["kruskal"]["n_total"] == 90
    assert len(data["models"]["active"]["checks"]) == len(data["models"]["interaction"]["checks"])


def test_checks_are_computed_from_data():
    good = synthetic.synthetic_observations(seed=3, models=("interaction",))
    st = study_stats.analyze(good, "interaction")
    checks = {c.claim: c for c in report.reproduction_checks(st, good)}
    dunn = [c for k, c in checks.items() if k.startswith("Dunn:")]
    assert len(dunn) == 3 and all(c.status == claims.REPRODUCES for c in dunn)
    lag = next(c for k, c in checks.items() if k.startswith("KF-M lag ≈ 1 s"))
    assert lag.status == claims.REPRODUCES
    # now make all estimators equal and remove the KF-M lag: those claims must fail
    flat = {k: {"KF": 0.3, "GMO": 0.3, "KF-M": 0.3} for k in synthetic.SYNTHETIC_BASE}
    bad = synthetic.synthetic_observations(
        seed=3, base=flat, lag_s={"KF": 0.0, "GMO": 0.0, "KF-M": 0.1}, models=("interaction",)
    )
    st2 = study_stats.analyze(bad, "interaction")
    checks2 = {c.claim: c for c in report.reproduction_checks(st2, bad)}
    assert checks2["Kruskal–Wallis: estimators differ (p < 0.05)"].status == claims.DOES_NOT
    assert checks2["Dunn: KF and KF-M differ"].status == claims.DOES_NOT
    assert checks2["Dunn: KF and GMO do not differ"].status == claims.REPRODUCES
    lag2 = next(c for k, c in checks2.items() if k.startswith("KF-M lag ≈ 1 s"))
    assert lag2.status == claims.DOES_NOT
    kf = next(c for k, c in checks2.items() if k.startswith("KF median NRMSE sine passive"))
    assert kf.status == claims.DOES_NOT  # 0.3 is not within 25 % of 0.1792


def test_paper_values_are_data():
    assert paper_values.KF_MEDIAN_NRMSE[("sine", "passive")].value == 0.1792
    assert paper_values.RM_ANOVA["mode"].p_upper == 0.0001
    assert paper_values.KRUSKAL_WALLIS.stat == 12.13 and paper_values.KRUSKAL_N == 90
    assert claims.dunn_expected(claims.load())[frozenset(("KF", "GMO"))] is False
    assert paper_values.TWO_WAY_ANOVA[("KF-M", "mode:trajectory")].p == 0.8981


def test_degenerate_report_does_not_crash(tmp_path):
    df = synthetic.synthetic_observations(seed=0)
    df["nrmse"] = 0.5
    df["lag_s"] = np.nan
    text = report.write_report(tmp_path, df, {}, {}).read_text()
    assert "not testable" in text
    assert "meta did not state" in text
    small = synthetic.synthetic_observations(n_users=1, models=("interaction",))
    text = report.write_report(tmp_path / "small", small, None, {"drop_initial_s": 1}).read_text()
    assert "Too few sessions for the statistics" in text and "does not reproduce" not in text
    assert not (tmp_path / "small" / "figures" / "nrmse_exp1_interaction.png").exists()  # no N = 1 boxes


def test_time_response_from_dict_without_active(tmp_path):
    ts = figures.synthetic_timeseries(duration_s=5.0, fs_hz=2000.0, with_active=False)
    arrays = {k: ts[k].to_numpy() for k in ts.columns}
    out = figures.plot_time_response(arrays, tmp_path / "a.png", "dict input")
    assert out.stat().st_size > 5000
    assert figures.decimate_stride(120_000) == 30 and figures.decimate_stride(10) == 1


def test_figures_drawn_in_a_worker_pool_are_the_same_files(tmp_path):
    """The study draws the figures in its worker pool (issue #11): the same PNGs and text."""
    from concurrent.futures import ProcessPoolExecutor

    df = synthetic.synthetic_observations(seed=4)
    meta = {"drop_initial_s": 2.0, "seed": 4}
    alone = report.write_report(tmp_path / "alone", df, _sessions(), meta)
    with ProcessPoolExecutor(max_workers=2) as pool:
        pooled = report.write_report(tmp_path / "pool", df, _sessions(), meta, executor=pool)
    pngs = sorted(p.name for p in (alone.parent / "figures").glob("*.png"))
    assert len(pngs) == 8 and pngs == sorted(p.name for p in (pooled.parent / "figures").glob("*.png"))
    for name in pngs:
        assert (alone.parent / "figures" / name).read_bytes() == (
            pooled.parent / "figures" / name
        ).read_bytes()
    strip = lambda t: [line for line in t.splitlines() if not line.startswith("Generated ")]  # noqa: E731
    assert strip(alone.read_text()) == strip(pooled.read_text())
