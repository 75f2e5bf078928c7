"""The dashboard's view of one daemon: a decimated 10 s window, live NRMSE and the safety panel.

Pure: fed decoded Zenoh messages (state / estimates column batches, ``status`` replies), it knows
nothing of Zenoh or HTTP. Estimator columns are discovered from the batch field names
(``est_<observer>_<model>_nm``), so observers added later show up without code changes; their labels
come from the observer catalog in force (``"KF-M (int)"``; a column it does not know is labelled
from its name).

NRMSE is Eq. 16 (:func:`anklebot_hil.evaluation.metrics.nrmse`) over the last ``window_s`` of the
decimated samples: interaction-model estimates against the load cell (``tau_lc_nm``), active-model
ones against the emulator's true active torque (``true_tau_a_nm``, design notes "Evaluation"; NaN on a
real robot). Decimating 10:1 before Eq. 16 departs from the offline report (every cycle) to keep the
dashboard cheap; on the 0.25-1 Hz signals of the protocol the difference is far below the estimator
spread.
"""

from __future__ import annotations

import math
import re
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from anklebot_hil.evaluation.metrics import nrmse
from anklebot_hil.observers.catalog import SUFFIX_REFERENCE, current
from anklebot_hil.safety.flags import FLAGS, LATCH_MASK

_EST = re.compile(r"^est_(?P<obs>.+?)_(?P<model>[a-z]+)_nm$")
#: State columns plotted (besides the estimates and their references).
PLOT_STATE = ("theta_rad", "theta_ref_rad", "tau_cmd_nm")
PLOT_REFS = ("tau_lc_nm", "true_tau_a_nm")


@dataclass(frozen=True)
class Estimator:
    column: str  # est_gmo_int_nm
    observer: str  # gmo
    model: str  # int | act | ...
    label: str  # "GMO (int)"

    @property
    def reference(self) -> str:
        return SUFFIX_REFERENCE.get(self.model, "tau_lc_nm")


def estimators_of(fields: list[str] | tuple[str, ...]) -> list[Estimator]:
    """Estimator columns among ``fields``, in their order (``est_<observer>_<model>_nm``)."""
    labels = current().labels()
    out = []
    for f in fields:
        m = _EST.match(f)
        if m:
            out.append(
                Estimator(f, m["obs"], m["model"], labels.get(f, f"{m['obs'].upper()} ({m['model']})"))
            )
    return out


@dataclass
class FlagState:
    name: str
    severity: int
    latching: bool
    on: bool = False
    latched: bool = False
    last_event_t: float | None = None  # daemon time of the last on/off transition seen


@dataclass
class KeyStats:
    messages: int = 0
    lost_batches: int = 0
    lost_cycles: int = 0
    next_batch: int | None = None
    next_cycle: int | None = None
    publisher_dropped: int = 0

    def feed(self, msg: dict) -> None:
        bseq, first, count = int(msg["batch_seq"]), int(msg["seq_first"]), int(msg["count"])
        if self.next_batch is not None and bseq > self.next_batch:
            self.lost_batches += bseq - self.next_batch
        if self.next_cycle is not None and first > self.next_cycle:
            self.lost_cycles += first - self.next_cycle
        self.next_batch, self.next_cycle = bseq + 1, first + count
        self.messages += 1
        self.publisher_dropped = int(msg.get("dropped_total", 0))


