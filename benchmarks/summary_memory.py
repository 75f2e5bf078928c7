"""RSS over a long lockstep demo-like session: the streamed summary (issue #16) against keeping records.

Each configuration runs in its own child process (a fresh heap) and samples its resident set size
from ``/proc/self/statm`` every simulated minute (the I/O process's RSS, with the log on, is read from
``/proc/<pid>/statm`` of this process's children and printed next to it). Printed per configuration:
the RSS samples (one per simulated minute during the run; the RSS after it is printed apart)
and the least-squares slope of the in-run samples after the warm-up, in MB per 10 simulated minutes.

- ``stream``: ``run_emulated(keep_records=False)``: what ``demo`` and ``run --json --duration`` do now;
- ``records``: the old path (the Collector keeps every record), measured in the same run, shorter.

Run: ``python benchmarks/summary_memory.py [--minutes 30] [--log-minutes 10] [--baseline-minutes 3]``
(log off and on for ``stream``, log off for ``records``). Lockstep speed is printed too (simulated /
wall seconds) and the loop unit (10^6 x ``s += i``) of the same run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from loopunit import loop_unit  # noqa: E402

PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mb(pid: int | str = "self") -> float:
    with open(f"/proc/{pid}/statm") as f:
        return int(f.read().split()[1]) * PAGE / 1e6


def children_rss_mb() -> float:
    total = 0.0
    for task in Path("/proc/self/task").iterdir():
        try:
            kids = (task / "children").read_text().split()
        except OSError:
            continue
        for pid in kids:
            with contextlib.suppress(OSError):  # exited meanwhile
                total += rss_mb(pid)
    return total


def child(minutes: float, keep: bool, log: bool) -> dict:
    from anklebot_hil.app.session import run_emulated
    from anklebot_hil.device.profile import load_profile
    from anklebot_hil.io.outputs import Outputs

    profile = load_profile()
    samples: list[tuple[float, float, float]] = []
    next_min = [0.0]

    def progress(t: float, total: float) -> None:
        if t / 60.0 >= next_min[0]:
            samples.append((t / 60.0, rss_mb(), children_rss_mb()))
            next_min[0] += 1.0

    with tempfile.TemporaryDirectory(prefix="summary-mem-") as tmp:
        outputs = None
        if log:
            from anklebot_hil.io.mcap_log import build_session_metadata

            meta = build_session_metadata(profile, user=1, experiment=1, device_id="bench", config={})
            outputs = Outputs(device_id="bench", log_dir=Path(tmp), metadata=meta)
        wall0 = time.perf_counter()
        try:
            res = run_emulated(
                profile,
                experiment=1,
                duration_s=minutes * 60.0,
                progress=progress,
                outputs=outputs,
                keep_records=keep,
            )
        finally:
            if outputs is not None:
                outputs.close()
        wall = time.perf_counter() - wall0
    after = rss_mb()  # after the run and the summary (outputs closed, records concatenated)
    return {
        "samples": samples,
        "after_mb": after,
        "wall_s": wall,
        "sim_s": res.summary["simulated_s"],
        "rows": len(res.records),
    }


def slope_per_10min(samples: list, warmup: float, idx: int = 1) -> float:
    import numpy as np

    pts = [(s[0], s[idx]) for s in samples if s[0] >= warmup and s[idx] == s[idx]]
    if len(pts) < 2:
        return float("nan")
    x, y = np.array(pts).T
    return float(np.polyfit(x, y, 1)[0] * 10.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0, help="simulated minutes of the streamed runs")
    ap.add_argument("--baseline-minutes", type=float, default=3.0, help="simulated minutes, records kept")
    ap.add_argument("--warmup", type=float, default=2.0, help="simulated minutes left out of the slope")
    ap.add_argument("--baseline-warmup", type=float, default=1.0, help="the same for the records-kept run")
    ap.add_argument(
        "--log-minutes", type=float, default=None, help="simulated minutes, log on (default --minutes)"
    )
    ap.add_argument("--only", choices=("stream-off", "stream-on", "records-off"), action="append")
    ap.add_argument("--child", nargs=3, metavar=("MINUTES", "KEEP", "LOG"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(float(a.child[0]), a.child[1] == "1", a.child[2] == "1")))
        return
    runs = {
        "records-off": (a.baseline_minutes, True, False),
        "stream-off": (a.minutes, False, False),
        "stream-on": (a.log_minutes or a.minutes, False, True),
    }
    unit = loop_unit()
    print(f"loop unit (10^6 x s += i): {unit:.3f} s; warm-up left out: {a.warmup:g} simulated min")
    for name in a.only or list(runs):
        minutes, keep, log = runs[name]
        cmd = [sys.executable, __file__, "--child", str(minutes), str(int(keep)), str(int(log))]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        s = r["samples"]
        print(
            f"\n{name}: {r['sim_s'] / 60:.1f} simulated min in {r['wall_s'] / 60:.1f} min wall "
            f"({r['sim_s'] / r['wall_s']:.2f}x real time), records kept: {r['rows']}"
        )
        print("  sim min : " + " ".join(f"{m:6.1f}" for m, _, _ in s))
        rss = " ".join(f"{v:6.1f}" for _, v, _ in s)
        print(f"  RSS MB  : {rss}   (after the run: {r['after_mb']:.1f})")
        if log:
            print("  I/O MB  : " + " ".join(f"{v:6.1f}" for _, _, v in s))
        warm = a.baseline_warmup if keep else a.warmup
        print(
            f"  slope after {warm:g} min warm-up: {slope_per_10min(s, warm):+.2f} MB per 10 simulated min",
            end="",
        )
        print(f" (I/O process {slope_per_10min(s, warm, 2):+.2f})" if log else "")


if __name__ == "__main__":
    main()
