"""Why each realtime overrun happened, from the kernel's own scheduler trace (ftrace). Needs root.

    python benchmarks/realtime_trace.py [--seconds 30] [--rt-priority 10] [--runs empty,fw-process]

Runs (``--runs``, in order) the empty loop, ``demo --realtime``'s arrangement (``fw-process``: the
emulator process, no log) and the same without the CPU split of ``loop.rt.split_cpus``
(``fw-unpinned``), as ``benchmarks/realtime_demo.py`` does, with the kernel tracing ``sched_switch``
and ``sched_wakeup``, and the process's own user page faults (``exceptions:page_fault_user``, x86),
on the ``mono`` clock (CLOCK_MONOTONIC: the clock of ``time.perf_counter`` and of the daemon's
schedule, the summary's ``clock_t0_monotonic_s`` and ``loop_tid``). Each overrun (work finished after
the next deadline) is then put in one class:

  compute           - the cycle started less than ``--late-us`` after its deadline: its own work (or
                      a stall during it) ran past the next deadline;
  GIL wait in the cycle - the same, but the thread was switched out for most of that work: another
                      thread of the process took the GIL at a switch interval and kept it;
  timer late        - the loop's sleep timer woke it more than ``--late-us`` after it was due: the
                      vCPU was halted and the host resumed it late (on bare metal: a deep C-state);
  held by <task>    - woken on time, but the CPU ran <task> first: ``swapper`` (the idle task) means the
                      idle vCPU resumed late (the host), a kernel thread means a non-preemptible kernel
                      (PREEMPT_NONE; ``anklebot-hil doctor`` says so), ``python`` means one of ours;
  GIL wait          - woken and running on time, then blocked in its spin: ``time.sleep(0)`` gave the
                      GIL away and another thread of the process kept it (the task the CPU went
                      to is named: ``swapper`` means the holder runs on another CPU, or not at all);
  page fault        - running, not blocked, late, and the thread took a page fault since the
                      previous deadline (or, ``page fault in the cycle``, during a cycle that started
                      on time): the guest kernel was mapping memory in the loop's own context (round
                      12's record-ring first touch, ~3 ms per 2 MiB huge page, read as ``stalled
                      running`` before the fault events were traced);
  stalled running   - running, not blocked, and still late, with no page fault: either a gap with no
                      event of the thread (its spin makes one every ~10 us: the hypervisor took the
                      vCPU), or it never slept because the cycle before ran into this one (that cycle
                      is an overrun too).

The empty loop's overruns fall in the same classes; the ones that only the host explains are the
"host stalls that an empty loop also shows" of issue #11's realtime acceptance. Not a test.
"""

from __future__ import annotations

import argparse
import bisect
import collections
import os
import re
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

TRACEFS = Path("/sys/kernel/tracing")
_CPU_SUFFIX = re.compile(r"/\d+$")  # swapper/0 -> swapper
_LINE = re.compile(
    r"^\s*(.+?)-(\d+)\s+\[(\d+)\]\s+\S+\s+([\d.]+):\s+(sched_switch|sched_wakeup|page_fault_user):\s*(.*)$"
)
_EVENTS = "sched:sched_switch sched:sched_wakeup"
_FAULTS = "exceptions:page_fault_user"  # x86's tracepoint; absent elsewhere (then no "page fault" class)


@dataclass(frozen=True, slots=True)
class Event:
    """One event of the loop thread: woken (``wake``), switched in (``in``) or out (``out``), or a user
    page fault (``fault``)."""

    t: float
    kind: str
    other: str  # "in": the task it replaced; "out": the task that replaced it; "fault": the address


def parse(lines: Iterable[str], tid: int) -> list[Event]:
    """The loop thread's events from ftrace text (``trace`` file lines), in time order."""
    me, mine = f"pid={tid} ", str(tid)
    out: list[Event] = []
    for line in lines:
        if me not in line and "page_fault_user" not in line:
            continue
        m = _LINE.match(line)
        if m is None:
            continue
        t, name, rest = float(m.group(4)), m.group(5), m.group(6)
        if name == "page_fault_user":
            if m.group(2) == mine:  # the faulting task is the one the line is from
                out.append(Event(t, "fault", rest.split("address=", 1)[-1].split(" ", 1)[0]))
        elif name == "sched_wakeup":
            out.append(Event(t, "wake", ""))
        elif f"next_pid={tid} " in rest:
            out.append(Event(t, "in", rest.split("prev_comm=", 1)[1].split(" ", 1)[0]))
        elif f"prev_pid={tid} " in rest:
            out.append(Event(t, "out", rest.split("next_comm=", 1)[1].split(" ", 1)[0]))
    return out


