"""``records_digest``: the hash that says two sessions are bit-identical (pure vs compiled build, the
benchmarks): equal for the same seed although the wall-clock column differs, changed by one ULP
anywhere else, and it leaves the caller's records alone."""

from __future__ import annotations

import numpy as np

from anklebot_hil.app.session import run_emulated
from anklebot_hil.core.record import COL, records_digest
from anklebot_hil.device.profile import load_profile


def test_same_seed_same_digest_although_compute_time_differs_and_one_ulp_changes_it() -> None:
    profile = load_profile()
    a = run_emulated(profile, experiment=1, duration_s=0.5, seed=4).records
    b = run_emulated(profile, experiment=1, duration_s=0.5, seed=4).records
    assert a.shape == b.shape == (1000, a.shape[1])
    assert not np.array_equal(a[:, COL["compute_s"]], b[:, COL["compute_s"]])  # wall clock: never equal
    before = a.copy()
    assert records_digest(a) == records_digest(b)
    np.testing.assert_array_equal(a, before)  # the compute_s column was zeroed in a copy

    c = a.copy()
    j = COL["est_kf_int_nm"]
    c[700, j] = np.nextafter(c[700, j], np.inf)
    assert records_digest(c) != records_digest(a)
    other_seed = run_emulated(profile, experiment=1, duration_s=0.5, seed=5).records
    assert records_digest(other_seed) != records_digest(a)
