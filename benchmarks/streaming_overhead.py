"""Cost of streaming + logging for the realtime loop: A/B in one invocation.

    python benchmarks/streaming_overhead.py [--seconds 10] [--reps 2] [--subscribers 3] [--batch-ms 10]

  on   - ``run_emulated(realtime=True)`` with :class:`~anklebot_hil.io.outputs.Outputs`: MCAP logger
         process + Zenoh publisher thread (loopback peer on a free port, multicast off) and
         ``--subscribers`` copies of ``examples/subscriber.py`` in their own processes;
  off  - the same run with no outputs at all (no logging, no publishing).

The modes alternate (off, on, off, on, ...) so slow drifts of a shared host hit both. Prints the
loop lateness p50/p99/p99.9/max per run and pooled per mode, and the ratio of the pooled p99s
(acceptance: on/off <= 1.10). Not a test: figures to compare.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from anklebot_hil.app.session import run_emulated  # noqa: E402
from anklebot_hil.core.record import COL  # noqa: E402
from anklebot_hil.device.profile import load_profile  # noqa: E402
from anklebot_hil.io.outputs import Outputs  # noqa: E402
from anklebot_hil.io.streaming.session import free_loopback_port, write_loopback_config  # noqa: E402

SUBSCRIBER = ROOT / "examples" / "subscriber.py"
DEVICE = "anklebot01"


def pct(lat_s: np.ndarray) -> dict:
    us = lat_s[np.isfinite(lat_s)] * 1e6
    p50, p99, p999 = np.percentile(us, [50, 99, 99.9])
    return {"n": len(us), "p50_us": p50, "p99_us": p99, "p99_9_us": p999, "max_us": float(us.max())}


def run_once(
    on: bool, seconds: float, n_subs: int, batch_ms: float, tmp: Path, k: int, rt: int | None = None
) -> dict:
    prof = load_profile()
    outputs = None
    subs: list[subprocess.Popen] = []
    extra: dict = {}
    if on:
        port = free_loopback_port()
        cfg = write_loopback_config(tmp / f"zenoh{k}.json5", port)
        outputs = Outputs(
            device_id=DEVICE,
            log_dir=tmp / f"log{k}",
            metadata={"friction_feedforward": "true", "gravity_feedforward": "true", "bench": "1"},
            zenoh=True,
            zenoh_config=cfg,
            batch_ms=batch_ms,
        )
        for i in range(n_subs):  # they connect while the logger process starts
            ready = tmp / f"sub{k}_{i}.ready"
            cmd = [sys.executable, str(SUBSCRIBER), f"tcp/127.0.0.1:{port}", "--device-id", DEVICE]
            subs.append(
                subprocess.Popen(
                    [*cmd, "--ready-file", str(ready), "--connect-timeout", "60"],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.DEVNULL,
                )
            )
        deadline = time.monotonic() + 60
        while not all((tmp / f"sub{k}_{i}.ready").exists() for i in range(n_subs)):
            if time.monotonic() > deadline:
                raise RuntimeError("subscribers did not connect")
            time.sleep(0.02)
    try:
        res = run_emulated(
            prof, experiment=1, duration_s=seconds, realtime=True, outputs=outputs, rt_priority=rt
        )
    finally:
        if outputs is not None:
            closed = outputs.close()
            z = closed.get("zenoh", {})
            extra = {
                "publish_cpu_s": z.get("publish_cpu_s"),
                "safety_messages": z.get("safety_messages"),
                "zenoh_dropped": z.get("dropped"),
                "mcap_rows": closed.get("mcap_stats", {}).get("rows"),
            }
    got = []
    for p in subs:
        out, _ = p.communicate(timeout=60)
        try:
            got.append(json.loads(out)["keys"]["state"]["rows"])
        except (ValueError, KeyError):
            got.append(None)
    tm = res.summary["timing"]
    lat = res.records[:, COL["lateness_s"]]
    return {
        "mode": "on" if on else "off",
        "lateness_s": lat,
        "cycles": len(res.records),
        "overruns": tm["overruns"],
        "skipped": tm["skipped_deadlines"],
        "subscriber_rows": got,
        **extra,
    }


def fmt(name: str, s: dict, r: dict | None = None) -> str:
    line = f"{name:<10} {s['p50_us']:>8.0f} {s['p99_us']:>8.0f} {s['p99_9_us']:>9.0f} {s['max_us']:>10.0f}"
    if r is not None:
        line += f" {r['cycles']:>7d} {r['overruns']:>8d} {r['skipped']:>7d}"
        if r["mode"] == "on":
            line += f"  pub_cpu={r['publish_cpu_s']:.2f}s safety_msgs={r['safety_messages']}"
            line += f" subs_rows={r['subscriber_rows']}"
    return line


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--reps", type=int, default=2, help="pairs of (off, on) runs")
    ap.add_argument("--subscribers", type=int, default=3)
    ap.add_argument("--batch-ms", type=float, default=10.0)
    ap.add_argument("--json", default=None, help="also write the figures to this file")
    ap.add_argument(
        "--rt-priority",
        type=int,
        default=None,
        help="SCHED_FIFO priority for the loop (emulator one below), as the service runs; needs root",
    )
    a = ap.parse_args()
    print(
        f"{a.seconds:g} s per run, {a.reps} x (off, on), {a.subscribers} subscribers, "
        f"batch {a.batch_ms:g} ms, {time.strftime('%Y-%m-%d %H:%M:%S')}"
    )
    print(
        f"{'run':<10} {'p50_us':>8} {'p99_us':>8} {'p99.9_us':>9} {'max_us':>10} "
        f"{'cycles':>7} {'overruns':>8} {'skipped':>7}"
    )
    runs = []
    with tempfile.TemporaryDirectory(prefix="anklebot-bench-") as d:
        tmp = Path(d)
        for k in range(2 * a.reps):
            r = run_once(k % 2 == 1, a.seconds, a.subscribers, a.batch_ms, tmp, k, a.rt_priority)
            runs.append(r)
            print(fmt(f"{r['mode']}#{k // 2 + 1}", pct(r["lateness_s"]), r), flush=True)
    pooled = {
        m: pct(np.concatenate([r["lateness_s"] for r in runs if r["mode"] == m])) for m in ("off", "on")
    }
    print(fmt("off (all)", pooled["off"]))
    print(fmt("on (all)", pooled["on"]))
    pair = [
        pct(runs[2 * i + 1]["lateness_s"])["p99_us"] / pct(runs[2 * i]["lateness_s"])["p99_us"]
        for i in range(a.reps)
    ]
    ratio = pooled["on"]["p99_us"] / pooled["off"]["p99_us"]
    verdict = "PASS" if ratio <= 1.10 else "FAIL"
    print(
        f"p99 ratio on/off: pooled {ratio:.3f} ({verdict}, limit 1.10); "
        f"per pair {', '.join(f'{x:.3f}' for x in pair)}"
    )
    if a.json:
        Path(a.json).write_text(
            json.dumps(
                {
                    "args": vars(a),
                    "pooled": pooled,
                    "ratio_p99": ratio,
                    "pair_ratios": pair,
                    "runs": [
                        {k: v for k, v in r.items() if k != "lateness_s"} | pct(r["lateness_s"]) for r in runs
                    ],
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
