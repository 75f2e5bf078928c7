"""Evaluation: NRMSE (Eq. 16), summaries, the statistics of Section 3, figures, replay, analyze."""