def _blocked(window: Sequence[Event], t0: float, t1: float) -> tuple[float, str]:
    """Time the thread spent switched out within ``[t0, t1]``, and the task its CPU went to first."""
    blocked, holder, t_out = 0.0, "", None
    for e in window:
        if e.t < t0:
            continue
        if e.kind == "out":
            t_out, holder = e.t, holder or e.other
        elif e.kind == "in" and t_out is not None:
            blocked += e.t - t_out
            t_out = None
    if t_out is not None:
        blocked += t1 - t_out
    return blocked, _CPU_SUFFIX.sub("", holder)


def _faulted(faults: Sequence[float], t0: float, t1: float) -> bool:
    """Whether the thread took a page fault within ``[t0, t1]``."""
    i = bisect.bisect_left(faults, t0)
    return i < len(faults) and faults[i] <= t1


def classify(
    overruns: Sequence[tuple[float, float, float]],
    events: Sequence[Event],
    spin_s: float,
    late_s: float = 300e-6,
    period_s: float = 500e-6,
) -> list[str]:
    """A class per overrun ``(deadline, lateness, compute)`` (CLOCK_MONOTONIC s, s, s); see the module
    docstring. The loop sleeps until ``deadline - spin_s``, then spins; ``late_s`` counts as late."""
    ts = [e.t for e in events]
    faults = [e.t for e in events if e.kind == "fault"]
    out = []
    for deadline, late, compute in overruns:
        start = deadline + late
        if late < late_s:  # started on time: its work ran long; blocked in it (on the GIL), or not
            i, j = bisect.bisect_left(ts, start), bisect.bisect_right(ts, start + compute)
            blocked, holder = _blocked(events[i:j], start, start + compute)
            if blocked > compute / 2:
                out.append(f"GIL wait in the cycle (CPU to {holder})")
            else:
                out.append(
                    "page fault in the cycle" if _faulted(faults, start, start + compute) else "compute"
                )
            continue
        # running and late with a fault of its own since the previous deadline: the kernel, not the host
        faulted = _faulted(faults, deadline - period_s, start)
        due = deadline - spin_s  # when the sleep timer should wake the thread
        i = bisect.bisect_left(ts, due - 50e-6)
        j = bisect.bisect_right(ts, start)
        last_switch = next((events[k] for k in range(i - 1, -1, -1) if events[k].kind in ("in", "out")), None)
        window = events[i:j]
        if last_switch is not None and last_switch.kind == "in":  # spinning, not asleep, at `due`
            out.append("page fault" if faulted else "stalled running")
            continue
        wake = next((e for e in window if e.kind == "wake"), None)
        woke = wake.t if wake is not None else start
        switched = next((e for e in window if e.kind == "in" and e.t >= woke), None)
        ran = switched.t if switched is not None else woke
        blocked, holder = _blocked(window, ran, start)  # switched out in its spin: on the GIL
        # the largest delay names the cause: timer, CPU handed over late, GIL, or lost while running
        parts = {
            "timer late": woke - due,
            "held": ran - woke,
            "gil": blocked,
            "stalled running": start - max(ran, deadline) - blocked,
        }
        cause = max(parts, key=lambda k: parts[k])
        if cause == "held":
            cause = "held by " + _CPU_SUFFIX.sub("", switched.other if switched is not None else "?")
        elif cause == "gil":
            cause = f"GIL wait (CPU to {holder})"
        elif cause == "stalled running" and faulted:
            cause = "page fault"
        out.append(cause)
    return out


