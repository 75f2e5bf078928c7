"""MCAP session log size and writer cost: the columnar layout against the older per-cycle JSON one.

One lockstep session (experiment 1, seed 1, emulated, 2 kHz) is logged twice through the daemon's own
I/O process (:class:`~anklebot_hil.io.outputs.Outputs`), once per layout (lockstep is deterministic:
the same rows and CAN frames). Prints the file size scaled to bytes per simulated hour, and the
logger's cost: the rows of the session re-written through :class:`~anklebot_hil.io.mcap_log.McapLogger`
``drain()`` in this process, in rows per second of wall time. Run:
``python benchmarks/log_size.py [--duration-s 20]``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from anklebot_hil.app.session import run_emulated
from anklebot_hil.core.record import RecordRing
from anklebot_hil.device.profile import load_profile
from anklebot_hil.io.mcap_log import McapLogger, build_session_metadata
from anklebot_hil.io.mcap_recover import load_records
from anklebot_hil.io.outputs import Outputs

LAYOUTS = ("json", "columns")


def logged_session(out: Path, layout: str, duration_s: float) -> Path:
    profile = load_profile()
    md = build_session_metadata(profile, user=1, experiment=1, device_id="bench")
    outputs = Outputs(device_id="bench", log_dir=out / layout, metadata=md, log_layout=layout)
    try:
        run_emulated(
            profile, experiment=1, duration_s=duration_s, seed=1, outputs=outputs, keep_records=False
        )
    finally:
        path = Path(outputs.close()["mcap"])
    return path


def rows_per_s(out: Path, layout: str, rows, repeat: int = 3) -> float:  # noqa: ANN001 - ndarray
    """Best of ``repeat``: rows through ``drain()`` (encode + add + compress) per second."""
    best = 0.0
    md = build_session_metadata(None, friction_feedforward=True, gravity_feedforward=True)
    for i in range(repeat):
        ring = RecordRing(len(rows) + 1)
        logger = McapLogger(ring, out / f"cost_{layout}_{i}", "cost", md, poll_period_s=3600.0, layout=layout)
        logger.start()
        for row in rows:
            ring.slot()[:] = row
            ring.commit()
        t0 = time.perf_counter()
        logger.drain()
        logger.close()
        best = max(best, len(rows) / (time.perf_counter() - t0))
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=20.0, help="simulated seconds per session")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        sizes, costs = {}, {}
        for layout in LAYOUTS:
            path = logged_session(out, layout, args.duration_s)
            rows = load_records(path)
            sizes[layout] = path.stat().st_size * 3600.0 / args.duration_s
            costs[layout] = rows_per_s(out, layout, rows[: min(len(rows), 20000)])
            print(
                f"{layout:8s}: {path.stat().st_size / 1e6:7.2f} MB for {len(rows)} cycles "
                f"({args.duration_s:g} s) = {sizes[layout] / 1e9:6.3f} GB per simulated hour at 2 kHz; "
                f"writer {costs[layout]:9.0f} rows/s"
            )
        print(
            f"columns / json: size {sizes['columns'] / sizes['json']:.3f} (target <= 0.333), "
            f"writer speed x{costs['columns'] / costs['json']:.1f}"
        )


if __name__ == "__main__":
    main()
