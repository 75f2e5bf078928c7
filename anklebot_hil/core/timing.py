"""Loop timing statistics kept without allocating in the loop: fixed-bin histograms."""

from __future__ import annotations

import numpy as np


class Histogram:
    """Linear-bin histogram of durations in seconds, exact max, O(1) add with no allocation."""

    def __init__(self, bin_s: float = 5e-6, max_s: float = 0.05) -> None:
        self.bin_s = bin_s
        self.nbins = int(round(max_s / bin_s))
        # last bin = overflow; a list: incrementing a numpy element costs ~3x a list item (two numpy
        # scalars per add), and this runs three times per cycle
        self.counts: list[int] = [0] * (self.nbins + 1)
        self.n = 0
        self.max = 0.0
        self.max_at = -1  # which sample (0-based: the loop's cycle) was the longest
        self.sum = 0.0

    def add(self, x: float) -> None:
        i = int(x / self.bin_s) if x > 0.0 else 0
        if i > self.nbins:
            i = self.nbins
        self.counts[i] += 1
        if x > self.max:
            self.max = x
            self.max_at = self.n
        self.n += 1
        self.sum += x

    def percentile(self, q: float) -> float:
        """Upper edge of the bin holding the q-th percentile (the max for the overflow bin)."""
        if self.n == 0:
            return 0.0
        target = q / 100.0 * self.n
        cum = np.cumsum(self.counts)
        i = int(np.searchsorted(cum, target, side="left"))
        if i >= self.nbins:
            return self.max
        return min((i + 1) * self.bin_s, self.max)

    def summary_us(self) -> dict[str, float]:
        """n, mean, p50/p99/p99.9 (bin upper edges) and max in us; ``max_at``: the longest sample's
        index (the cycle); ``beyond_range``: samples past the last bin, whose percentiles read as the max
        (e.g. a 100 Hz loop under emulation whose every cycle exceeds the range: p50 = max > mean)."""
        us = 1e6
        return {
            "n": self.n,
            "mean_us": (self.sum / self.n * us) if self.n else 0.0,
            "p50_us": self.percentile(50) * us,
            "p99_us": self.percentile(99) * us,
            "p99_9_us": self.percentile(99.9) * us,
            "max_us": self.max * us,
            "max_at": self.max_at,
            "beyond_range": self.counts[self.nbins],
        }


class LoopTiming:
    """Period, lateness and compute-time histograms plus overrun and stall counters."""

    def __init__(self, ts: float, realtime: bool = True) -> None:
        self.ts = ts
        self.realtime = realtime  # in lockstep (simulated time) there are no deadlines to overrun
        self.period = Histogram(bin_s=5e-6, max_s=max(0.05, 20 * ts))
        self.lateness = Histogram(bin_s=5e-6, max_s=max(0.05, 20 * ts))
        self.compute = Histogram(bin_s=1e-6, max_s=max(0.01, 4 * ts))
        self.overruns = 0  # cycles whose work finished after the next deadline
        self.overrun_streak = 0
        self.max_overrun_streak = 0
        self.stalls = 0  # cycles later than 10 periods (VM/host stalls)
        self.skipped_deadlines = 0
        self.sync_timeouts = 0  # firmware clock: cycles started by the timeout, not the sync frame
        # realtime: where the schedule is anchored, to line the records up with kernel traces (ftrace's
        # "mono" clock, journald): cycle deadline = clock_t0 + t_s - lateness_s, on CLOCK_MONOTONIC
        self.clock_t0: float | None = None
        self.loop_tid: int | None = None  # the loop thread's kernel thread id

    def anchor(self, clock_t0: float, loop_tid: int) -> None:
        """Where the realtime schedule starts (CLOCK_MONOTONIC s) and which thread runs it."""
        self.clock_t0 = clock_t0
        self.loop_tid = loop_tid

    def add(self, period_s: float, lateness_s: float, compute_s: float) -> None:
        self.period.add(period_s)
        self.lateness.add(lateness_s)
        self.compute.add(compute_s)
        if self.realtime and lateness_s + compute_s > self.ts:
            self.overruns += 1
            self.overrun_streak += 1
            if self.overrun_streak > self.max_overrun_streak:
                self.max_overrun_streak = self.overrun_streak
        else:
            self.overrun_streak = 0
        if lateness_s > 10 * self.ts:
            self.stalls += 1

    def summary(self) -> dict:
        return {
            "period": self.period.summary_us(),
            "lateness": self.lateness.summary_us(),
            "compute": self.compute.summary_us(),
            "overruns": self.overruns,
            "max_overrun_streak": self.max_overrun_streak,
            "stalls_over_10_periods": self.stalls,
            "skipped_deadlines": self.skipped_deadlines,
            "sync_timeouts": self.sync_timeouts,
            **({"clock_t0_monotonic_s": self.clock_t0} if self.clock_t0 is not None else {}),
            **({"loop_tid": self.loop_tid} if self.loop_tid is not None else {}),
        }
