"""The CANopen path beside the DBC path (issue #37's benchmark), in one process, interleaved A B A B.

    .venv/bin/python benchmarks/canopen_vs_dbc.py [--seconds 20] [--pairs 3]

Per pair, the lockstep session (Experiment 1, user 1, seed 0, 2 kHz: what ``anklebot-hil demo`` runs,
here in-process with every record kept) on the DBC profile, then on the CANopen one (CiA 402 drive +
force sensor, SYNC per cycle, PDO codecs from the EDS). Prints per run the daemon's per-cycle compute
p50/p99 (µs, the records' ``compute_s``: read, observers, controller, supervisor, write, record) and
the wall time of the session (start-up, the CANopen NMT/SDO bring-up and the summary included), then
the medians and the CANopen/DBC wall ratio (issue #37's acceptance: within 1.2x). One warm-up run of
each first (imports, first calls). The host's load average is printed before and after: the machine
is shared. Not a test.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout

import numpy as np  # noqa: E402

from anklebot_hil.app.session import run_emulated  # noqa: E402
from anklebot_hil.core.record import COL  # noqa: E402
from anklebot_hil.device.profile import load_profile  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
PROFILES = {
    "dbc": ROOT / "device_profiles/anklebot.toml",
    "canopen": ROOT / "device_profiles/anklebot_canopen.toml",
}


def one_run(profile: object, seconds: float) -> dict[str, float]:
    """One lockstep session: compute p50/p99 (µs) and wall (s)."""
    t0 = time.perf_counter()
    res = run_emulated(profile, experiment=1, user=1, duration_s=seconds, seed=0)  # type: ignore[arg-type]
    wall = time.perf_counter() - t0
    c = res.records[:, COL["compute_s"]] * 1e6
    return {"p50": float(np.percentile(c, 50)), "p99": float(np.percentile(c, 99)), "wall": wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per session")
    ap.add_argument("--pairs", type=int, default=3)
    a = ap.parse_args()
    if a.pairs < 1 or a.seconds <= 0:
        ap.error("--pairs >= 1 and --seconds > 0")
    profiles = {k: load_profile(p) for k, p in PROFILES.items()}
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} ({os.cpu_count()} CPUs)")
    for prof in profiles.values():  # warm-up
        one_run(prof, 1.0)
    rows: dict[str, list[dict[str, float]]] = {k: [] for k in profiles}
    for k in range(a.pairs):
        for name, prof in profiles.items():
            r = one_run(prof, a.seconds)
            rows[name].append(r)
            print(f"pair {k + 1} {name:>7}: compute p50 {r['p50']:6.1f} µs, p99 {r['p99']:6.1f} µs, "
                  f"wall {r['wall']:6.2f} s", flush=True)  # fmt: skip
    med = statistics.median
    print(f"\nmedians over {a.pairs} pairs, {a.seconds:g} s sessions ({a.seconds * 2000:.0f} cycles each):")
    for name, rs in rows.items():
        p50, p99, wall = (med(r[key] for r in rs) for key in ("p50", "p99", "wall"))
        print(f"{name:>7}: compute p50 {p50:6.1f} µs, p99 {p99:6.1f} µs, wall {wall:6.2f} s")
    ratios = [c["wall"] / d["wall"] for c, d in zip(rows["canopen"], rows["dbc"], strict=True)]
    p50r = [c["p50"] / d["p50"] for c, d in zip(rows["canopen"], rows["dbc"], strict=True)]
    verdict = "within" if med(ratios) <= 1.2 else "NOT within"
    print(f"wall ratio canopen/dbc: median {med(ratios):.3f} (min {min(ratios):.3f}, max {max(ratios):.3f}), "
          f"{verdict} 1.2x; compute p50 ratio median {med(p50r):.3f}")  # fmt: skip
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
