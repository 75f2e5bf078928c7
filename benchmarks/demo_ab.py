"""Issue #11's demo acceptance in one run: the lockstep demo of an earlier commit against this code.

    .venv/bin/python benchmarks/demo_ab.py [--before 57ca55e] [--after-python /tmp/c/bin/python] [--pairs 3]

Checks out ``--before`` (default 57ca55e, the code before issue #11) in a temporary ``git worktree``
and runs ``anklebot-hil demo --json`` (Experiment 1, 60 s lockstep, log on; ``--seconds`` to change)
from it and from the "after" side in turn, B A B A..., so both see the same host drift:

- before: the worktree on this interpreter (``PYTHONPATH``; this venv's packages);
- after: this checkout on this interpreter, or with ``--after-python`` whatever ``anklebot_hil`` that
  interpreter has installed (e.g. a compiled wheel: ``ANKLEBOT_HIL_MYPYC=1 pip install .``), run from
  a temporary directory so the checkout does not shadow it.

Prints per pair: the process's wall time (start-up and close included), the ratio after/before, the
summary's daemon compute p50, and the after side's wall in loop units. Two loop units, each timed
just before and just after that run: a 10^6-iteration ``s += i`` loop in a function
(:func:`loopunit.loop_unit`, the other benchmarks' unit) and the same loop at module level
(:func:`loopunit.module_loop_unit`, about 2.3x slower: name look-ups in a dict), each the best of 3.
The issue does not say which one it meant; both are printed, and so is filterpy's predict+update
timed beside them, whose ratio to the loop the issue also gives: the ratio names the issue's loop
(:func:`loopunit.issue_ratio_match`). Also the largest relative difference of the summary's NRMSE
between the two sides (the demo's streaming summary sums in another order than the earlier code,
~1e-15; the records are bit-identical: docs/hot-path.md, "Correctness").
Not a test.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from loopunit import filterpy_step_us, issue_ratio_match, loop_unit, module_loop_unit

REPO = Path(__file__).resolve().parents[1]
DEMO = (
    "import sys; from anklebot_hil.app.cli import main; "
    "sys.argv = ['anklebot-hil', 'demo', '--json'] + sys.argv[1:]; main()"
)


def run_demo(python: str, cwd: Path, pythonpath: Path | None, args: list[str]) -> dict:
    """One demo process: its wall and CPU time, and its JSON summary."""
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([python, "-c", DEMO, *args], cwd=cwd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"demo failed in {cwd} (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
    out = proc.stdout
    summary = json.loads(out[out.index("{") :])
    cpu = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
    return {"wall": wall, "cpu": cpu, "summary": summary}


def lu_pair() -> tuple[float, float, float]:
    """Both loop units, each the best of 3 (a preempted loop reads slow), and filterpy's step in µs."""
    return min(loop_unit() for _ in range(3)), min(module_loop_unit() for _ in range(3)), filterpy_step_us()


def nrmse_rel_diff(a: dict, b: dict) -> float | None:
    """Largest relative difference of the NRMSEs both summaries have (by mode, estimator, model);
    None when they share none (a demo shorter than its dropped transient has no table)."""

    def table(s: dict) -> dict:
        return {(e["mode"], e["estimator"], e["model"]): e["nrmse"] for e in s.get("estimators") or []}

    ta, tb = table(a), table(b)
    diffs = [abs(ta[k] - tb[k]) / abs(ta[k]) for k in ta.keys() & tb.keys() if ta[k] and tb[k] is not None]
    return max(diffs) if diffs else None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--before", default="57ca55e", help="the earlier commit (default: before issue #11)")
    ap.add_argument("--after-python", default=None, help="interpreter with the 'after' install")
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=None, help="demo duration (default: Experiment 1, 60 s)")
    a = ap.parse_args()
    if a.pairs < 1:
        ap.error("--pairs must be >= 1")
    extra = ["--duration", f"{a.seconds:g}"] if a.seconds is not None else []
    with tempfile.TemporaryDirectory(prefix="demo-ab-") as tmp:
        tree = Path(tmp) / "before"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(tree), a.before],
                       check=True, capture_output=True)  # fmt: skip
        try:
            rows = pairs(a, tree, Path(tmp), extra)
        finally:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)], check=False)
    report(rows, a)


