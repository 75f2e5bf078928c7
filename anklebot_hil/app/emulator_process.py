"""The emulator in its own process for ``demo --realtime``: the daemon's loop keeps its GIL to itself.

The parent creates a shared-memory CAN link (:mod:`anklebot_hil.device.shm_bus`) for the control bus
(the real protocol) and a shared-memory sim link (:mod:`anklebot_hil.device.shm_sim_link`): across
processes the daemon cannot read the firmware object, so the ground truth and the patient's display
cross as values in a small block of their own (until round 13 of issue #11 they crossed as
SIM_TRUTH_A/B and SIM_DISPLAY frames on a second link, a quarter of the realtime cycle). A ``spawn``
child (never ``fork`` a process that runs threads) attaches to both, builds
:class:`~firmware_sim.firmware.Firmware` on them and ticks it on its own absolute deadlines
(:meth:`~firmware_sim.firmware.Firmware.run_realtime`) from :meth:`EmulatorProcess.go` until
:meth:`EmulatorProcess.stop`; its final ``stats()`` (with the tick timing) come back on a queue for
the run summary's ``firmware`` section.

Signals: like the I/O child (:mod:`anklebot_hil.io.io_process`), the emulator child ignores SIGINT and
SIGTERM (a Ctrl-C or ``kill -TERM -PGID`` reaches the whole group) and is started with both blocked,
so a signal during its imports cannot kill it. The parent stops it in order: after the daemon's loop
has finished (and ramped the torque to zero when a signal stopped the run), so the plant keeps
answering until the motor is disabled.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import time
from collections.abc import Callable
from typing import Any

from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ
from anklebot_hil.device.profile import Profile
from anklebot_hil.device.shm_bus import (
    DEFAULT_CAPACITY,
    RX_POOL,
    ShmBus,
    ShmLinkSpec,
    attach_link,
    create_link,
)
from anklebot_hil.device.shm_sim_link import ShmSimLinkSpec, attach_sim_link, create_sim_link
from anklebot_hil.process.signals import ignore_stop_signals, stop_signals_blocked

_CTX = mp.get_context("spawn")
START_TIMEOUT_S = 60.0  # the child's imports (numpy, scipy, cantools) on a loaded host
STOP_TIMEOUT_S = 5.0
DEFAULT_SPIN_S = 0.0  # sleep-only ticks: spinning would take CPU from the daemon on a small host


class _StopOrOrphaned:
    """What the child's tick loop polls: the parent's stop event, or the parent has died (SIGKILL: nobody
    would ever set the event, and this child ignores SIGTERM). The parent check runs every
    ``every`` polls (0.1 s at 2 kHz), like the I/O child's (:mod:`anklebot_hil.io.io_process`)."""

    def __init__(self, event: Any, every: int = 200) -> None:
        self.event = event
        self.parent = os.getppid()
        self.every = every
        self._n = 0
        self.orphaned = False

    def is_set(self) -> bool:
        self._n += 1
        if self._n >= self.every:
            self._n = 0
            if os.getppid() != self.parent:
                self.orphaned = True
        return self.orphaned or self.event.is_set()


def _child(
    profile: Profile,
    user: int,
    seed: int,
    rate_hz: float,
    faults: list[str],
    ctl: ShmLinkSpec,
    sim: ShmSimLinkSpec,
    go: Any,
    stop: Any,
    out: Any,
    spin_s: float,
    rt_priority: int | None,
    cpus: frozenset[int] | None,
) -> None:
    ignore_stop_signals()  # the parent stops this child in order (see the module docstring)
    from firmware_sim.faults import FaultPlan
    from firmware_sim.firmware import Firmware

    stopped = _StopOrOrphaned(stop)
    bus = attach_link(ctl, rx_pool=RX_POOL)  # the firmware decodes each frame before the next
    try:
        sim_link = attach_sim_link(sim)
    except BaseException:
        bus.shutdown()
        raise
    try:
        try:
            fw = Firmware(
                profile,
                user,
                bus,
                sim_link=sim_link,
                seed=seed,
                rate_hz=rate_hz,
                faults=FaultPlan.parse(faults),
            )
        except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises it
            out.put(("error", f"{type(exc).__name__}: {exc}"))
            return
        out.put(("ready", None))
        while not go.wait(0.1):
            if stop.is_set() or os.getppid() != stopped.parent:
                out.put(("stats", fw.stats()))
                return
        if rt_priority is not None:
            _try_fifo(rt_priority)
        if cpus:
            _try_pin(cpus)
        cpu0 = time.process_time()
        timing = fw.run_realtime(stopped, spin_s=spin_s)
        timing["cpu_s"] = time.process_time() - cpu0  # what ticking cost this process (benchmarks)
        stats = fw.stats()
        stats["timing"] = timing
        stats["process"] = "spawn"
        stats["cpus"] = sorted(os.sched_getaffinity(0))  # where it ticked (EmulatorProcess ``cpus``)
        stats["tx_ring_full"] = bus.tx_full
        if stopped.orphaned:
            return  # nobody to report to
        out.put(("stats", stats))
    finally:
        bus.shutdown()
        sim_link.close()


def _try_fifo(priority: int) -> None:
    import warnings

    from anklebot_hil.loop.rt import set_fifo

    try:
        set_fifo(priority)
    except OSError as exc:
        warnings.warn(f"emulator: SCHED_FIFO {priority} not permitted ({exc}); SCHED_OTHER", stacklevel=2)