@dataclass
class Window:
    """Last ``window_s`` of every ``decimate``-th cycle, joined from state and estimates batches."""

    window_s: float = 10.0
    decimate: int = 10
    estimators: list[Estimator] = field(default_factory=list)
    flags: dict[int, FlagState] = field(default_factory=dict)
    stats: dict[str, KeyStats] = field(default_factory=lambda: {"state": KeyStats(), "estimates": KeyStats()})
    status: dict[str, Any] = field(default_factory=dict)
    malformed: int = 0

    def __post_init__(self) -> None:
        if not self.flags:
            self.flags = {f.bit: FlagState(f.name, int(f.severity), f.latching) for f in FLAGS}
        self._state: dict[int, dict[str, float]] = {}  # cycle -> state values, waiting for estimates
        self._est: dict[int, dict[str, float]] = {}
        self.cycles: deque[int] = deque()
        self.series: dict[str, deque[float | None]] = {}
        self._pending: list[int] = []  # cycles appended since the last delta()
        self._restarted = False
        self.flag_changes = 0  # transitions of the flag word seen (the server pushes a panel on change)
        self._flags_word = 0
        self._severity = 0
        self.mode: int | None = None
        self.experiment: int | None = None
        self.segment_start_t: float | None = None
        self.segments = 0
        self.last_t: float | None = None

    # -- ingest ----------------------------------------------------------------------------------
    def feed(self, kind: str, msg: dict) -> None:
        """One decoded ``state`` or ``estimates`` batch (a bad one is counted, never raises)."""
        try:
            count = int(msg["count"])
            first = int(msg["seq_first"])
            cols = {k: v for k, v in msg.items() if isinstance(v, list) and len(v) == count}
        except (KeyError, TypeError, ValueError):
            self.malformed += 1
            return
        self.stats[kind].feed(msg)
        if kind == "state":
            self._feed_safety(first, cols)
            self._feed_segments(cols)
        elif not self.estimators:
            self.estimators = estimators_of(list(cols))
        wanted = PLOT_STATE + PLOT_REFS if kind == "state" else tuple(e.column for e in self.estimators)
        store = self._state if kind == "state" else self._est
        other = self._est if kind == "state" else self._state
        d = self.decimate
        start = (-first) % d
        for i in range(start, count, d):
            c = first + i
            vals = {k: cols[k][i] for k in wanted if k in cols}
            if kind == "state":
                vals["t_s"] = cols["t_s"][i] if "t_s" in cols else None
            mate = other.pop(c, None)
            if mate is None:
                store[c] = vals
            else:
                self._append(c, {**mate, **vals})
        for pend in (self._state, self._est):  # a partner that never comes must not leak memory
            while len(pend) > 4096:
                pend.pop(next(iter(pend)))

    def _append(self, cycle: int, vals: dict[str, float]) -> None:
        t = vals.get("t_s")
        if t is None:
            return
        if self.cycles and cycle <= self.cycles[-1]:  # the daemon restarted: start a new window
            self.cycles.clear()
            self.series.clear()
            self._pending.clear()
            self._restarted = True
        self.cycles.append(cycle)
        for k, v in vals.items():
            self.series.setdefault(k, deque()).append(v)
        self._pending.append(cycle)
        self.last_t = t
        ts = self.series["t_s"]
        while ts and ts[0] is not None and t - ts[0] > self.window_s:
            self.cycles.popleft()
            for s in self.series.values():
                if s:
                    s.popleft()

    def _feed_safety(self, first: int, cols: dict[str, list]) -> None:
        flags, sev, t = cols.get("flags"), cols.get("severity"), cols.get("t_s")
        if flags is None or t is None:
            return
        last = self._flags_word
        for i, f in enumerate(flags):
            word = int(f) if isinstance(f, int | float) and math.isfinite(f) else 0
            if word != last:
                changed = word ^ last
                self.flag_changes += 1
                for bit, st in self.flags.items():
                    if changed >> bit & 1:
                        st.on = bool(word >> bit & 1)
                        st.last_event_t = t[i]
                        if st.on and st.latching:
                            st.latched = True  # latches in the detecting cycle; status clears it
                last = word
        self._flags_word = last
        if sev:
            s = sev[-1]
            self._severity = int(s) if isinstance(s, int | float) and math.isfinite(s) else 0

    def _feed_segments(self, cols: dict[str, list]) -> None:
        modes, exps, t = cols.get("mode"), cols.get("experiment"), cols.get("t_s")
        if modes is None or t is None:
            return
        for i, m in enumerate(modes):
            e = exps[i] if exps else None
            if m != self.mode or e != self.experiment:
                self.mode, self.experiment = m, e
                self.segment_start_t = t[i]
                self.segments += 1

    def feed_status(self, status: dict) -> None:
        """A ``status`` reply: latched flags as the supervisor reports them (clears after a reset)."""
        self.status = status
        safety = status.get("safety")
        if not isinstance(safety, dict):
            return
        latched = set(safety.get("latched") or [])
        t_status = status.get("t_s")
        for st in self.flags.values():
            if st.name in latched:
                st.latched = True
            elif st.latched and (t_status is None or st.last_event_t is None or t_status >= st.last_event_t):
                st.latched = False

    # -- views -----------------------------------------------------------------------------------
    def columns(self) -> list[str]:
        return ["t_s", *PLOT_STATE, *PLOT_REFS, *(e.column for e in self.estimators)]

    def _rows(self, n: int | None = None) -> dict[str, Any]:
        cols = self.columns()
        k = len(self.cycles) if n is None else min(n, len(self.cycles))
        start = len(self.cycles) - k
        out: dict[str, Any] = {"cycle": list(self.cycles)[start:]}
        for c in cols:
            s = self.series.get(c)
            out[c] = list(s)[start:] if s is not None else [None] * k
        return out

    def snapshot(self) -> dict[str, Any]:
        """The whole window (a page that just connected, or resynchronises after dropped frames)."""
        return {"type": "data", "reset": True, **self._rows()}

    def delta(self) -> dict[str, Any] | None:
        """Rows appended since the last call (None if nothing new)."""
        n = len(self._pending)
        self._pending.clear()
        if self._restarted:
            self._restarted = False
            return self.snapshot()
        if n == 0:
            return None
        return {"type": "data", "reset": False, **self._rows(n)}

    def nrmse(self) -> dict[str, float | None]:
        out: dict[str, float | None] = {}
        for e in self.estimators:
            ref, est = self.series.get(e.reference), self.series.get(e.column)
            if not ref or not est:
                out[e.column] = None
                continue
            r = np.array([np.nan if v is None else v for v in ref], dtype=float)
            x = np.array([np.nan if v is None else v for v in est], dtype=float)
            v = nrmse(r, x)
            out[e.column] = None if not math.isfinite(v) else v
        return out

    def panel(self, alive: bool) -> dict[str, Any]:
        st = self.status
        timing = st.get("loop_timing") or {}
        lat = timing.get("lateness") or {}
        latched_any = any(f.latched for f in self.flags.values())
        return {
            "type": "panel",
            "alive": alive,
            "t_s": self.last_t,
            "mode": st.get("mode"),
            "running": st.get("running"),
            "experiment": st.get("experiment"),
            "experiment_name": st.get("experiment_name"),
            "experiment_t_s": st.get("experiment_t_s"),
            "user": st.get("user"),
            "motor_enabled": st.get("motor_enabled"),
            "segment": {"index": self.segments, "start_t_s": self.segment_start_t, "mode_code": self.mode},
            "nrmse": self.nrmse(),
            "timing": {
                "lateness_p99_us": lat.get("p99_us"),
                "lateness_max_us": lat.get("max_us"),
                "overruns": timing.get("overruns"),
                "stalls": timing.get("stalls_over_10_periods"),
            },
            "frames": st.get("frames") or {},
            "bus_load": st.get("bus_load"),
            "stream": {
                k: {"messages": s.messages, "lost_batches": s.lost_batches, "lost_cycles": s.lost_cycles,
                    "publisher_dropped": s.publisher_dropped}
                for k, s in self.stats.items()
            },
            "severity": self._severity,
            "latched_any": latched_any,
            "flags": [
                {"bit": b, "name": f.name, "severity": f.severity,
                 "state": "latched" if f.latched else ("on" if f.on else "clear"),
                 "last_event_t": f.last_event_t}
                for b, f in sorted(self.flags.items())
            ],
        }  # fmt: skip

    def hello(self) -> dict[str, Any]:
        return {
            "type": "hello",
            "window_s": self.window_s,
            "decimate": self.decimate,
            "columns": self.columns(),
            "estimators": [
                {"column": e.column, "observer": e.observer, "model": e.model, "label": e.label,
                 "reference": e.reference}
                for e in self.estimators
            ],
            "latch_mask": LATCH_MASK,
        }  # fmt: skip
