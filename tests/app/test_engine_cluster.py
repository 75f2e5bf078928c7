"""The Dask engine (issue #40): an external scheduler + workers give the local run's numbers, and a
worker killed mid-run loses no session. Loopback only."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pytest

from anklebot_hil.app.study import run_study
from anklebot_hil.device.profile import DEFAULT_PROFILE

pytestmark = pytest.mark.slow  # three short studies: minutes of CPU on the 2-core host

SHORT = {"users": [1, 2], "experiments": [2, 3], "duration_s": 3.0, "seed": 4, "write_logs": False}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[tuple[str, list[subprocess.Popen]]]:
    """``dask scheduler`` and two single-threaded ``dask worker`` processes (no nanny: a SIGKILL of
    one is the loss of a worker, not a restart) on 127.0.0.1."""
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    log = (tmp_path / "dask.log").open("w")
    cli = [sys.executable, "-m", "distributed.cli"]
    sched = subprocess.Popen(
        [*cli[:2], "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", str(port),
         "--dashboard-address", ":0", "--no-show"],
        stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    workers = [
        subprocess.Popen(
            [
                *cli[:2],
                "distributed.cli.dask_worker",
                addr,
                "--nthreads",
                "1",
                "--no-nanny",
                "--host",
                "127.0.0.1",
                "--dashboard-address",
                ":0",
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
        )  # fmt: skip
        for _ in range(2)
    ]
    from distributed import Client

    with Client(addr, timeout="60s") as c:
        c.wait_for_workers(2, timeout=120)
    try:
        yield addr, workers
    finally:
        for p in (*workers, sched):
            if p.poll() is None:
                p.terminate()
        for p in (*workers, sched):
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()


def test_study_on_a_scheduler_equals_the_local_run_and_survives_a_killed_worker(
    cluster: tuple[str, list[subprocess.Popen]], tmp_path: Path
) -> None:
    addr, workers = cluster
    local = run_study(DEFAULT_PROFILE, tmp_path / "local", workers=2, **SHORT)  # type: ignore[arg-type]
    remote = run_study(DEFAULT_PROFILE, tmp_path / "remote", scheduler=addr, **SHORT)  # type: ignore[arg-type]
    a = (local.parent / "observations.csv").read_bytes()
    assert a == (remote.parent / "observations.csv").read_bytes()
    obs = pd.read_csv(local.parent / "observations.csv")
    assert sorted(set(zip(obs.user, obs.experiment, strict=True))) == [(1, 2), (1, 3), (2, 2), (2, 3)]

    killed: list[int] = []

    def kill_one(done: int, total: int, key: str) -> None:
        if done and not killed:  # the first session is back: the others are running or queued on the workers
            os.kill(workers[0].pid, signal.SIGKILL)
            killed.append(workers[0].pid)

    again = run_study(DEFAULT_PROFILE, tmp_path / "killed", scheduler=addr, progress=kill_one, **SHORT)  # type: ignore[arg-type]
    assert killed and workers[0].wait(timeout=30) == -signal.SIGKILL
    assert (again.parent / "observations.csv").read_bytes() == a  # no session lost, the same numbers
    assert "failed_sessions | none" in again.read_text()
