"""benchmarks/realtime_demo.py's verdicts (issue #11's realtime acceptance), on synthetic runs.

The benchmark itself runs on the wall clock and is not a test; what it concludes from its figures is
checked here: the 1.5x ratios against the empty loops, a latch always counting against the run, the
control run never given a verdict, and a ``*_MISSING`` latch attributed to the emulator only when its
own tick lateness exceeds the limit.
"""

from __future__ import annotations

from types import ModuleType

import pytest
from helpers.benchmark_import import import_benchmark


@pytest.fixture(scope="module")
def rd() -> ModuleType:
    return import_benchmark("realtime_demo")


def run(overruns: int, p99_us: float, latched: tuple[str, ...] = (), fw_late_ms: float | None = None) -> dict:
    hist = {"p50_us": 30.0, "p99_us": p99_us, "max_us": 2 * p99_us}
    out = {
        "lateness": hist,
        "compute": {"p50_us": 40.0},
        "overruns": overruns,
        "stalls_over_10_periods": 0,
        "skipped_deadlines": 0,
        "latched": list(latched),
    }
    if fw_late_ms is not None:
        out["fw_late_max_s"] = fw_late_ms / 1e3
    return out


def test_ratios_against_the_mean_and_the_first_empty_loop(rd: ModuleType, capsys) -> None:
    runs = {"empty": run(2, 60.0), "fw-process": run(5, 80.0), "empty again": run(4, 60.0)}
    verdicts = rd.report_round(runs, lu=0.04, rate=2000.0)
    # 5 overruns: 1.67x the mean (3) -> outside; 2.5x the first (2) -> outside
    assert verdicts == {"fw-process vs first": False, "fw-process": False, "empty again vs first": False}
    runs["fw-process"] = run(4, 80.0)  # 1.33x the mean, p99 1.33x: within; 2.0x the first: outside
    verdicts = rd.report_round(runs, lu=0.04, rate=2000.0)
    assert verdicts["fw-process"] is True
    assert verdicts["fw-process vs first"] is False
    assert "overruns 1.33x, lateness p99 1.33x the mean of both empty loops'" in capsys.readouterr().out


def test_a_latch_is_outside_even_when_the_emulator_explains_it(rd: ModuleType, capsys) -> None:
    latched = ("ENC_MISSING", "CUR_MISSING", "LC_MISSING")
    runs = {"empty": run(2, 60.0), "fw-process": run(2, 60.0, latched, 7.2), "empty again": run(2, 60.0)}
    verdicts = rd.report_round(runs, lu=0.04, rate=2000.0)
    assert verdicts["fw-process"] is False and verdicts["fw-process vs first"] is False
    out = capsys.readouterr().out
    assert "longest tick lateness 7.2 ms > the missing-frame limit (10 cycles = 5.0 ms)" in out


def test_missing_explained_only_by_a_long_enough_emulator_stall(rd: ModuleType) -> None:
    missing = ("ENC_MISSING",)
    assert rd.missing_explained(run(0, 60.0, missing, 5.5), 10, 2000.0) is not None
    assert rd.missing_explained(run(0, 60.0, missing, 4.0), 10, 2000.0) is None  # shorter than 5 ms
    assert rd.missing_explained(run(0, 60.0, missing, 4.0), 4, 2000.0) is not None  # a 2 ms limit
    assert rd.missing_explained(run(0, 60.0, ("OVERRUN_STREAK",), 9.0), 10, 2000.0) is None
    assert rd.missing_explained(run(0, 60.0, missing), 10, 2000.0) is None  # thread: no emulator timing
    assert rd.missing_explained(run(0, 60.0, (), 9.0), 10, 2000.0) is None  # nothing latched


def test_the_control_run_is_a_yardstick_never_a_verdict(rd: ModuleType, capsys) -> None:
    runs = {
        "empty": run(2, 60.0),
        "fw-process": run(3, 60.0),
        "control": run(30, 90.0),
        "empty again": run(2, 60.0),
    }
    verdicts = rd.report_round(runs, lu=0.04, rate=2000.0)
    assert set(verdicts) == {"fw-process vs first", "fw-process", "empty again vs first"}
    assert verdicts["fw-process"] is True  # 1.5x the mean of both empty loops: within
    out = capsys.readouterr().out
    assert "control: overruns 15.00x, lateness p99 1.50x the first empty loop's [overrun rate ratio" in out
    assert "(not an acceptance run)" in out


