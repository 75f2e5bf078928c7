"""What the dashboard page shows (``Window.panel(...)["view"]``, rendered as is by app.js) is honest:
experiment and user from the same stream rows as θ_ref, loop timing always filled (the daemon's status
while current, else the stream's per-cycle lateness), live NRMSE as fractions like the reports."""

from __future__ import annotations

import numpy as np
import pytest

from anklebot_hil.app.dashboard.window import Window
from anklebot_hil.evaluation.metrics import nrmse

DT = 5e-4


def state_batch(first: int, n: int, *, experiment: int = 1, user: int = 3, mode: int = 0) -> dict:
    """A realtime loop's state batch: θ_ref advancing, lateness 20 µs except every 500th cycle 2 ms
    late and every 1000th 6 ms late (a stall: > 10 periods), compute 100 µs."""
    cyc = range(first, first + n)
    t = [k * DT for k in cyc]
    lat = [6e-3 if k % 1000 == 999 else 2e-3 if k % 500 == 499 else 20e-6 for k in cyc]
    return {"batch_seq": first // n, "seq_first": first, "count": n, "t_s": t,
            "theta_rad": [0.9 * np.sin(x) for x in t], "theta_ref_rad": [np.sin(x) for x in t],
            "tau_cmd_nm": t, "tau_lc_nm": [np.sin(3 * x) for x in t], "true_tau_a_nm": [0.0] * n,
            "mode": [mode] * n, "experiment": [experiment] * n, "user": [user] * n,
            "flags": [0] * n, "severity": [0] * n, "lateness_s": lat, "compute_s": [100e-6] * n}  # fmt: skip


def est_batch(first: int, n: int) -> dict:
    t = [k * DT for k in range(first, first + n)]
    lc = [np.sin(3 * x) for x in t]
    return {"batch_seq": first // n, "seq_first": first, "count": n, "t_s": t,
            "est_gmo_int_nm": [v + 0.1 for v in lc]}  # fmt: skip


def fed(seconds: float, **kw: int) -> Window:
    w = Window(window_s=10.0, decimate=10)
    for b in range(0, int(seconds / DT), 100):
        w.feed("state", state_batch(b, 100, **kw))
        w.feed("estimates", est_batch(b, 100))
    return w


def test_without_any_status_the_header_and_timing_come_from_the_stream() -> None:
    """The busy host of issue #39: no ``status`` reply arrives, θ_ref advances on the stream."""
    w = fed(4.0)  # 8000 cycles
    view = w.panel(alive=True)["view"]
    assert view["experiment"] == "1 sine: passive -> resistive -> cooperative · user 3"
    assert view["mode"] == "passive"
    assert view["segment"] == "#1 passive since 0.0 s"
    timing = dict(view["timing"])
    # 8000 cycles: 8 stalls of 6 ms (k % 1000 == 999) and 8 more 2 ms cycles, each over one period
    assert timing["overruns"] == "16" and timing["stalls > 10 periods"] == "8"
    assert timing["lateness max"] == "6000 µs"
    assert timing["lateness p99"] == "20 µs"  # 16 of 8000 late: below the 99th percentile
    assert timing["source"] == "stream (last 10 s)"
    assert timing["CAN bus load"] == "—"  # only the daemon's status knows it
    # live NRMSE: a fraction with three decimals, as in summary.json and report.md
    lc = np.sin(3 * np.array(list(w.cycles)) * DT)
    assert view["nrmse"]["est_gmo_int_nm"] == f"{nrmse(lc, lc + 0.1):.3f}"
    assert 0 < float(view["nrmse"]["est_gmo_int_nm"]) < 1 and "%" not in view["nrmse"]["est_gmo_int_nm"]


def test_a_current_status_gives_the_session_timing_and_the_experiment_time() -> None:
    w = fed(2.0)
    status = {
        "t_s": 1.9, "experiment": 1, "experiment_name": "sine: passive -> resistive -> cooperative",
        "running": True, "experiment_t_s": 1.9, "user": 3, "mode": "passive",
        "loop_timing": {"lateness": {"p99_us": 35.0, "max_us": 812.0}, "overruns": 4,
                        "stalls_over_10_periods": 1},
        "bus_load": {"fraction": 0.31},
    }  # fmt: skip
    w.feed_status(status)
    view = w.panel(alive=True)["view"]
    assert dict(view["timing"]) == {
        "lateness p99": "35 µs", "lateness max": "812 µs", "overruns": "4",
        "stalls > 10 periods": "1", "CAN bus load": "31 %", "source": "daemon status (session)",
    }  # fmt: skip
    assert view["segment"] == "#1 passive since 0.0 s (exp t 1.9 s)"
    # the stream moves on while the status replies stop (host stall): 3 s later the status is stale
    for b in range(4000, 10000, 100):
        w.feed("state", state_batch(b, 100))
    view = w.panel(alive=True)["view"]
    assert dict(view["timing"])["source"] == "stream (last 10 s)"
    assert dict(view["timing"])["lateness max"] == "6000 µs"
    assert view["segment"] == "#1 passive since 0.0 s"  # no stale experiment time


def test_the_experiment_shown_follows_the_rows_not_a_status_that_says_none() -> None:
    """A ``status`` taken before the experiment started (experiment None) must not hide the one the
    stream rows carry; a stopped experiment (record column 0) shows "none"."""
    w = fed(1.0, experiment=2, user=5, mode=1)
    w.feed_status({"t_s": 0.99, "experiment": None, "running": False, "user": 1})
    panel = w.panel(alive=True)
    assert panel["experiment"] == 2 and panel["user"] == 5 and panel["mode"] == "resistive"
    shown = panel["view"]["experiment"]
    assert shown.startswith("2 gait") and shown.endswith("· user 5"), shown
    for b in range(2000, 2400, 100):
        w.feed("state", state_batch(b, 100, experiment=0))
    assert w.panel(alive=True)["view"]["experiment"] == "none"
    assert w.panel(alive=True)["view"]["segment"] == "#2 passive since 1.0 s"


def test_lockstep_rows_count_no_overruns() -> None:
    """Lateness 0 on every row (simulated time): no deadlines, as LoopTiming says."""
    w = Window()
    b = state_batch(0, 200)
    b["lateness_s"] = [0.0] * 200
    b["compute_s"] = [1e-3] * 200  # slower than the period, but nothing is late in lockstep
    w.feed("state", b)
    timing = dict(w.panel(alive=True)["view"]["timing"])
    assert timing["overruns"] == "0" and timing["lateness max"] == "0 µs"


@pytest.mark.parametrize("value", [None, float("nan")])
def test_missing_numbers_show_a_dash(value: float | None) -> None:
    w = Window()
    w.feed_status({"t_s": 0.0, "loop_timing": {"lateness": {"p99_us": value}, "overruns": value}})
    timing = dict(w.panel(alive=False)["view"]["timing"])
    assert timing["lateness p99"] == "—" and timing["overruns"] == "—"