def _try_pin(cpus: frozenset[int]) -> None:
    import warnings

    from anklebot_hil.loop.rt import pin_cpus

    try:
        pin_cpus(tuple(sorted(cpus)))
    except (OSError, ValueError) as exc:
        warnings.warn(f"emulator: cannot pin to CPUs {sorted(cpus)} ({exc})", stacklevel=2)


class EmulatorProcess:
    """Parent side: the daemon's ends of the CAN link and the sim link, and the child running the firmware.

    ``start()`` -> ``wait_ready()`` -> ``go()`` (the firmware starts ticking) -> ``stop()`` (returns
    its stats) -> ``close()`` (unlinks the shared memory). Also a context manager (``close`` on exit).
    """

    def __init__(
        self,
        profile: Profile,
        *,
        user: int = 1,
        seed: int = 0,
        rate_hz: float = DEFAULT_RATE_HZ,
        faults: list[str] | None = None,
        spin_s: float = DEFAULT_SPIN_S,
        rt_priority: int | None = None,
        capacity: int = DEFAULT_CAPACITY,
        cpus: frozenset[int] | None = None,
    ) -> None:
        from firmware_sim.faults import FaultPlan

        FaultPlan.parse(faults or [])  # a bad spec fails here, in the parent, before a child exists
        self.bus, ctl = create_link(capacity, rx_pool=RX_POOL)  # the daemon keeps no received message
        try:
            self.sim_link, sim = create_sim_link()  # the daemon's SimLink (truth in, display out)
        except BaseException:
            self.bus.shutdown()
            raise
        self.channel = ctl.name
        self.cpus = cpus  # where the child ticks (None: anywhere); the daemon's loop keeps the others
        self._go = _CTX.Event()
        self._stop = _CTX.Event()
        self._out = _CTX.Queue()
        self.stats: dict[str, Any] = {}
        self.proc = _CTX.Process(
            target=_child,
            args=(profile, user, seed, rate_hz, list(faults or []), ctl, sim, self._go, self._stop, self._out,
                  spin_s, rt_priority, cpus),
            name="anklebot-emulator",
            daemon=False,
        )  # fmt: skip

    @classmethod
    def beside_the_loop(
        cls, profile: Profile, *, rt_priority: int | None, split_cpus: bool = True, **kwargs: Any
    ) -> EmulatorProcess:
        """The ``demo --realtime`` arrangement for a loop on SCHED_FIFO ``rt_priority`` (None: SCHED_OTHER):
        the child ticks one priority below it and, with ``split_cpus`` and two or more CPUs, on CPUs of
        its own (:func:`~anklebot_hil.loop.rt.split_cpus`; the loop then takes :meth:`loop_cpus`)."""
        from anklebot_hil.loop.rt import split_cpus as cpu_split

        split = cpu_split(os.sched_getaffinity(0)) if split_cpus and rt_priority is not None else None
        return cls(
            profile,
            rt_priority=rt_priority - 1 if rt_priority is not None else None,
            cpus=split[1] if split is not None else None,
            **kwargs,
        )

    def loop_cpus(self) -> set[int] | None:
        """The CPUs left to the loop's process when the child has its own (None: nothing pinned)."""
        return os.sched_getaffinity(0) - self.cpus if self.cpus else None

    def start(self) -> None:
        with stop_signals_blocked():  # the child inherits the mask until it ignores them itself
            self.proc.start()

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S, stop: Callable[[], bool] | None = None) -> bool:
        """Until the child has built the firmware (True); raises RuntimeError if it could not.

        False if ``stop()`` became true first (SIGTERM during start-up): the child, which has not
        ticked yet, is then killed at once (:meth:`abort`) instead of finishing its imports."""
        deadline = time.monotonic() + timeout_s
        while True:
            if stop is not None and stop():
                self.abort()
                return False
            try:
                kind, detail = self._out.get(timeout=0.05)
                break
            except queue.Empty:
                if not self.proc.is_alive():
                    raise RuntimeError(
                        f"emulator process exited during start-up (exit code {self.proc.exitcode})"
                    ) from None
                if time.monotonic() > deadline:
                    raise RuntimeError(f"emulator process did not start within {timeout_s:g} s") from None
        if kind != "ready":
            raise RuntimeError(f"emulator process failed to start: {detail}")
        return True

    def abort(self) -> None:
        """Kill a child that has not started ticking (nothing was simulated, nothing to report)."""
        self.proc.kill()
        self.proc.join(2.0)
        self.stats = {"aborted": "stopped before the emulator started"}

    def go(self) -> None:
        """The firmware starts ticking on its own deadlines."""
        self._go.set()

    def stop(self, timeout_s: float = STOP_TIMEOUT_S) -> dict[str, Any]:
        """Stop the firmware, collect its final stats (``{}`` and an ``error`` entry if it did not
        answer in time; it is then killed: it ignores SIGTERM)."""
        if not self.proc.is_alive() and self._out.empty():
            self.stats = {"error": f"emulator process exited early (exit code {self.proc.exitcode})"}
            return self.stats
        self._stop.set()
        try:
            kind, detail = self._out.get(timeout=timeout_s)
            self.stats = detail if kind == "stats" else {"error": str(detail)}
        except queue.Empty:
            self.stats = {"error": f"emulator process did not report its stats within {timeout_s:g} s"}
        self.proc.join(timeout_s)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(2.0)
        return self.stats

    def close(self) -> None:
        """Stop the child if it still runs, then close and unlink both links (this side owns them)."""
        if self.proc.is_alive():
            self.stop()
        self._out.close()
        self._out.join_thread()
        self.bus.shutdown()
        self.sim_link.close()

    def __enter__(self) -> EmulatorProcess:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


__all__ = ["EmulatorProcess", "ShmBus"]
