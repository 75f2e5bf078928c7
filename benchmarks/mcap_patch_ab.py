"""The MCAP writer patch against mcap's public ``Writer.add_message``: CPU time, memory, same bytes.

    .venv/bin/python benchmarks/mcap_patch_ab.py SESSION.mcap [--pairs 3]

``SESSION.mcap``: a session log, e.g. the 60 s lockstep demo's (``anklebot-hil demo -o DIR``). Its
records and CAN frames are read back once, then each configuration, in its own fresh process, A B A B,
feeds them to a :class:`~anklebot_hil.io.mcap_log.McapLogger` in simulated time (a drain every 1 000
cycles, a flush every 0.5 simulated s, as the logger thread at real time) and closes it:

- ``patched``: what the logger does (io/mcap_writer_patch.py: fast add, packed chunk indexes);
- ``public``: mcap's own ``Writer.add_message`` and chunk-index list (both patches off);
- ``packed_only``: mcap's own ``add_message``, the chunk indexes packed (the fast add alone off).

Printed per run: CPU seconds of the logging (drains, flushes and close), the peak RSS growth over
the process's state before the logger started (RSS sampled after every drain), the peak growth of
Python's allocated blocks (``sys.getallocatedblocks``; no ``tracemalloc``, whose cost
would count), the file size and its SHA-256 (the configurations write the same bytes). Not a test.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from summary_memory import rss_mb  # this script's directory is on sys.path

CONFIGS = ("patched", "public", "packed_only")


def _frames(path: str) -> list[tuple[float, int, bytes, str]]:
    from anklebot_hil.io.mcap_recover import read_session_info

    info = read_session_info(path)
    out = []
    for d, topic in (("rx", "/can/rx"), ("tx", "/can/tx")):
        out += [(m["t_s"], m["id"], bytes.fromhex(m["data_hex"]), d) for m in info.topics.get(topic, [])]
    out.sort(key=lambda f: f[0])
    return out


def child(config: str, session: str, logdir: str) -> dict:
    import anklebot_hil.io.mcap_log as mcap_log
    from anklebot_hil.core.record import COL, RecordRing
    from anklebot_hil.device.profile import load_profile
    from anklebot_hil.io.heap import fix_mmap_threshold
    from anklebot_hil.io.mcap_recover import load_records
    from anklebot_hil.io.ports import CanFrameLog

    fix_mmap_threshold()  # as the I/O process does
    if config == "public":
        mcap_log.pack_chunk_indexes = lambda _w, **_kw: None  # type: ignore[assignment]
    if config in ("public", "packed_only"):
        mcap_log.fast_add_message = lambda w: w.add_message  # type: ignore[assignment]
    rows = load_records(session)
    frames = _frames(session)
    t_col = COL["t_s"]
    ring = RecordRing(1 << 15)
    can = CanFrameLog(1 << 18)
    md = mcap_log.build_session_metadata(
        load_profile(), user=1, experiment=1, device_id="ab", config={}, extra={"start_utc": "fixed"}
    )
    when = datetime(2026, 1, 1, tzinfo=UTC)
    logger = mcap_log.McapLogger(ring, logdir, "ab", md, can=can, start_time=when)
    rss0 = peak_rss = rss_mb()
    blocks0 = sys.getallocatedblocks()
    peak_blocks = blocks0
    cpu0 = time.process_time()
    logger.start()
    logger._stop.set()  # drive it by hand, in simulated time
    assert logger._thread is not None
    logger._thread.join()
    logger._thread = None
    fi = 0
    for c0 in range(0, len(rows), 1000):
        block = rows[c0 : c0 + 1000]
        for row in block:
            ring.slot()[:] = row
            ring.commit()
        t_end = float(block[-1, t_col])
        while fi < len(frames) and frames[fi][0] <= t_end:
            t, arb, data, d = frames[fi]
            can.log_can_frame(d, t, arb, data)
            fi += 1
        logger.drain()
        logger._flush()  # every 0.5 simulated s
        peak_blocks = max(peak_blocks, sys.getallocatedblocks())
        peak_rss = max(peak_rss, rss_mb())
    path = logger.close()
    cpu = time.process_time() - cpu0
    assert path is not None
    data = Path(path).read_bytes()
    return {
        "cpu_s": cpu,
        "rss_peak_growth_mb": round(peak_rss - rss0, 2),
        "py_blocks_peak_growth": peak_blocks - blocks0,
        "rows": len(rows),
        "frames": len(frames),
        "bytes": len(data),
        "sha256": hashlib.sha256(data).hexdigest()[:16],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("session", nargs="?")
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(*args.child)))
        return
    if not args.session:
        ap.error("SESSION.mcap is required")
    res: dict[str, list[dict]] = {c: [] for c in CONFIGS}
    for _ in range(args.pairs):
        for config in CONFIGS:
            with tempfile.TemporaryDirectory() as d:
                out = subprocess.run(
                    [sys.executable, __file__, "--child", config, args.session, d],
                    capture_output=True, text=True, check=True,
                ).stdout  # fmt: skip
            r = json.loads(out.strip().splitlines()[-1])
            res[config].append(r)
            print(config, json.dumps(r))
    for config in CONFIGS:
        cpu = np.median([r["cpu_s"] for r in res[config]])
        rss = np.median([r["rss_peak_growth_mb"] for r in res[config]])
        print(f"{config:8s} median CPU {cpu:.3f} s  peak RSS growth {rss:.1f} MB")
    ratio = np.median([p["cpu_s"] / a["cpu_s"] for a, p in zip(res["patched"], res["public"], strict=True)])
    print(f"public / patched CPU, median of pairs: {ratio:.2f}")


if __name__ == "__main__":
    main()
