"""The scripted newcomer run of issue #39, through the installed ``anklebot-hil`` command only.

In a fresh directory, with every default a new user would get:

1. ``identify all --user 3 --seed S`` into the default profile (friction too: the default profile's
   is not identified yet), timed against the 3 min budget;
2. ``demo --profile identification/identified.toml --emulator-profile <default> --plant-seed S --user 3``:
   the identified profile on the plant it was identified on (lockstep);
3. ``sessions list --user 3`` finds that session (the catalogue ``runs/sessions.duckdb``);
4. ``export SESSION --format parquet`` and ``--format mat``; both read back equal to the MCAP
   (``load_records``: every record column bit for bit, NaN where missing).

Prints each step's wall and CPU time and the host's load average before and after. Exit 1 if a step fails or
the identification takes 180 s or more. Run: ``python benchmarks/newcomer_run.py [--seed 9] [--keep DIR]``.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import scipy.io

from anklebot_hil.core.record import COL, record_fields
from anklebot_hil.device.profile import DEFAULT_PROFILE
from anklebot_hil.io.mcap_recover import load_records

BUDGET_S = 180.0
CLI = str(Path(sys.executable).with_name("anklebot-hil"))


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def step(name: str, args: list[str], cwd: Path) -> tuple[float, str]:
    """Run one command; print its wall time and its CPU time (user + system, a figure the host's
    load does not inflate the way it does the wall time)."""
    t0, c0 = time.monotonic(), _children_cpu_s()
    res = subprocess.run([CLI, *args], cwd=cwd, capture_output=True, text=True)
    dt, cpu = time.monotonic() - t0, _children_cpu_s() - c0
    print(f"{name}: {dt:.1f} s wall, {cpu:.1f} s CPU (exit {res.returncode}): anklebot-hil {' '.join(args)}",
          flush=True)  # fmt: skip
    if res.returncode != 0:
        sys.exit(f"{name} failed:\n{res.stdout[-2000:]}\n{res.stderr[-2000:]}")
    return dt, res.stdout


def same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    a64, b64 = np.ascontiguousarray(a, np.float64), np.ascontiguousarray(b, np.float64)
    return a64.shape == b64.shape and bool(np.array_equal(a64.view(np.uint64), b64.view(np.uint64)))


def compare(mcap: Path, out: Path) -> None:
    """Parquet and .mat per-cycle tables against the MCAP's records, every column."""
    records = load_records(mcap)
    cyc = pq.read_table(out / f"{mcap.stem}.cycles.parquet")
    mat = scipy.io.loadmat(out / f"{mcap.stem}.mat", simplify_cells=True)["cycles"]
    bad = []
    for name in record_fields():
        want = records[:, COL[name]]
        got_pq = cyc.column(name).cast("float64").fill_null(np.nan).to_numpy()
        if not (same_bits(got_pq, want) or np.array_equal(got_pq, want, equal_nan=True)):
            bad.append(f"parquet:{name}")
        if not same_bits(np.atleast_1d(mat[name]), want):
            bad.append(f"mat:{name}")
    print(f"read back: {len(records)} cycles x {len(record_fields())} columns; parquet and .mat", end=" ")
    if bad:
        sys.exit(f"differ from the MCAP in {', '.join(bad)}")
    print("equal to the MCAP")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=9, help="plant seed (the robot and users identified)")
    ap.add_argument("--demo-duration", type=float, default=20.0, help="demo seconds (lockstep)")
    ap.add_argument("--keep", type=Path, help="work in this directory and keep it")
    a = ap.parse_args()
    work = a.keep or Path(tempfile.mkdtemp(prefix="newcomer-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} ({os.cpu_count()} CPUs)")
    t_id, _ = step("identify", ["identify", "all", "--user", "3", "--seed", str(a.seed)], work)
    prof = work / "identification" / "identified.toml"
    if not prof.is_file():
        sys.exit("identify wrote no identified.toml")
    demo = ["demo", "--profile", str(prof), "--emulator-profile", str(DEFAULT_PROFILE)]
    demo += ["--plant-seed", str(a.seed), "--user", "3", "--duration", str(a.demo_duration), "--json"]
    step("demo", demo, work)
    _, listing = step("sessions list", ["sessions", "list", "--user", "3"], work)
    rows = [ln.split("\t") for ln in listing.splitlines()[1:] if ln.strip()]
    if len(rows) != 1 or rows[0][1] != "3":
        sys.exit(f"sessions list --user 3: expected the one demo session, got {rows}")
    mcap = Path(rows[0][-1])
    mcap = mcap if mcap.is_absolute() else work / mcap
    print(f"found: {mcap.name} (user {rows[0][1]}, profile {rows[0][4]}, {rows[0][5]} s)")
    for fmt in ("parquet", "mat"):
        step(f"export {fmt}", ["export", str(mcap), "--format", fmt, "--out", "export"], work)
    compare(mcap, work / "export")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    verdict = "within" if t_id < BUDGET_S else "OVER"
    print(f"identify user 3 only: {t_id:.1f} s, {verdict} the {BUDGET_S:.0f} s budget")
    if a.keep is None:
        shutil.rmtree(work, ignore_errors=True)
    if t_id >= BUDGET_S:
        sys.exit(1)


if __name__ == "__main__":
    main()