def pairs(a: argparse.Namespace, tree: Path, tmp: Path, extra: list[str]) -> list[dict]:
    rows = []
    after_cwd, after_path = (tmp, None) if a.after_python else (REPO, REPO)
    for k in range(a.pairs):
        before = run_demo(sys.executable, tree, tree, ["-o", str(tmp / f"b{k}"), *extra])
        fn0, mod0, fp0 = lu_pair()
        after_args = ["-o", str(tmp / f"a{k}"), *extra]
        after = run_demo(a.after_python or sys.executable, after_cwd, after_path, after_args)
        fn1, mod1, fp1 = lu_pair()
        lu = ((fn0 + fn1) / 2, (mod0 + mod1) / 2, (fp0 + fp1) / 2)
        rows.append({"before": before, "after": after, "lu": lu})
        b, f = before["wall"], after["wall"]
        print(f"pair {k + 1}: before {b:6.2f} s, after {f:6.2f} s, ratio {f / b:.3f}", flush=True)
    return rows


def report(rows: list[dict], a: argparse.Namespace) -> None:
    med = statistics.median

    def p50(r: dict) -> float:
        return float(r["summary"]["timing"]["compute"]["p50_us"])

    after_build = rows[0]["after"]["summary"].get("hot_path", "pure")
    after = a.after_python or REPO
    print(f"\nbefore {a.before} (a worktree, this interpreter); after: {after} ({after_build})")
    print(f"{'pair':>4} {'before s':>9} {'after s':>8} {'ratio':>6} {'cpu ratio':>9} "
          f"{'p50 before':>10} {'after':>6} {'ratio':>6}  {'lu fn':>6} {'lu mod':>6}  "
          f"{'after lu fn':>11} {'lu mod':>6}")  # fmt: skip
    for k, r in enumerate(rows, 1):
        b, f = r["before"], r["after"]
        lf, lm, _ = r["lu"]
        print(
            f"{k:>4} {b['wall']:>9.2f} {f['wall']:>8.2f} {f['wall'] / b['wall']:>6.3f} "
            f"{f['cpu'] / b['cpu']:>9.3f} "
            f"{p50(b):>10.0f} {p50(f):>6.0f} {p50(f) / p50(b):>6.2f}  {lf:>6.3f} {lm:>6.3f}  "
            f"{f['wall'] / lf:>11.0f} {f['wall'] / lm:>6.0f}"
        )
    ratios = [r["after"]["wall"] / r["before"]["wall"] for r in rows]
    p50s = [p50(r["after"]) / p50(r["before"]) for r in rows]
    print(
        f"wall ratio median {med(ratios):.3f} ({1 / med(ratios):.2f}x faster; min {min(ratios):.3f}, "
        f"max {max(ratios):.3f}); compute p50 ratio median {med(p50s):.2f} (max {max(p50s):.2f})"
    )
    lu_fn = [r["after"]["wall"] / r["lu"][0] for r in rows]
    lu_mod = [r["after"]["wall"] / r["lu"][1] for r in rows]
    print(f"after side in loop units, median: {med(lu_fn):.0f} (function loop), {med(lu_mod):.0f} (module)")
    print(issue_ratio_match(*(med(r["lu"][i] for r in rows) for i in range(3))))
    found = (nrmse_rel_diff(r["before"]["summary"], r["after"]["summary"]) for r in rows)
    diffs = [d for d in found if d is not None]
    shown = f"{max(diffs):.1e}" if diffs else "n/a (no estimator table)"
    print(f"summary NRMSE, largest relative difference before/after: {shown}")


if __name__ == "__main__":
    main()
