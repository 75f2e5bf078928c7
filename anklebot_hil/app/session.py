"""Sessions: wire buses, emulator and daemon together and run them (lockstep or realtime).

This is the imperative shell used by ``anklebot-hil demo``, ``run`` and ``study``.
"""

from __future__ import annotations

import os
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, cast

import can
import numpy as np

from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ
from anklebot_hil.core.record import RecordRing, RingReader, n_fields
from anklebot_hil.device.busload import check_profile_bus_load
from anklebot_hil.device.profile import Profile
from anklebot_hil.evaluation.streaming_summary import StreamingSummary, SummaryFigures
from anklebot_hil.evaluation.summary import bus_load_dict, figures_from_records, session_summary
from anklebot_hil.io.outputs import Outputs
from anklebot_hil.loop.clock import LockstepClock, RealtimeClock
from anklebot_hil.loop.daemon import Daemon, SimLink
from anklebot_hil.loop.driver import drive
from anklebot_hil.observers.catalog import Catalog, use

if TYPE_CHECKING:
    from anklebot_hil.app.emulator_process import EmulatorProcess
    from firmware_sim.canopen_devices import CanopenEmulator
    from firmware_sim.firmware import Firmware


class Collector:
    """Reads a session's records off the hot loop: keeps them all (``keep``, for the study, identify
    and tests) and/or feeds a :class:`StreamingSummary` (``summary``, memory bounded: issue #16)."""

    def __init__(
        self, ring: RecordRing, *, keep: bool = True, summary: StreamingSummary | None = None
    ) -> None:
        self.reader: RingReader = ring.reader()
        self.chunks: list[np.ndarray] = []
        self.keep = keep
        self.summary = summary
        self._lock = threading.Lock()
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None

    def drain(self) -> None:
        with self._lock:
            rows = self.reader.read()
            if len(rows):
                if self.summary is not None:
                    self.summary.feed(rows)
                if self.keep:
                    self.chunks.append(rows)

    def start(self, period_s: float = 0.05) -> None:
        """Drain from a background thread every ``period_s``: keeps the summary's FFT work (a few ms
        per chunk of 4 s of records) off the loop thread; :meth:`stop`, :meth:`figures` end it."""

        def run() -> None:
            while not self._halt.wait(period_s):
                self.drain()

        self._thread = threading.Thread(target=run, name="collector", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._thread is not None:
            self._halt.set()
            self._thread.join(5.0)
            self._thread = None

    def figures(self) -> SummaryFigures:
        """The streaming summary's figures (stops a background drain, drains); needs ``summary``."""
        if self.summary is None:
            raise ValueError("Collector: no StreamingSummary attached")
        self.stop()
        self.drain()
        return self.summary.result()

    def records(self) -> np.ndarray:
        """All records (empty when ``keep`` is off)."""
        self.drain()
        if not self.chunks:
            return np.zeros((0, n_fields()))
        return np.concatenate(self.chunks)

    @property
    def dropped(self) -> int:
        return self.reader.dropped


@dataclass
class SessionResult:
    records: np.ndarray
    summary: dict
    extras: dict = field(default_factory=dict)


#: ``(daemon bus, firmware bus, daemon sim bus, firmware sim bus, control channel name)``
BusPair = tuple[can.BusABC, can.BusABC, can.BusABC, can.BusABC, str]


def virtual_buses(tag: str | None = None) -> BusPair:
    """Two python-can ``virtual`` channels (control + sim), each with a daemon and a firmware end."""
    tag = tag or uuid.uuid4().hex[:8]
    ctl, sim = f"anklebot-{tag}", f"anklebot-{tag}-sim"
    return (
        can.Bus(interface="virtual", channel=ctl),
        can.Bus(interface="virtual", channel=ctl),
        can.Bus(interface="virtual", channel=sim),
        can.Bus(interface="virtual", channel=sim),
        ctl,
    )


BusKind = str  # "inproc" (zero-copy, lockstep) | "virtual" (python-can, thread-safe copies) | "shm"
EmulatorKind = str  # --realtime: "process" (own GIL, shared-memory buses) | "thread" (shares the GIL)


def make_bus_pair(kind: BusKind = "inproc", tag: str | None = None) -> BusPair:
    """The one seam choosing the in-process transport: ``(d_bus, f_bus, d_sim, f_sim, channel)``.

    ``inproc`` hands frames by reference (:mod:`anklebot_hil.device.inproc_bus`; lockstep orders the two
    sides), ``virtual`` is python-can's copying, thread-safe bus, ``shm`` the cross-process
    shared-memory link (:mod:`anklebot_hil.device.shm_bus`) with both ends here (the realtime demo's
    emulator process attaches its own ends instead: :mod:`anklebot_hil.app.emulator_process`).
    """
    if kind == "virtual":
        return virtual_buses(tag)
    if kind == "shm":
        from anklebot_hil.device.shm_bus import shm_pair

        ctl_d, ctl_f = shm_pair()
        sim_d, sim_f = shm_pair()
        return ctl_d, ctl_f, sim_d, sim_f, ctl_d.channel
    if kind != "inproc":
        raise ValueError(f"bus kind {kind!r}: expected 'inproc', 'virtual' or 'shm'")
    from anklebot_hil.device.inproc_bus import inproc_pair

    tag = tag or uuid.uuid4().hex[:8]
    ctl, sim = f"anklebot-{tag}", f"anklebot-{tag}-sim"
    d_bus, f_bus = inproc_pair(ctl)
    d_sim, f_sim = inproc_pair(sim)
    return d_bus, f_bus, d_sim, f_sim, ctl


def run_emulated(
    profile: Profile,
    *,
    experiment: int = 1,
    user: int = 1,
    duration_s: float | None = None,
    rate_hz: float = DEFAULT_RATE_HZ,
    realtime: bool = False,
    seed: int = 0,
    faults: list[str] | None = None,
    observer_params: dict | None = None,
    safety: dict | None = None,
    progress: Callable[[float, float], None] | None = None,
    outputs: Outputs | None = None,
    ring_capacity: int = 1 << 16,
    sim_channel: bool = False,
    rt_priority: int | None = None,
    emulator_profile: Profile | None = None,
    stop: Callable[[], bool] | None = None,
    emulator: EmulatorKind = "process",
    keep_records: bool = True,
    plant_seed: int | None = None,
    split_cpus: bool = True,
    catalog: Catalog | None = None,
) -> SessionResult:
    """Emulator + daemon on in-process buses; returns all records and the summary.

    ``catalog``: the observer catalog the daemon runs (default: the one in force; with ``outputs``,
    pass the same one to them); put in force before the ring is sized.

    With ``keep_records=False`` (demo) the summary's figures come from a :class:`StreamingSummary` fed
    as the records are read, no record is held and memory stays flat whatever the session length
    (``SessionResult.records`` is then empty). With every record kept they are computed from the records
    at the end (:func:`~anklebot_hil.evaluation.summary.figures_from_records`, the batch reference of the
    streaming path; ``extras["figures"]``): 0.37 s instead of the streaming summary's 0.65 s for 60 s.

    Lockstep runs on the zero-copy :class:`~anklebot_hil.device.inproc_bus.InprocBus`, the threaded
    realtime demo on python-can ``virtual`` (thread-safe copies), the realtime demo's emulator process
    on shared memory (``emulator`` below); see :func:`make_bus_pair`.

    ``emulator_profile``: the profile the emulator derives its true plant from (default: ``profile``); a
    daemon running an identified profile against the lab's original robot passes the original here;
    ``plant_seed`` (lockstep and the threaded demo): the emulator's true plant from this seed instead of
    ``seed`` (see :class:`~firmware_sim.firmware.Firmware`).

    The control bus always carries the real protocol. The emulator's sim channel (truth and display)
    is a second virtual bus with ``sim_channel=True``; by default it is the in-process
    :class:`~anklebot_hil.loop.ports.SimLink`, which saves three frames per cycle (the same data).
    ``stop()`` (e.g. a :class:`~anklebot_hil.process.signals.StopFlag` set by SIGTERM) ends the run
    early: the torque is ramped to zero and the motor disabled first.

    ``emulator`` (realtime only): ``"process"`` runs the firmware in a spawned child on a shared-memory
    bus, truth and display over a shared-memory sim link (:mod:`anklebot_hil.app.emulator_process`;
    ``sim_channel`` is not for it); ``"thread"``
    runs it in a thread beside the loop on ``virtual`` (shares the GIL; kept for comparison).
    Lockstep is always in-process. With ``rt_priority`` (SCHED_FIFO), ``split_cpus`` (the default) and
    two or more CPUs, the emulator process ticks on CPUs of its own and the loop, with every Python
    thread of this process, on the last one (:func:`~anklebot_hil.loop.rt.split_cpus`); on SCHED_OTHER,
    or with False, nothing is pinned (the scheduler balances a loaded host better; benchmarks compare).
    """
    from firmware_sim.faults import FaultPlan
    from firmware_sim.firmware import Firmware

    if emulator not in ("process", "thread"):
        raise ValueError(f"emulator {emulator!r}: expected 'process' or 'thread'")
    if plant_seed is not None and realtime and emulator == "process":
        raise ValueError("plant_seed is for in-process emulators (lockstep or emulator='thread')")
    canopen = profile.can.protocol == "canopen"
    if canopen and realtime:  # the emulator process speaks the dbc protocol: the CANopen nodes run in a
        emulator = "thread"  # thread beside the loop, on python-can's virtual bus
    if catalog is not None:
        use(catalog)
    ring = outputs.ring if outputs is not None else RecordRing(ring_capacity)
    fw: Firmware | EmulatorProcess | CanopenEmulator
    d_bus: can.BusABC
    d_sim: can.BusABC | None = None
    link: SimLink | None = None
    if realtime and emulator == "process":
        from anklebot_hil.app.emulator_process import EmulatorProcess

        fw = EmulatorProcess.beside_the_loop(  # on SCHED_FIFO: the CPUs partitioned, as a lab PC would
            emulator_profile or profile,
            rt_priority=rt_priority,
            split_cpus=split_cpus,
            user=user,
            seed=seed,
            rate_hz=rate_hz,
            faults=faults,
        )
        d_bus, link, channel = fw.bus, fw.sim_link, fw.channel
        buses: tuple[can.BusABC, ...] = ()  # the EmulatorProcess closes (and unlinks) its links
    else:
        d_bus, f_bus, d_sim, f_sim, channel = make_bus_pair("virtual" if realtime else "inproc")
        buses = (d_bus, f_bus, d_sim, f_sim)
        plan = FaultPlan.parse(faults or [])
        if canopen:
            from firmware_sim.canopen_devices import CanopenEmulator

            fw = CanopenEmulator(
                emulator_profile or profile, profile.can.canopen, user, f_bus, seed=seed, rate_hz=rate_hz,
                faults=plan, plant_seed=plant_seed,
            )  # fmt: skip
        else:
            fw = Firmware(
                emulator_profile or profile,
                user,
                f_bus,
                sim_bus=f_sim if sim_channel else None,
                seed=seed,
                rate_hz=rate_hz,
                faults=plan,
                plant_seed=plant_seed,
            )
        if (
            not sim_channel or canopen
        ):  # the daemon calls the firmware object: the same data, three frames fewer
            d_sim, link = None, fw
    daemon = Daemon(
        profile,
        d_bus,
        rate_hz=rate_hz,
        sim_bus=d_sim,
        sim_link=link,
        realtime=realtime,
        experiment=experiment,
        user=user,
        duration_s=duration_s,
        observer_params=observer_params,
        safety=safety,
        ring=ring,
        can_log=outputs.can if outputs is not None else None,
        inbox=outputs.inbox if outputs is not None else None,
    )
    # refuses (BusLoadError) above the profile's limit, as the service does
    daemon.bus_load = bus_load_dict(check_profile_bus_load(profile.can, rate_hz))
    if canopen and not realtime:  # NMT, SDO start-up, NMT start before the first cycle (one line on error)
        daemon.hw.configure_lockstep(fw.poll)  # type: ignore[attr-defined,union-attr]
    # with every record kept the figures are computed from them at the end (the batch reference, and the
    # study reuses its estimator table); otherwise streamed, memory flat (#16)
    streamed = None if keep_records else StreamingSummary(daemon.ts)
    collector = Collector(ring, keep=keep_records, summary=streamed)
    if outputs is not None:  # lockstep: the loop may start while the I/O process is still importing
        outputs.attach(daemon, wait=realtime)
    assert daemon.experiment is not None  # autostart/experiment set by the caller
    total = daemon.experiment.duration_s
    n_cycles = int(round(total * rate_hz))
    wall0 = time.perf_counter()
    try:
        if realtime:
            _run_realtime(
                daemon,
                cast("Firmware | EmulatorProcess", fw),
                collector,
                n_cycles,
                progress,
                rt_priority,
                stop,
            )
        else:

            def every_block(t: float) -> None:
                collector.drain()
                if outputs is not None:  # lockstep outruns real time: never let a consumer fall behind
                    outputs.wait_caught_up(ring.capacity // 2)
                if progress is not None:
                    progress(t, total)

            # lockstep: always in-process
            run_lockstep(daemon, cast("Firmware | CanopenEmulator", fw), n_cycles, every_block, stop=stop)
        wall = time.perf_counter() - wall0
        collector.stop()
        records = collector.records()
        figures = figures_from_records(records, daemon.ts) if keep_records else collector.figures()
    finally:
        daemon.close()
        for b in buses:
            b.shutdown()
        if not (isinstance(fw, Firmware) or canopen):
            cast(
                "EmulatorProcess", fw
            ).close()  # the emulator child (stopped in _run_realtime) and its shared memory
    summary = session_summary(
        figures,
        daemon,
        wall_s=wall,
        realtime=realtime,
        bus_load=daemon.bus_load,
        collector_dropped=collector.dropped,
        channel=channel,
        seed=seed,
    )
    in_process = isinstance(fw, Firmware) or canopen
    summary["firmware"] = cast("Firmware", fw).stats() if in_process else cast("EmulatorProcess", fw).stats
    return SessionResult(records, summary, {"daemon": daemon, "firmware": fw, "figures": figures})


def run_lockstep(
    daemon: Daemon,
    fw: Firmware | CanopenEmulator,
    n_cycles: int,
    every_block: Callable[[float], None] | None = None,
    block: int = 1000,
    stop: Callable[[], bool] | None = None,
) -> None:
    """Deterministic simulated time: per period the firmware ticks once, then the daemon cycles once."""
    clock = LockstepClock(daemon.ts)
    stopped = (lambda _k: stop()) if stop is not None else None
    # a CANopen emulator ticks on the daemon's SYNC (poll: one tick per SYNC waiting)
    tick = getattr(fw, "poll", None) or fw.tick
    drive(daemon, clock, n_cycles=n_cycles, tick=tick, every=block, on_every=every_block, after_cycle=stopped)
    if stop is not None and stop():
        ramp_down(daemon, tick, clock)
    if every_block is not None:
        every_block(clock.now())


#: how long the realtime demo waits for the CANopen nodes' start-up (NMT, SDO, NMT start) on the wall clock
CANOPEN_START_S = 30.0


def _run_realtime(
    daemon: Daemon,
    fw: Firmware | EmulatorProcess,
    collector: Collector,
    n_cycles: int,
    progress: Callable[[float, float], None] | None,
    rt_priority: int | None = None,
    stop_run: Callable[[], bool] | None = None,
) -> None:
    """Emulator thread with its own deadlines + daemon loop on this thread, sharing the GIL; or
    (``fw`` an :class:`~anklebot_hil.app.emulator_process.EmulatorProcess`) the emulator in its own
    process: started here, ticking once the daemon's loop is about to start, stopped after the loop
    (and its ramp to zero) with its stats collected.

    With ``rt_priority`` (needs CAP_SYS_NICE / root) the loop thread runs SCHED_FIFO at that priority
    and the emulator thread just below it, as the service and a firmware would on a lab PC; other
    processes (subscribers, the logger) then cannot preempt them. The previous policy is restored.
    """
    import sys

    from anklebot_hil.app.emulator_process import EmulatorProcess
    from anklebot_hil.loop.rt import pin_python_threads, restore_affinity

    process = fw if isinstance(fw, EmulatorProcess) else None
    if stop_run is not None and stop_run():
        return  # stopped during start-up (#16): no child spawned, nothing commanded
    if process is not None:  # the child builds its Firmware (imports, a few s on a loaded host) first
        process.start()
        if not process.wait_ready(stop=stop_run):
            return  # stopped while the child was starting: it is killed before its first tick
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(50e-6)  # two real-time threads in one interpreter: hand the GIL over fast
    stop = threading.Event()

    def firmware() -> None:
        assert not isinstance(fw, EmulatorProcess)
        if rt_priority is not None:
            _try_fifo(rt_priority - 1)
        fw.run_realtime(stop)

    fw_thread = threading.Thread(target=firmware, name="firmware-sim", daemon=True)
    drain_stop = threading.Event()

    def drainer() -> None:
        while not drain_stop.wait(0.05):
            collector.drain()

    drain_thread = threading.Thread(target=drainer, name="collector", daemon=True)
    if process is not None:
        process.go()
    else:
        fw_thread.start()
    drain_thread.start()
    time.sleep(0.02)  # let the firmware produce its first samples
    if process is not None:  # its first ticks may come later: wait for every sensor frame (handshake)
        daemon.wait_for_firmware(2.0, stop=stop_run)
    elif daemon.hw.name == "canopen" and not daemon.wait_for_firmware(CANOPEN_START_S, stop=stop_run):
        # on the wall clock: NMT, SDO start-up, NMT start did not complete (or a stop was asked)
        stop.set()
        drain_stop.set()
        fw_thread.join(2.0)
        drain_thread.join(2.0)
        sys.setswitchinterval(old_switch)
        if stop_run is not None and stop_run():
            return
        raise RuntimeError(f"CANopen start-up did not complete within {CANOPEN_START_S:.0f} s")
    old_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
    if rt_priority is not None:
        _try_fifo(rt_priority)
    # with the emulator process on its own CPU(s), the loop and every Python thread here (they take the
    # GIL; the drainer too) share the others: a GIL holder preempted by the emulator's ticks would stall
    # the loop (loop.rt.split_cpus). Restored in the ``finally`` below.
    loop_cpus = process.loop_cpus() if process is not None else None
    old_cpus = pin_python_threads(loop_cpus) if loop_cpus else {}
    clock = RealtimeClock(daemon.ts)
    clock.start()
    daemon.timing.anchor(clock.t0, threading.get_native_id())  # to line records up with kernel traces
    assert daemon.experiment is not None  # autostart/experiment set by the caller
    total = daemon.experiment.duration_s
    every = max(1, int(daemon.rate_hz))
    try:
        drive(
            daemon,
            clock,
            n_cycles=n_cycles,
            every=every,
            on_every=(lambda t: progress(t, total)) if progress else None,
            after_cycle=(lambda _k: stop_run()) if stop_run is not None else None,
        )
        if stop_run is not None and stop_run():
            ramp_down(daemon, None, clock)
    finally:
        daemon.timing.skipped_deadlines = clock.skipped
        stop.set()
        drain_stop.set()
        if process is not None:
            process.stop()  # after the loop (and its ramp): the plant answered until the motor was off
        else:
            fw_thread.join(2.0)
        drain_thread.join(2.0)
        sys.setswitchinterval(old_switch)
        if rt_priority is not None:
            os.sched_setscheduler(0, *old_policy)
        restore_affinity(old_cpus)


def ramp_down(daemon: Daemon, tick: Callable[[], None] | None, clock: LockstepClock | RealtimeClock) -> None:
    """Stop requested (SIGTERM/SIGINT): keep cycling while the torque ramps to zero and the motor is
    disabled (:class:`~anklebot_hil.safety.ramp.ShutdownRamp`); ``tick`` steps a lockstep firmware."""
    daemon.begin_shutdown()
    if not daemon.shutdown_done:
        drive(daemon, clock, tick=tick, after_cycle=lambda _k: daemon.shutdown_done)


def _try_fifo(priority: int) -> None:
    from anklebot_hil.loop.rt import set_fifo

    try:
        set_fifo(priority)
    except OSError as exc:
        import warnings

        warnings.warn(f"SCHED_FIFO {priority} not permitted ({exc}); running SCHED_OTHER", stacklevel=2)
