"""``study`` on the Dask LocalCluster (this tree) vs the process pool of another tree (main's), the
same run: wall times, their ratio, and whether ``observations.csv`` is byte-identical.

    git -C /work/main worktree add --detach /tmp/main-tree main
    .venv/bin/python benchmarks/engine_vs_pool.py --pool-tree /tmp/main-tree [--users 1-2 --duration 10]

The pool tree runs with this venv's packages but its own ``anklebot_hil`` (the editable finder of
this venv is taken out of ``sys.meta_path``). Runs alternate (pool, dask, pool, dask, ...).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
BOOT = (
    "import sys; sys.meta_path[:] = "
    "[f for f in sys.meta_path if 'editable' not in getattr(f, '__module__', '')]; "
    "sys.path.insert(0, {tree!r}); import anklebot_hil; assert anklebot_hil.__file__.startswith({tree!r}); "
    "from anklebot_hil.app.cli import main; sys.argv[0] = 'anklebot-hil'; main()"
)


def run(tree: Path, out: Path, args: list[str]) -> float:
    cmd = [sys.executable, "-c", BOOT.format(tree=str(tree)), "study", "-o", str(out), "--no-logs", *args]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pool-tree", type=Path, required=True)
    ap.add_argument("--users", default="1-2")
    ap.add_argument("--experiments", default="1,2,3")
    ap.add_argument("--duration", default="10")
    ap.add_argument("--repeats", type=int, default=1)
    a = ap.parse_args()
    args = ["--users", a.users, "--experiments", a.experiments, "--duration", a.duration]
    walls: dict[str, list[float]] = {"pool": [], "dask": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(a.repeats):
            for name, tree in (("pool", a.pool_tree.resolve()), ("dask", HERE)):
                walls[name].append(run(tree, Path(tmp) / f"{name}{r}", args))
                print(f"{name} run {r}: {walls[name][-1]:.1f} s wall", flush=True)
        same = (Path(tmp) / "pool0" / "observations.csv").read_bytes() == (
            Path(tmp) / "dask0" / "observations.csv"
        ).read_bytes()
    best = {k: min(v) for k, v in walls.items()}
    ratio = best["dask"] / best["pool"]
    print(
        f"study {' '.join(args)}: pool {best['pool']:.1f} s, dask LocalCluster {best['dask']:.1f} s "
        f"(best of {a.repeats}); ratio dask/pool {ratio:.2f}; observations.csv identical: {same}"
    )


if __name__ == "__main__":
    main()
