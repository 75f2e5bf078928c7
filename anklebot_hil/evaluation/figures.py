"""Study figures (matplotlib, Agg backend, PNG files): Figs. 5, 7, 8 (time responses), Figs. 6
and 9 (NRMSE box plots) and Fig. 10 (interaction plot) of the paper.

Time series are decimated by striding to at most ``MAX_PLOT_POINTS`` points per line before
plotting (a 60 s session at 2 kHz has 120 000 samples; the signals of interest are < 5 Hz).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import TypeAlias

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ  # noqa: E402

from .stats import MODES, clean_observations, estimators  # noqa: E402

MAX_PLOT_POINTS = 4000
DPI = 110


def est_color(display: str) -> str:
    """The observer's colour, declared in the observer catalog (the paper's Fig. 5: KF red, GMO
    green, KF-M purple); grey for a name the catalog does not know."""
    from anklebot_hil.observers.catalog import current

    return current().colours().get(display, "tab:gray")


def est_columns() -> dict[str, str]:
    """Display name -> the algorithm's name, the middle of the record column (from the bank)."""
    from anklebot_hil.observers import bank

    return {a.display: a.name for a in bank.algorithms()}


MODE_COLORS = {0: "#e8f0fb", 1: "#fbe9e7", 2: "#eaf6ea"}
MODE_NAMES = {0: "passive", 1: "resistive", 2: "cooperative"}
USER_MARKERS = "osD^vP*X"

TimeSeries: TypeAlias = pd.DataFrame | Mapping[str, np.ndarray]


def _col(ts: TimeSeries, name: str) -> np.ndarray | None:
    if isinstance(ts, pd.DataFrame):
        return ts[name].to_numpy() if name in ts.columns else None
    v = ts.get(name)
    return None if v is None else np.asarray(v)


def decimate_stride(n: int, max_points: int = MAX_PLOT_POINTS) -> int:
    """Stride that keeps at most ``max_points`` of ``n`` samples (≥ 1)."""
    return max(1, math.ceil(n / max(1, max_points)))


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _shade_modes(ax: plt.Axes, t: np.ndarray, mode: np.ndarray | None) -> None:
    if mode is None or t.size == 0:
        return
    m = np.asarray(mode)
    m = np.where(np.isfinite(m.astype(float)), m, -1).astype(int)
    edges = np.flatnonzero(np.diff(m)) + 1
    starts = np.concatenate([[0], edges])
    ends = np.concatenate([edges, [m.size]])
    for s, e in zip(starts, ends, strict=True):
        color = MODE_COLORS.get(int(m[s]))
        if color is not None:
            ax.axvspan(t[s], t[min(e, m.size - 1)], color=color, zorder=0, lw=0)


