"""SIGTERM/SIGINT sweep: each process kind x signal mode at N random moments (issue #16).

    .venv/bin/python benchmarks/signal_sweep.py [--n 20] [--kinds demo,run,firmware]
        [--modes group-term,group-int,pid-term] [--hogs 2] [--seed 0]

Moments cycle through start-up, mid-run and a second signal during shutdown, each with a random
delay. Prints one line per run, then X/N per kind and mode with the signal-to-all-gone times
(median / max, seconds and in loop units: the time of a 10^6-iteration ``s += i`` loop measured at
the start). ``--hogs 2`` runs two busy-loop processes meanwhile (timing windows are what deadlocks
need). The checks are those of ``tests/acceptance/test_shutdown_signals.py``
(tests/helpers/signal_harness.py).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import random
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from helpers.signal_harness import KINDS, MODES, MOMENTS, run_case  # noqa: E402
from loopunit import loop_unit  # noqa: E402


def _hog() -> None:
    while True:
        pass


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--hogs", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    unit = loop_unit()
    print(f"loop unit: {unit * 1e3:.1f} ms; hogs: {a.hogs}", flush=True)
    hogs = [mp.Process(target=_hog, daemon=True) for _ in range(a.hogs)]
    for h in hogs:
        h.start()
    rng = random.Random(a.seed)
    table = []
    try:
        for kind in a.kinds.split(","):
            for mode in a.modes.split(","):
                results = []
                for i in range(a.n):
                    with tempfile.TemporaryDirectory(prefix="sigsweep-") as tmp:
                        r = run_case(kind, mode, MOMENTS[i % len(MOMENTS)], Path(tmp), rng)
                    print(r.line(), flush=True)
                    results.append(r)
                ok = sum(r.ok for r in results)
                times = [r.exit_s for r in results if r.exit_s == r.exit_s]
                med = statistics.median(times) if times else float("nan")
                mx = max(times) if times else float("nan")
                table.append(
                    f"{kind:8s} {mode:10s} {ok}/{a.n} ok; exit median {med:.2f} s ({med / unit:.0f} units), "
                    f"max {mx:.2f} s ({mx / unit:.0f} units)"
                )
                print(table[-1], flush=True)
    finally:
        for h in hogs:
            h.terminate()
    print("\n".join(["", "summary:", *table]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