class Tracer:
    """ftrace of sched_switch + sched_wakeup on the mono clock, for the ``with`` block."""

    def __init__(self, buffer_kb: int = 131072) -> None:
        if not (TRACEFS / "trace").exists():
            raise SystemExit(f"{TRACEFS} is not mounted (as root: mount -t tracefs nodev {TRACEFS})")
        self.buffer_kb = buffer_kb
        self.lines: list[str] = []

    def _w(self, name: str, value: str) -> None:
        (TRACEFS / name).write_text(value)

    def __enter__(self) -> Tracer:
        self._w("tracing_on", "0")
        self._w("trace", "")
        self._w("trace_clock", "mono")
        self._w("buffer_size_kb", str(self.buffer_kb))
        faults = TRACEFS / "events" / _FAULTS.replace(":", "/")
        self._w("set_event", f"{_EVENTS} {_FAULTS}" if faults.exists() else _EVENTS)
        if faults.exists():  # this process's faults only (its loop is its main thread)
            (faults / "filter").write_text(f"common_pid == {os.getpid()}")
        self._w("tracing_on", "1")
        return self

    def __exit__(self, *_exc: object) -> None:
        self._w("tracing_on", "0")
        with open(TRACEFS / "trace") as f:
            self.lines = f.readlines()
        self._w("set_event", "")
        faults = TRACEFS / "events" / _FAULTS.replace(":", "/") / "filter"
        if faults.exists():
            faults.write_text("0")  # clears the filter
        self._w("trace", "")


Traced = tuple[list[tuple[float, float, float]], list[Event]]  # overruns (deadline, late, compute); events


def traced_empty(seconds: float, rate: float, rt_priority: int | None) -> Traced:
    """The empty loop (the daemon's clock, nothing else) under the tracer: its overruns and events."""
    from anklebot_hil.loop.clock import RealtimeClock
    from anklebot_hil.loop.rt import set_fifo

    ts = 1.0 / rate
    n = int(seconds * rate)
    late = [0.0] * n
    starts = [0.0] * n
    old = (os.sched_getscheduler(0), os.sched_getparam(0))
    with Tracer() as tr:
        if rt_priority is not None:
            set_fifo(rt_priority)
        clock = RealtimeClock(ts)
        clock.start()
        try:
            for k in range(n):
                starts[k], late[k] = clock.wait_next()
        finally:
            os.sched_setscheduler(0, *old)
    overruns = [(clock.t0 + s - lt, lt, 0.0) for s, lt in zip(starts, late, strict=True) if lt > ts]
    return overruns, parse(tr.lines, threading.get_native_id())


def traced_process(seconds: float, rate: float, rt_priority: int | None, split_cpus: bool = True) -> Traced:
    """``demo --realtime`` (emulator process, no log) under the tracer: its overruns and events;
    ``split_cpus`` False: nothing pinned (the arrangement before the CPU split)."""
    from anklebot_hil.app.session import run_emulated
    from anklebot_hil.core.record import COL
    from anklebot_hil.device.profile import load_profile

    with Tracer() as tr:
        res = run_emulated(
            load_profile(), experiment=1, duration_s=seconds, rate_hz=rate, realtime=True,
            emulator="process", rt_priority=rt_priority, split_cpus=split_cpus,
        )  # fmt: skip
    tm = res.summary["timing"]
    r = res.records
    late, comp, t = r[:, COL["lateness_s"]], r[:, COL["compute_s"]], r[:, COL["t_s"]]
    over = late + comp > 1.0 / rate
    t0 = tm["clock_t0_monotonic_s"]
    overruns = [
        (t0 + float(s) - float(lt), float(lt), float(c))
        for s, lt, c in zip(t[over], late[over], comp[over], strict=True)
    ]
    return overruns, parse(tr.lines, int(tm["loop_tid"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=2000.0)
    ap.add_argument("--rt-priority", type=int, default=10)
    ap.add_argument("--late-us", type=float, default=300.0, help="a wake-up this late counts as late")
    ap.add_argument("--runs", default="empty,fw-process", help="empty, fw-process, fw-unpinned (comma list)")
    a = ap.parse_args()
    from anklebot_hil.loop.clock import RealtimeClock

    spin_s = RealtimeClock(1.0 / a.rate).spin_s
    runners = {
        "empty": traced_empty,
        "fw-process": traced_process,
        "fw-unpinned": lambda sec, rate, rt: traced_process(sec, rate, rt, split_cpus=False),
    }
    for name in a.runs.split(","):
        t_start = time.strftime("%H:%M:%S")
        overruns, events = runners[name](a.seconds, a.rate, a.rt_priority)
        classes = collections.Counter(classify(overruns, events, spin_s, a.late_us * 1e-6, 1.0 / a.rate))
        parts = ", ".join(f"{k} {v}" for k, v in classes.most_common()) or "-"
        print(f"{name:<11} {t_start}  overruns {len(overruns):>4}: {parts}", flush=True)


if __name__ == "__main__":
    main()
