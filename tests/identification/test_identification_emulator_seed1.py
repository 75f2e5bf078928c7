"""Identification through the lockstep stack, emulator seed 1 (the cases: identification_cases.py)."""

from helpers.identification_cases import (  # noqa: F401 - collected by pytest
    pytest_generate_tests,
    test_friction_ramps_recover_true_friction_within_10_percent,
    test_impedance_recovers_the_emulators_truth_within_5_percent,
    test_safety_stop_aborts_the_run_ramps_to_zero_and_keeps_the_log,
)

SEEDS = (1,)
