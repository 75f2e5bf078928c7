"""SIGTERM/SIGINT to the process group or the main PID: every process exits, the log is finished.

Issue #16: SIGTERM to the whole group (systemd's default KillMode, ``timeout``, Ctrl-C) deadlocked
the demo and its I/O process on a ``multiprocessing.Event`` set from a signal handler. Each case
runs the real program in its own session and signals it at one moment (start-up, mid-run, a second
signal during shutdown); every kind meets every mode and every moment once. The full sweep (20
random moments per kind and mode) is ``benchmarks/signal_sweep.py``.
"""

from __future__ import annotations

import random
from pathlib import Path

import pytest
from helpers.signal_harness import EXIT_BOUND_S, run_case

CASES = [
    ("demo", "group-term", "mid"),
    ("demo", "group-int", "shutdown"),
    ("demo", "pid-term", "startup"),
    ("run", "group-term", "startup"),
    ("run", "group-int", "mid"),
    ("run", "pid-term", "shutdown"),
    ("firmware", "group-term", "shutdown"),
    ("firmware", "group-int", "startup"),
    ("firmware", "pid-term", "mid"),
]


@pytest.mark.parametrize(("kind", "mode", "moment"), CASES, ids=["-".join(c) for c in CASES])
def test_signal_stops_everything_in_order(tmp_path: Path, kind: str, mode: str, moment: str) -> None:
    res = run_case(kind, mode, moment, tmp_path, random.Random(f"{kind}{mode}{moment}"))
    print(res.line())
    assert res.ok, f"{res.line()}\n{res.stderr}"
    assert res.rc == 0
    assert res.exit_s < EXIT_BOUND_S
