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
    s = h.summary_us()
    assert s["max_at"] == 1000 and s["beyond_range"] == 1  # the 1001st sample, past the 1 ms range
    assert s["max_us"] == 5e5


def test_histogram_says_where_its_max_was_and_what_overflowed():
    """A 100 Hz loop under emulation (CI's TCG guest): cycles past the range read as the max."""
    h = Histogram(bin_s=1e-6, max_s=0.04)
    for x in (0.03, 0.06, 0.07, 50.0, 0.065, 0.02):
        h.add(x)
    s = h.summary_us()
    assert s["max_at"] == 3 and s["max_us"] == 50e6
    assert s["beyond_range"] == 4
    assert s["p50_us"] == 50e6 > s["mean_us"]  # the median is past the range: reported as the max
    assert Histogram().summary_us()["max_at"] == -1  # nothing added


def test_overruns_and_streaks_counted():
    lt = LoopTiming(ts=5e-4)
    for late in (0, 0, 6e-4, 7e-4, 0, 6e-3, 0):
        lt.add(5e-4, late, 1e-5)
    s = lt.summary()
    assert s["overruns"] == 3
    assert s["max_overrun_streak"] == 2
    assert s["stalls_over_10_periods"] == 1
