"""The distributed engine of the heavy jobs (``study``, ``identify --compare-study``, ``tune``): Dask.

A job's units (a study session, one session's replay in a tuning trial) are ``dask.distributed``
tasks: on a :class:`~distributed.LocalCluster` of this machine (one single-threaded worker process
per core, the default) or on an existing cluster (``--scheduler tcp://HOST:8786``; its workers need
this package installed). Each task is a pure function of its arguments (seeded), so where it ran
does not change a number. The LocalCluster's processes are forked where the platform can (Linux):
a spawned worker imports numpy, scipy and this package anew (measured 25 s to start two workers and
4.5 s to close them on the 2-core host at load 18, against 1.3 s and 0.6 s forked), which is the whole
difference to a process pool on a short study. ``DASK_DISTRIBUTED__WORKER__MULTIPROCESSING_METHOD``
overrides it. A task that raises is run once more (``retries=1``); a worker that dies
(killed, out of memory) has its tasks rescheduled by the scheduler. A task that still fails is
returned as a :class:`TaskFailure` naming it, for the job's report: nothing is silently dropped.
"""

from __future__ import annotations

import multiprocessing
import os
import uuid
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass
from types import TracebackType
from typing import Annotated, Any

import typer

#: the heavy jobs' engine (app/engine.py): a LocalCluster by default, or an existing Dask scheduler
ClusterOpt = Annotated[
    bool,
    typer.Option(
        "--cluster", help="run on a Dask LocalCluster, one worker per core (the default)", show_default=False
    ),
]
SchedulerOpt = Annotated[
    str | None,
    typer.Option(
        "--scheduler",
        help="run on the existing Dask cluster at this address, e.g. tcp://HOST:8786",
        metavar="ADDRESS",
    ),
]
#: a task is tried this many times in all (Dask's ``retries`` is the number of extra tries)
TRIES = 2
#: the environment variable through which Dask's own config picks the workers' start method
_METHOD_ENV = "DASK_DISTRIBUTED__WORKER__MULTIPROCESSING_METHOD"
#: how long to wait for an existing scheduler to answer before saying it is unreachable
CONNECT_TIMEOUT_S = 10.0


class EngineError(RuntimeError):
    """The cluster could not be started or reached (one line)."""


@dataclass(frozen=True)
class TaskFailure:
    """A task that failed every try: its key and the last error (one line)."""

    key: str
    error: str


class Engine:
    """A Dask client on a LocalCluster (``scheduler=None``) or on the scheduler at ``scheduler``."""

    def __init__(self, scheduler: str | None = None, workers: int | None = None) -> None:
        self.scheduler = scheduler
        self.workers = workers
        self.client: Any = None
        self._cluster: Any = None

    def __enter__(self) -> Engine:
        import dask
        from distributed import Client, LocalCluster

        # a worker that died with a task is the task's failure; the workers' statistical profiler (a
        # stack walk every 10 ms under the GIL) is of no use to a simulation and costs it time
        dask.config.set(
            {"distributed.scheduler.allowed-failures": TRIES - 1, "distributed.worker.profile.enabled": False}
        )
        if "fork" in multiprocessing.get_all_start_methods() and not os.environ.get(_METHOD_ENV):
            dask.config.set({"distributed.worker.multiprocessing-method": "fork"})
        if self.scheduler is not None:
            try:
                self.client = Client(self.scheduler, timeout=f"{CONNECT_TIMEOUT_S}s")
            except (OSError, TimeoutError, ValueError) as exc:
                reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
                raise EngineError(f"scheduler {self.scheduler} unreachable: {reason}") from None
        else:
            n = self.workers or max(1, os.cpu_count() or 1)
            self._cluster = LocalCluster(
                n_workers=n,
                threads_per_worker=1,
                processes=True,
                dashboard_address="127.0.0.1:0",  # loopback, any free port
                host="127.0.0.1",
                silence_logs=40,  # errors only: a study's progress bar owns the terminal
            )
            self.client = Client(self._cluster)
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self.client is not None:
            self.client.close()
        if self._cluster is not None:
            self._cluster.close()

    @property
    def executor(self) -> Executor:
        """A ``concurrent.futures`` view of the cluster (the report draws its figures there)."""
        ex: Executor = self.client.get_executor(pure=False)
        return ex

    def map(
        self, fn: Callable[..., Any], args: Sequence[tuple[Any, ...]], keys: Sequence[str]
    ) -> Iterator[tuple[str, Any]]:
        """``fn(*a)`` for each of ``args`` as tasks; ``(key, result or TaskFailure)`` as they complete."""
        from distributed import as_completed

        futs = [
            self.client.submit(fn, *a, key=f"{k}-{uuid.uuid4().hex}", retries=TRIES - 1, pure=False)
            for a, k in zip(args, keys, strict=True)
        ]
        name_of = {f.key: k for f, k in zip(futs, keys, strict=True)}
        for fut in as_completed(futs):
            key = name_of[fut.key]
            if fut.status == "finished":
                yield key, fut.result()
            else:
                exc = fut.exception()
                msg = str(exc).splitlines()[0] if exc is not None and str(exc) else type(exc).__name__
                yield key, TaskFailure(key, f"{type(exc).__name__}: {msg}")
            fut.release()

    def run(self, fn: Callable[..., Any], args: Sequence[tuple[Any, ...]], keys: Sequence[str]) -> list[Any]:
        """:meth:`map`, results in the order of ``args``."""
        got = dict(self.map(fn, args, keys))
        return [got[k] for k in keys]