def plot_time_response(ts: TimeSeries, path: str | Path, title: str = "") -> Path:
    """Stacked panels like Figs. 5, 7, 8: (a) θ_ref and θ, (b) τ_r, (c) interaction estimates vs
    load cell; (d) active estimates vs true τ_a when those columns exist. Background = mode."""
    t = _col(ts, "t_s")
    if t is None:
        raise ValueError("time series lacks column t_s")
    step = decimate_stride(t.size)
    sl = slice(None, None, step)
    t = np.asarray(t, dtype=float)[sl]
    mode = _col(ts, "mode")
    mode = None if mode is None else np.asarray(mode)[sl]

    def get(name: str) -> np.ndarray | None:
        v = _col(ts, name)
        return None if v is None else np.asarray(v, dtype=float)[sl]

    def finite(name: str) -> bool:
        v = get(name)
        return v is not None and bool(np.isfinite(v).any())

    # a real robot has no true tau_a (NaN column): then no active panel
    has_active = finite("true_tau_a_nm") and any(finite(f"est_{c}_act_nm") for c in est_columns().values())
    n_panels = 4 if has_active else 3
    fig, axes = plt.subplots(n_panels, 1, figsize=(9.0, 2.3 * n_panels + 0.6), sharex=True)
    for ax in axes:
        _shade_modes(ax, t, mode)
    ax = axes[0]
    for name, label, style in (("theta_ref_rad", r"$\theta_{ref}$", "k--"), ("theta_rad", r"$\theta$", "b-")):
        v = get(name)
        if v is not None:
            ax.plot(t, v, style, lw=1.0, label=label)
    ax.set_ylabel("angle (rad)")
    ax.set_title("(a) angular position", fontsize=9, loc="left")
    ax = axes[1]
    v = get("tau_r_nm")
    if v is not None:
        ax.plot(t, v, "b-", lw=0.8, label=r"$\tau_r$")
    ax.set_ylabel("torque (N m)")
    ax.set_title("(b) robot torque", fontsize=9, loc="left")

    def estimates(ax: plt.Axes, ref: str, ref_label: str, suffix: str, panel: str) -> None:
        r = get(ref)
        if r is not None:
            ax.plot(t, r, "k-", lw=1.0, label=ref_label, zorder=3)
        for est, c in est_columns().items():
            v = get(f"est_{c}_{suffix}_nm")
            if v is not None:
                ax.plot(t, v, color=est_color(est), lw=0.9, label=rf"$\hat\tau_{{h}}$ {est}")
        ax.set_ylabel("torque (N m)")
        ax.set_title(panel, fontsize=9, loc="left")

    estimates(axes[2], "tau_lc_nm", r"$\tau_{lc}$ (load cell)", "int", "(c) interaction estimates")
    if has_active:
        estimates(axes[3], "true_tau_a_nm", r"true $\tau_a$", "act", "(d) active-torque estimates")
    for ax in axes:
        handles, _ = ax.get_legend_handles_labels()
        if handles:
            ax.legend(loc="upper right", fontsize=7, ncol=5, framealpha=0.8)
        ax.grid(True, lw=0.3, alpha=0.6)
    axes[-1].set_xlabel("time (s)")
    if mode is not None:
        present = sorted({int(x) for x in np.unique(mode) if np.isfinite(float(x)) and int(x) in MODE_NAMES})
        if present:
            patches = [Patch(color=MODE_COLORS[m], label=f"{MODE_NAMES[m]} mode") for m in present]
            fig.legend(handles=patches, loc="lower left", fontsize=7, ncol=len(patches), frameon=False)
    fig.suptitle(title or "time response", fontsize=10)
    # fixed margins instead of tight_layout: tight_layout draws the figure once more (slow for long series)
    height = fig.get_figheight()
    fig.subplots_adjust(left=0.09, right=0.98, top=1 - 0.7 / height, bottom=0.75 / height, hspace=0.38)
    return _save(fig, Path(path))


