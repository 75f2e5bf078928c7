"""RSS of the MCAP logger alone over a long simulated session: the I/O process's memory (issue #16).

Each configuration runs in its own child process (a fresh heap). The child feeds a
:class:`~anklebot_hil.io.mcap_log.McapLogger` the rows of a 2 kHz session (random values of the real
record layout) plus two CAN frames per cycle, drains it every 1 000 cycles and flushes it every
0.5 simulated s (as the logger thread does every 0.5 s wall at real time). Printed per configuration:
RSS and Python's allocated-block count each simulated minute, the chunk count, and the least-squares
slope of RSS after the first minute, in MB per 10 simulated minutes (the issue's limit: 1).

- ``old``: chunk indexes as mcap's objects, glibc's dynamic mmap threshold (the code before);
- ``packed``: chunk indexes packed and spilled to a file (io/mcap_writer_patch.py), dynamic threshold;
- ``new``: packed and the threshold fixed (io/heap.py): what the I/O process does now.

Run: ``python benchmarks/mcap_writer_memory.py [--minutes 6]`` (about 12 s of wall per simulated
minute per configuration on a quiet 2-core host).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from summary_memory import rss_mb, slope_per_10min  # this script's directory is on sys.path

CONFIGS = {"old": (False, False), "packed": (True, False), "new": (True, True)}
CYCLES_PER_MIN = 120_000


def child(minutes: float, pack: bool, fix_threshold: bool, logdir: str) -> dict:
    import anklebot_hil.io.mcap_log as mcap_log
    from anklebot_hil.core.record import COL, RecordRing, n_fields
    from anklebot_hil.device.profile import load_profile
    from anklebot_hil.io.heap import fix_mmap_threshold
    from anklebot_hil.io.ports import CanFrameLog

    if fix_threshold:
        fix_mmap_threshold()
    if not pack:
        mcap_log.pack_chunk_indexes = lambda _w, **_kw: None  # type: ignore[assignment]
    ring = RecordRing(1 << 15)
    can = CanFrameLog()
    md = mcap_log.build_session_metadata(load_profile(), user=1, experiment=1, device_id="mem", config={})
    logger = mcap_log.McapLogger(ring, logdir, "mem", md, can=can)
    logger.start()
    logger._stop.set()  # drive it by hand, in simulated time
    assert logger._thread is not None
    logger._thread.join()
    logger._thread = None
    base = np.random.default_rng(0).normal(size=(2000, n_fields()))
    cyc, t_col, f_col, s_col = COL["cycle"], COL["t_s"], COL["flags"], COL["severity"]
    samples: list[tuple[float, float, int]] = []
    c = 0
    total = int(minutes * CYCLES_PER_MIN)
    while c < total:
        for i in range(c, c + 1000):
            row = ring.slot()
            row[:] = base[i % 2000]
            row[cyc], row[t_col], row[f_col], row[s_col] = i, i * 5e-4, 0, 0
            ring.commit()
            can.log_rx(i * 5e-4, 0x101, b"\x01\x02\x03\x04\x05\x06\x07\x08")
            can.log_tx(i * 5e-4, 0x201, b"\x01\x02\x03\x04\x05\x06\x07\x08")
        c += 1000
        logger.drain()
        logger._flush()  # every 0.5 simulated s
        if c % CYCLES_PER_MIN == 0:
            samples.append((c / CYCLES_PER_MIN, rss_mb(), sys.getallocatedblocks()))
    w = logger._writer
    chunks = w._Writer__statistics.chunk_count if w is not None else -1  # type: ignore[attr-defined]
    logger.close()
    return {"samples": samples, "chunks": chunks}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=6.0)
    ap.add_argument("--child", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        name, logdir, minutes = args.child
        pack, fix = CONFIGS[name]
        print(json.dumps(child(float(minutes), pack, fix, logdir)))
        return
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from loopunit import loop_unit

    print(f"loop unit {loop_unit():.3f} s; {args.minutes:g} simulated minutes per configuration")
    for name in CONFIGS:
        with tempfile.TemporaryDirectory() as d:
            out = subprocess.run(
                [sys.executable, __file__, "--child", name, d, str(args.minutes)],
                capture_output=True,
                text=True,
                check=True,
            ).stdout
        res = json.loads(out.strip().splitlines()[-1])
        s = res["samples"]
        rss = " ".join(f"{r:.1f}" for _, r, _ in s)
        blocks = s[-1][2] - s[0][2] if len(s) > 1 else 0
        print(
            f"{name:7s} chunks {res['chunks']:6d}  RSS MB per min: {rss}  "
            f"blocks +{blocks} after min 1  slope {slope_per_10min(s, 2.0):+.2f} MB / 10 sim min"
        )


if __name__ == "__main__":
    main()
