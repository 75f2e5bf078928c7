"""benchmarks/loopunit.py's reading of issue #11's loop unit from its two figures of one day.

The issue gives its loop (0.21 s) and filterpy's predict+update (68-80 µs) on the same slow day; the
helper names the way of writing the loop whose time gives that ratio beside filterpy on this host.
Checked on figures, not clocks: the readings of round 13 and their mirror image.
"""

from __future__ import annotations

from types import ModuleType

import pytest
from helpers.benchmark_import import import_benchmark


@pytest.fixture(scope="module")
def lu() -> ModuleType:
    return import_benchmark("loopunit")


def test_the_module_level_loop_is_named_when_its_ratio_matches_the_issues(lu: ModuleType) -> None:
    # 2026-12-18 13:20, demo_ab.py: in-function 0.103 s, module-level 0.315 s, filterpy 106.4 µs
    line = lu.issue_ratio_match(0.103, 0.315, 106.4)
    assert "module-level 338" in line and "in-function 1033" in line
    assert line.endswith("its loop was the module-level one")
    assert "the issue's day 324-381" in line  # 68/0.21 and 80/0.21


def test_the_in_function_loop_is_named_when_its_ratio_matches(lu: ModuleType) -> None:
    # a host where filterpy is cheap against the loop: the in-function ratio sits at the issue's
    assert lu.issue_ratio_match(0.21, 0.48, 74.0).endswith("its loop was the in-function one")