def test_the_control_sweep_runs_are_yardsticks_too(rd: ModuleType, capsys) -> None:
    """``--control-us 0,50``: one control per work budget, each printed and pooled, none given a verdict."""
    runs = {
        "empty": run(1, 60.0),
        "fw-process": run(9, 60.0),
        "control 0us": run(1, 60.0),
        "control 50us": run(4, 60.0),
        "empty again": run(1, 60.0),
    }
    verdicts = rd.report_round(runs, lu=0.04, rate=2000.0)
    assert set(verdicts) == {"fw-process vs first", "fw-process", "empty again vs first"}
    out = capsys.readouterr().out
    assert "control 50us: overruns 4.00x, lateness p99 1.00x the first empty loop's" in out
    assert out.count("(not an acceptance run)") == 4  # two budgets, two bases each
    lines = rd.pooled_rate_lines([runs, runs])
    heads = [ln.split()[0:2] for ln in lines]
    assert heads == [["fw-process", "18"], ["control", "0us"], ["control", "50us"]]
    assert "control 50us             8 overruns against 4 in 4 empty loops: rate ratio 4.00" in lines[2]


def test_control_budgets_parse_or_say_why(rd: ModuleType) -> None:
    import argparse

    assert rd.us_list("0, 25,50.5") == [0.0, 25.0, 50.5]
    with pytest.raises(argparse.ArgumentTypeError, match="comma-separated list of numbers"):
        rd.us_list("25,fast")
    with pytest.raises(argparse.ArgumentTypeError, match=">= 0 us"):
        rd.us_list("50,-1")


def test_the_overrun_rate_ratio_says_what_few_counts_can_tell(rd: ModuleType, capsys) -> None:
    """Exact (Clopper-Pearson) 95 % interval of the rate ratio; pooled empty loops halve the base rate."""
    r, lo, hi = rd.overrun_rate_ratio(30, 2)
    assert r == 15.0 and 3.7 < lo < 3.9 and 100 < hi < 300  # 30 against 2: above 1.5x
    assert rd.rate_ratio_words((r, lo, hi)).endswith(": above 1.5x")
    r, lo, hi = rd.overrun_rate_ratio(6, 6, base_runs=2)  # 6 in one run, 6 in two: twice the rate
    assert r == 2.0 and lo < 1.0 < 1.5 < hi  # yet 12 overruns cannot tell
    assert rd.rate_ratio_words((r, lo, hi)).endswith("the counts cannot tell")
    r, lo, hi = rd.overrun_rate_ratio(100, 200, base_runs=2)  # the same rate, many overruns
    assert r == pytest.approx(1.0) and 0.75 < lo < 1.0 < hi < 1.3
    assert rd.rate_ratio_words((r, lo, hi)).endswith(": below 1.5x")
    assert rd.overrun_rate_ratio(0, 0) is None
    assert rd.rate_ratio_words(None) == "no overruns in either"
    r, lo, hi = rd.overrun_rate_ratio(6, 0)  # none in the empty loop: no finite ratio, nor bound
    assert r == hi == float("inf") and 1.1 < lo < 1.5
    runs = {"empty": run(0, 60.0), "fw-process": run(6, 60.0), "empty again": run(6, 60.0)}
    rd.report_round(runs, lu=0.04, rate=2000.0)  # 16:18's run: 6 against 0 and 6
    out = capsys.readouterr().out
    first = "fw-process: overruns 6.00x, lateness p99 1.00x the first empty loop's [overrun rate ratio inf"
    assert first in out
    assert "[overrun rate ratio 2.00 (95 % CI" in out  # against the mean: 6 in one run, 6 in two


def test_repeated_sequences_pool_their_overruns(rd: ModuleType) -> None:
    """--repeat N: each run's overruns summed against both empty loops of every sequence (2N runs)."""

    def seq(empty: int, fw: int, control: int, again: int) -> dict:
        return {"empty": run(empty, 60.0), "fw-process": run(fw, 80.0), "control": run(control, 60.0),
                "empty again": run(again, 60.0)}  # fmt: skip

    lines = rd.pooled_rate_lines([seq(13, 195, 9, 22), seq(162, 380, 176, 50)])  # 16:43-16:48
    assert len(lines) == 2  # fw-process and control, not the empty loops
    # 575 overruns in 2 runs against 247 in 4: 4.66x the rate, an interval well above 1.5x
    assert lines[0].split()[:7] == ["fw-process", "575", "overruns", "against", "247", "in", "4"]
    assert "rate ratio 4.66 (95 % CI" in lines[0] and lines[0].endswith(": above 1.5x")
    r, lo, hi = rd.overrun_rate_ratio(185, 247, 2)  # the control: 1.50x, the counts cannot tell
    assert f"rate ratio {r:.2f} (95 % CI {lo:.2f}-{hi:.2f}): the counts cannot tell" in lines[1]
