"""The optional mypyc build against pure Python: lockstep speed and bit-identical records, in one run.

    python3 -m venv /tmp/c && ANKLEBOT_HIL_MYPYC=1 /tmp/c/bin/pip install .      # the compiled build
    .venv/bin/python benchmarks/compiled_vs_pure.py --compiled /tmp/c/bin/python [--pairs 12] [--seconds 3]

Starts two long-lived worker processes: this checkout on this interpreter (pure Python), and the other
interpreter on whatever ``anklebot_hil`` it has installed. Each runs one warm-up session, then they
take turns (A B, B A, ...) running the same lockstep session (Experiment 1, user 1, seed 0, no log), so
both see the same host drift. Prints each side's minimum and median wall, the compiled/pure ratio
per pair (median, min, max), the build each worker reports (``anklebot_hil.hot_path``), and whether
their records are bit-identical (sha256, the wall-clock ``compute_s`` column zeroed). Also in loop units
(1 lu = a 10^6-iteration ``s += i`` loop timed in this run). Not a test: docs/hot-path.md, "The compiled
build".
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

from loopunit import loop_unit

REPO = Path(__file__).resolve().parents[1]

WORKER = r"""
import json, sys, time
from anklebot_hil.app.session import run_emulated
from anklebot_hil.core.record import records_digest
from anklebot_hil.device.profile import load_profile
from anklebot_hil.hot_path import hot_path_build
prof = load_profile()
run_emulated(prof, duration_s=0.5, keep_records=False)
for line in sys.stdin:
    t0 = time.perf_counter()
    res = run_emulated(prof, duration_s=float(line), keep_records=True)
    wall = time.perf_counter() - t0
    digest = records_digest(res.records)[:16]
    print(json.dumps({"wall": wall, "sha": digest, "build": hot_path_build().kind}), flush=True)
"""


def _worker(python: str, pythonpath: str | None) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    return subprocess.Popen(
        [python, "-c", WORKER], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd="/", env=env
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--compiled", required=True, help="python of a venv with the compiled build installed")
    ap.add_argument("--pairs", type=int, default=12)
    ap.add_argument("--seconds", type=float, default=3.0, help="simulated seconds per session")
    args = ap.parse_args()
    lu0 = loop_unit()
    pure, comp = _worker(sys.executable, str(REPO)), _worker(args.compiled, None)
    res: dict[str, list[dict]] = {"pure": [], "compiled": []}
    for i in range(args.pairs):
        order = (("pure", pure), ("compiled", comp)) if i % 2 == 0 else (("compiled", comp), ("pure", pure))
        for name, proc in order:
            assert proc.stdin is not None and proc.stdout is not None
            proc.stdin.write(f"{args.seconds}\n")
            proc.stdin.flush()
            line = proc.stdout.readline()
            if not line:
                print(f"{name} worker died (exit {proc.wait()})", file=sys.stderr)
                return 2
            res[name].append(json.loads(line))
    for proc in (pure, comp):
        assert proc.stdin is not None
        proc.stdin.close()
        proc.wait()
    lu = (lu0 + loop_unit()) / 2
    print(f"{args.pairs} pairs of {args.seconds:g} s lockstep sessions; loop unit {lu:.3f} s")
    for name, rows in res.items():
        w = [r["wall"] for r in rows]
        med = statistics.median(w)
        build = rows[0]["build"]
        print(f"  {name:8s} build {build:6s} wall min {min(w):.3f} s, median {med:.3f} s ({med / lu:.1f} lu)")
    ratios = [c["wall"] / p["wall"] for p, c in zip(res["pure"], res["compiled"], strict=True)]
    print(
        f"  compiled / pure per pair: median {statistics.median(ratios):.3f}  min {min(ratios):.3f}"
        f"  max {max(ratios):.3f}"
    )
    shas = {r["sha"] for rows in res.values() for r in rows}
    same = len(shas) == 1
    print(f"  records bit-identical: {'yes' if same else 'NO'} ({', '.join(sorted(shas))})")
    if res["compiled"][0]["build"] != "mypyc":
        print("  note: the --compiled interpreter does not run the compiled build (doctor: 'hot path')")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
