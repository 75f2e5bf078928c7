"""Identification through the lockstep stack, emulator seed 2 (the cases: identification_cases.py)."""

from helpers.identification_cases import (  # noqa: F401 - collected by pytest
    pytest_generate_tests,
    test_friction_ramps_recover_true_friction_within_10_percent,
    test_impedance_recovers_the_emulators_truth_within_5_percent,
    test_report_and_figures_of_one_short_run,
)

SEEDS = (2,)
