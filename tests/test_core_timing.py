import pytest

from anklebot_hil.core.timing import Histogram, LoopTiming


def test_histogram_percentiles_and_max():
    h = Histogram(bin_s=1e-6, max_s=1e-3)
    for i in range(1000):
        h.add(i * 1e-6)  # 0..999 us
    assert h.n == 1000
    assert h.percentile(50) == pytest.approx(500e-6, abs=2e-6)
    assert h.percentile(99) == pytest.approx(990e-6, abs=2e-6)
    h.add(0.5)  # overflow bin keeps the exact max
    assert h.max == 0.5
    assert h.percentile(100) == 0.5


def test_overruns_and_streaks_counted():
    lt = LoopTiming(ts=5e-4)
    for late in (0, 0, 6e-4, 7e-4, 0, 6e-3, 0):
        lt.add(5e-4, late, 1e-5)
    s = lt.summary()
    assert s["overruns"] == 3
    assert s["max_overrun_streak"] == 2
    assert s["stalls_over_10_periods"] == 1
