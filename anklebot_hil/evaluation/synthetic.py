"""Seeded synthetic tidy frames for tests and demonstrations: not a model of the emulator, and
the users are not people (the numbers are loosely shaped like the paper's Figs. 6 and 9)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import pandas as pd

from .stats import CONDITIONS, MODELS, REQUIRED_COLUMNS

#: Default cell means (experiment, mode) -> {estimator: NRMSE}, loosely shaped like Figs. 6 and 9.
SYNTHETIC_BASE: dict[tuple[int, str], dict[str, float]] = {
    (1, "passive"): {"KF": 0.18, "GMO": 0.21, "KF-M": 0.30},
    (1, "resistive"): {"KF": 0.32, "GMO": 0.31, "KF-M": 0.42},
    (1, "cooperative"): {"KF": 0.19, "GMO": 0.21, "KF-M": 0.31},
    (2, "passive"): {"KF": 0.38, "GMO": 0.40, "KF-M": 0.48},
    (3, "resistive"): {"KF": 0.50, "GMO": 0.45, "KF-M": 0.60},
}
SYNTHETIC_LAG_S: dict[str, float] = {"KF": 0.03, "GMO": 0.12, "KF-M": 1.0}


def synthetic_observations(
    seed: int = 0,
    n_users: int = 6,
    base: dict[tuple[int, str], dict[str, float]] | None = None,
    noise_sd: float = 0.03,
    user_sd: float = 0.02,
    lag_s: dict[str, float] | None = None,
    models: Iterable[str] = MODELS,
) -> pd.DataFrame:
    """Seeded tidy frame with ``REQUIRED_COLUMNS``: base + user effect + noise (cooperative: half).

    For tests and demonstrations only; the users are synthetic and the numbers are not the
    emulator's.
    """
    rng = np.random.default_rng(seed)
    base = SYNTHETIC_BASE if base is None else base
    lag_s = SYNTHETIC_LAG_S if lag_s is None else lag_s
    rows = []
    for model in models:
        user_eff = rng.normal(0.0, user_sd, size=n_users)
        for exp, traj, mode in CONDITIONS:
            if (exp, mode) not in base:
                continue
            scale = 0.5 if mode == "cooperative" else 1.0
            for est, mu in base[(exp, mode)].items():
                for u in range(n_users):
                    y = mu + user_eff[u] + rng.normal(0.0, noise_sd * scale)
                    lag_mu = lag_s.get(est, 0.0) * (1.0 if traj == "sine" else 0.6)
                    rows.append(
                        {
                            "user": u + 1,
                            "experiment": exp,
                            "trajectory": traj,
                            "mode": mode,
                            "estimator": est,
                            "model": model,
                            "nrmse": max(1e-4, float(y)),
                            "lag_s": float(lag_mu + rng.normal(0.0, 0.03)),
                        }
                    )
    return pd.DataFrame(rows, columns=list(REQUIRED_COLUMNS))
