"""Instructions per lockstep cycle, counted by valgrind: a figure that the host's noise does not move.

    .venv/bin/python benchmarks/cycle_instructions.py [--python /tmp/a/bin/python] [--vs /tmp/c/bin/python]
        [--seconds 1 2]

Runs the lockstep session (Experiment 1, user 1, seed 0, no log) for two durations under valgrind's
callgrind, on this interpreter with this checkout (or ``--python``: another interpreter with whatever
``anklebot_hil`` it has installed) and, with ``--vs``, on one more such interpreter (e.g. the compiled
build's venv), and prints

    (instructions(long) - instructions(short)) / (cycles(long) - cycles(short))

for each: the instructions of one 500 µs cycle of emulator, daemon and observers, with start-up and
warm-up cancelled out. Same session, same records (their digest is printed), so the two counts compare
one-to-one. ``OPENBLAS_NUM_THREADS=1`` (OpenBLAS's idle threads spin under valgrind) and
``PYTHONHASHSEED=0`` (the same dict layouts in every run).

An instruction count is not a time (numpy's and BLAS's instructions retire faster than the
interpreter's), but it does not drift 4x with the hour as wall-clock figures do here: use it to decide
whether a change to the cycle helped, and the A/B wall-clock benchmarks for what a user sees. Needs
``valgrind``; about 50x slower than a normal run, so simulated seconds, not minutes. Not a test:
docs/hot-path.md, "How to measure".
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

SESSION = r"""
import sys
from anklebot_hil.app.session import run_emulated
from anklebot_hil.core.record import records_digest
from anklebot_hil.device.profile import load_profile
from anklebot_hil.hot_path import hot_path_build
res = run_emulated(load_profile(), duration_s=float(sys.argv[1]), keep_records=True)
print(len(res.records), records_digest(res.records)[:16], hot_path_build().kind)
"""


def count(python: str, pythonpath: str | None, seconds: float) -> tuple[int, int, str, str]:
    """``(instructions, cycles, records digest, build)`` of one session under callgrind."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["OPENBLAS_NUM_THREADS"] = "1"
    env["PYTHONHASHSEED"] = "0"  # the same dict layouts in every run: the counts repeat
    if pythonpath:
        env["PYTHONPATH"] = pythonpath
    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run(
            ["valgrind", "--tool=callgrind", f"--callgrind-out-file={tmp}/cg.out", python, "-c", SESSION,
             str(seconds)],
            capture_output=True, text=True, cwd="/", env=env, check=False,
        )  # fmt: skip
    m = re.search(r"Collected : (\d+)", out.stderr)
    if out.returncode != 0 or m is None:
        raise SystemExit(f"{python}: the session failed under valgrind:\n{out.stderr[-2000:]}")
    cycles, digest, build = out.stdout.split()[-3:]
    return int(m.group(1)), int(cycles), digest, build


def per_cycle(python: str, pythonpath: str | None, short: float, long: float) -> tuple[float, str, str]:
    ir_s, n_s, _, _ = count(python, pythonpath, short)
    ir_l, n_l, digest, build = count(python, pythonpath, long)
    return (ir_l - ir_s) / (n_l - n_s), digest, build


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--python", help="python of an install to count instead of this checkout")
    ap.add_argument("--vs", help="python of another install to count too (e.g. the compiled venv)")
    ap.add_argument("--seconds", type=float, nargs=2, default=(1.0, 2.0), metavar=("SHORT", "LONG"))
    args = ap.parse_args()
    if shutil.which("valgrind") is None:
        print("valgrind is not installed (Debian: apt install valgrind)", file=sys.stderr)
        return 2
    short, long = args.seconds
    if not 0 < short < long:
        ap.error("--seconds SHORT LONG needs 0 < SHORT < LONG")
    runs = [("--python", args.python, None) if args.python else ("this checkout", sys.executable, str(REPO))]
    if args.vs:
        runs.append(("--vs", args.vs, None))
    results = []
    for label, python, path in runs:
        ir, digest, build = per_cycle(python, path, short, long)
        results.append(ir)
        print(f"{label:14s} {build:8s} {ir / 1e3:9.1f} k instructions per cycle   records {digest}")
    if len(results) == 2:
        print(f"--vs / this checkout: {results[1] / results[0]:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
