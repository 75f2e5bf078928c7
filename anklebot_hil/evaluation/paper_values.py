"""The paper's reported numbers, as data (for comparison only, never for tuning); its claims, which
the report tests, are in ``paper_claims.toml`` (:mod:`.claims`).

Source: /work/shared/paper/ankle-torque-dob-paper.txt. Section numbers refer to that text. The
paper's Table 3 (two-way ANOVA) and Table 4 (Dunn) survive only partly in the text: values not
printed anywhere are ``None``. The paper quotes NRMSE "in N.m"; NRMSE (Eq. 16) is dimensionless.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PaperStat:
    """One reported test statistic with its p value as printed."""

    stat: float | None
    p: float | None
    p_text: str
    source: str
    note: str = ""

    @property
    def p_upper(self) -> float | None:
        """Upper bound of p when the paper prints "< x", else p."""
        if self.p_text.strip().startswith("<"):
            return float(self.p_text.strip().lstrip("<").strip())
        return self.p


@dataclass(frozen=True)
class PaperNumber:
    value: float
    source: str
    note: str = ""


# --- Descriptive NRMSE (Sec. 3.2, Sec. 4 "For overall experiments") ----------------------------
#: KF median NRMSE keyed by (trajectory, mode).
KF_MEDIAN_NRMSE: dict[tuple[str, str], PaperNumber] = {
    ("sine", "passive"): PaperNumber(0.1792, "Sec. 4 (Fig. 6a)"),
    ("gait", "passive"): PaperNumber(0.384, "Sec. 4 (Fig. 9a); Sec. 3.2 prints 0.38"),
}
#: Sec. 3.1: all KF errors in Exp 1 passive were below this value.
KF_PASSIVE_SINE_MAX = PaperNumber(0.3, "Sec. 3.1")

# --- Repeated-measures ANOVA, Experiment 1 (Sec. 3.3.1) -----------------------------------------
RM_ANOVA: dict[str, PaperStat] = {
    "mode": PaperStat(20.135, None, "< 0.0001", "Sec. 3.3.1"),
    "mode:estimator": PaperStat(2.3032, 0.0815, "0.0815", "Sec. 3.3.1", "printed '0.0815F'"),
}

# --- Two-way ANOVA mode × trajectory, no cooperative (Sec. 3.3.1, Table 3) ----------------------
#: Keyed by (estimator, effect). Missing entries are not printed in the text.
TWO_WAY_ANOVA: dict[tuple[str, str], PaperStat] = {
    ("KF", "mode"): PaperStat(32.24, None, "< 0.0001", "Sec. 3.3.1"),
    ("GMO", "mode"): PaperStat(None, None, "< 0.01", "Sec. 3.3.1", "'significant effects of mode on all'"),
    ("KF-M", "mode"): PaperStat(None, None, "< 0.01", "Sec. 3.3.1", "'significant effects of mode on all'"),
    ("KF", "trajectory"): PaperStat(26.25, 0.0001, "0.0001", "Sec. 3.3.1"),
    ("GMO", "trajectory"): PaperStat(11.96, 0.0025, "0.0025", "Sec. 3.3.1"),
    ("KF", "mode:trajectory"): PaperStat(3.06, 0.0958, "0.0958", "Sec. 3.3.1, Table 3"),
    ("GMO", "mode:trajectory"): PaperStat(1.34, 0.2611, "0.2611", "Table 3"),
    ("KF-M", "mode:trajectory"): PaperStat(0.02, 0.8981, "0.8981", "Table 3"),
}

# --- Kruskal–Wallis and Dunn (Sec. 3.3.2, Eq. 17, Table 4) --------------------------------------
KRUSKAL_WALLIS = PaperStat(12.13, 0.0023, "0.0023", "Sec. 3.3.2", "N = 90, k = 3")
KRUSKAL_N = 90

#: KF-M lag against the load cell in the pure sine tests (Sec. 4): "nearly 1 s" (90° at 0.25 Hz).
KFM_LAG_S = PaperNumber(1.0, "Sec. 4", "cross-correlation, 'consistent ... across most users' in Exp 1")