def plot_nrmse_boxes(
    df: pd.DataFrame, model: str, experiments: tuple[int, ...], path: str | Path, title: str = ""
) -> Path:
    """Box plots of NRMSE per estimator, one panel per (experiment, mode) — Figs. 6 and 9.

    Each user is overlaid as a marker (the paper colours each user's outlier)."""
    clean, _ = clean_observations(df)
    sub = clean.loc[(clean["model"] == model) & clean["experiment"].isin(experiments)]
    panels = [
        (e, m) for e in experiments for m in MODES if ((sub["experiment"] == e) & (sub["mode"] == m)).any()
    ]
    if not panels:
        panels = [(experiments[0], MODES[0])]
    fig, axes = plt.subplots(
        1, len(panels), figsize=(3.4 * len(panels) + 0.6, 3.8), sharey=True, squeeze=False
    )
    users = sorted(set(sub["user"]))
    user_color = {u: plt.get_cmap("tab10")(i % 10) for i, u in enumerate(users)}
    for ax, (exp, mode) in zip(axes[0], panels, strict=True):
        cell = sub.loc[(sub["experiment"] == exp) & (sub["mode"] == mode)]
        data = [cell.loc[cell["estimator"] == e, "nrmse"].to_numpy(dtype=float) for e in estimators()]
        pos = np.arange(1, len(estimators()) + 1)
        nonempty = [i for i, d in enumerate(data) if d.size]
        if nonempty:
            bp = ax.boxplot(
                [data[i] for i in nonempty],
                positions=pos[nonempty],
                widths=0.55,
                patch_artist=True,
                showfliers=False,
                medianprops={"color": "k"},
            )
            for patch, i in zip(bp["boxes"], nonempty, strict=True):
                patch.set_facecolor(est_color(estimators()[i]))
                patch.set_alpha(0.35)
        for i, est in enumerate(estimators()):
            rows = cell.loc[cell["estimator"] == est]
            for k, (u, y) in enumerate(zip(rows["user"], rows["nrmse"], strict=True)):
                jitter = (k - (len(rows) - 1) / 2) * 0.05
                ax.plot(
                    pos[i] + jitter,
                    y,
                    USER_MARKERS[users.index(u) % len(USER_MARKERS)],
                    color=user_color[u],
                    ms=4,
                    label=f"user {u}" if i == 0 else None,
                )
        ax.set_xticks(pos, estimators())
        traj = cell["trajectory"].iloc[0] if len(cell) else ""
        ax.set_title(f"Exp {exp}: {traj} {mode}", fontsize=9)
        ax.set_xlabel("estimator")
        ax.grid(True, axis="y", lw=0.3, alpha=0.6)
    axes[0][0].set_ylabel("NRMSE (–)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="lower center", fontsize=7, ncol=min(8, len(handles)), frameon=False)
    fig.suptitle(title or f"NRMSE, {model} model", fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    return _save(fig, Path(path))


def plot_interaction(df: pd.DataFrame, model: str, path: str | Path, title: str = "") -> Path:
    """Interaction plot like Fig. 10: mean NRMSE (± SE) vs mode (passive, resistive), one line per
    trajectory; one panel per estimator, KF first (the paper's Fig. 10 shows KF)."""
    clean, _ = clean_observations(df)
    sub = clean.loc[(clean["model"] == model) & clean["mode"].isin(("passive", "resistive"))]
    fig, axes = plt.subplots(1, len(estimators()), figsize=(10.0, 3.6), sharey=True)
    x = np.arange(2)
    for ax, est in zip(axes, estimators(), strict=True):
        for traj, style in (("sine", "o-"), ("gait", "s--")):
            means, ses = [], []
            for mode in ("passive", "resistive"):
                v = sub.loc[
                    (sub["estimator"] == est) & (sub["trajectory"] == traj) & (sub["mode"] == mode), "nrmse"
                ].to_numpy(dtype=float)
                means.append(v.mean() if v.size else np.nan)
                ses.append(v.std(ddof=1) / np.sqrt(v.size) if v.size > 1 else np.nan)
            ax.errorbar(x, means, yerr=ses, fmt=style, capsize=3, label=traj, color=est_color(est))
        ax.set_xticks(x, ["passive", "resistive"])
        ax.set_xlim(-0.4, 1.4)
        ax.set_xlabel("operation mode")
        ax.set_title(est, fontsize=9)
        ax.grid(True, lw=0.3, alpha=0.6)
        ax.legend(title="trajectory", loc="upper left", fontsize=7, title_fontsize=7)
    axes[0].set_ylabel("mean NRMSE (–), ± SE")
    fig.suptitle(title or f"mode × trajectory interaction, {model} model", fontsize=10)
    fig.tight_layout()
    return _save(fig, Path(path))


def synthetic_timeseries(
    seed: int = 0, duration_s: float = 60.0, fs_hz: float = DEFAULT_RATE_HZ, with_active: bool = True
) -> pd.DataFrame:
    """Seeded demo session (sine 0.1745 rad at 0.25 Hz, modes switching every 20 s) with the
    time-series columns the figures expect. For tests and demos only."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, 1.0 / fs_hz)
    w = 2 * np.pi * 0.25
    ref = 0.1745 * np.sin(w * t)
    theta = 0.9 * 0.1745 * np.sin(w * t - 0.1)
    mode = np.minimum((t // 20.0).astype(int), 2)
    lc = 2.0 * np.sin(w * t + 0.3) * (1 + 0.5 * (mode == 1)) + rng.normal(0, 0.05, t.size)
    out = {
        "t_s": t,
        "theta_ref_rad": ref,
        "theta_rad": theta,
        "tau_r_nm": 30 * (ref - theta) - 5 * np.gradient(theta, t),
        "tau_lc_nm": lc,
        "est_kf_int_nm": lc + rng.normal(0, 0.2, t.size),
        "est_gmo_int_nm": np.roll(lc, int(0.1 * fs_hz)),
        "est_kfm_int_nm": np.roll(lc, int(1.0 * fs_hz)),
        "mode": mode,
    }
    if with_active:
        ta = 1.5 * np.sin(w * t + 0.5)
        out |= {
            "true_tau_a_nm": ta,
            "est_kf_act_nm": ta + rng.normal(0, 0.2, t.size),
            "est_gmo_act_nm": np.roll(ta, int(0.1 * fs_hz)),
            "est_kfm_act_nm": np.roll(ta, int(1.0 * fs_hz)),
        }
    return pd.DataFrame(out)
