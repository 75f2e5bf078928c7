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

The header and the loop-timing card are what the page shows, formatted here (:meth:`Window.view`):
experiment, user and mode come from the same stream rows as θ_ref (the record's ``experiment``,
``user``, ``mode`` columns), never only from ``status`` (a ``status`` reply that does not come on a
busy host must not show "none" while the reference moves). Loop timing is the daemon's own
``status.loop_timing`` (the whole session) while that ``status`` is current; without one, or when it
is older than :data:`STATUS_STALE_S` of daemon time, it is computed from the stream's per-cycle
``lateness_s`` / ``compute_s`` (every cycle, not only the decimated ones; the source is shown).
NRMSE is a fraction (0.123), as in the summaries and reports.
"""

from __future__ import annotations

import math
import re
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from anklebot_hil.core.experiments import EXPERIMENTS
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.evaluation.metrics import nrmse
from anklebot_hil.observers.catalog import SUFFIX_REFERENCE, current
from anklebot_hil.safety.flags import FLAGS, LATCH_MASK

_EST = re.compile(r"^est_(?P<obs>.+?)_(?P<model>[a-z]+)_nm$")
#: State columns plotted (besides the estimates and their references).
PLOT_STATE = ("theta_rad", "theta_ref_rad", "tau_cmd_nm")
PLOT_REFS = ("tau_lc_nm", "true_tau_a_nm")
#: a ``status`` whose daemon time is this much behind the stream's is stale (timing then from the stream)
STATUS_STALE_S = 2.0
DASH = "—"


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


def _int(v: Any) -> int | None:
    return int(v) if isinstance(v, int | float) and math.isfinite(v) else None


def _num(v: Any, digits: int, unit: str = "") -> str:
    if not isinstance(v, int | float) or not math.isfinite(v):
        return DASH
    return f"{v:.{digits}f}{unit}"


def _mode_name(code: int | None) -> str | None:
    try:
        return Mode(code).name.lower() if code is not None else None
    except ValueError:
        return None


class StreamTiming:
    """Loop timing from the stream's per-cycle ``lateness_s`` / ``compute_s`` (every row of every
    ``state`` batch): lateness p99 and max over the last ``window_s``, overruns (lateness + compute
    > one period) and stalls (lateness > 10 periods) counted since the dashboard first saw the stream.
    The period is the rows' ``t_s`` step. A lockstep run (lateness 0 on every row) has no deadlines,
    as :class:`~anklebot_hil.core.timing.LoopTiming` says: no overruns counted."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self.blocks: deque[tuple[float, np.ndarray]] = deque()  # (last t_s, lateness of its rows)
        self.cycles = 0
        self.overruns = 0
        self.stalls = 0
        self.period_s: float | None = None

    def feed(self, cols: dict[str, list]) -> None:
        lat_c, comp_c, t_c = cols.get("lateness_s"), cols.get("compute_s"), cols.get("t_s")
        if not lat_c or not t_c:
            return
        lat = np.array([np.nan if v is None else v for v in lat_c], dtype=float)
        t = np.array([np.nan if v is None else v for v in t_c], dtype=float)
        if len(t) > 1:
            steps = np.diff(t)
            steps = steps[np.isfinite(steps) & (steps > 0)]
            if len(steps):
                self.period_s = float(np.median(steps))
        t_last = t[-1]
        if not math.isfinite(t_last):
            return
        while self.blocks and (t_last < self.blocks[-1][0] or t_last - self.blocks[0][0] > self.window_s):
            self.blocks.popleft()  # older than the window, or the daemon restarted (time went back)
        self.blocks.append((float(t_last), lat))
        self.cycles += len(lat)
        if self.period_s is not None and np.nanmax(np.abs(lat), initial=0.0) > 0.0:  # realtime
            comp = np.array([np.nan if v is None else v for v in comp_c or []], dtype=float)
            busy = lat + comp if len(comp) == len(lat) else lat
            self.overruns += int(np.count_nonzero(busy > self.period_s))
            self.stalls += int(np.count_nonzero(lat > 10 * self.period_s))

    def summary(self) -> dict[str, float | int | None]:
        lat = np.concatenate([b for _, b in self.blocks]) if self.blocks else np.empty(0)
        lat = lat[np.isfinite(lat)]
        return {
            "lateness_p99_us": float(np.percentile(lat, 99)) * 1e6 if len(lat) else None,
            "lateness_max_us": float(lat.max()) * 1e6 if len(lat) else None,
            "overruns": self.overruns if self.cycles else None,
            "stalls": self.stalls if self.cycles else None,
            "cycles": self.cycles,
        }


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
        self.user: int | None = None
        self.stream_timing = StreamTiming(self.window_s)
        self.segment_start_t: float | None = None
        self.segments = 0
        self.last_t: float | None = None
        self.stream_t: float | None = None  # daemon time of the newest state row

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
            self.stream_timing.feed(cols)
            t_col = cols.get("t_s")
            if t_col and isinstance(t_col[-1], int | float):
                self.stream_t = float(t_col[-1])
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
        users = cols.get("user")
        if users:
            self.user = _int(users[-1])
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

    def _status_current(self) -> bool:
        st = self.status
        t_st, t = st.get("t_s"), self.stream_t
        if not st or not isinstance(t_st, int | float):
            return False
        return t is None or t - t_st <= STATUS_STALE_S

    def timing(self) -> dict[str, Any]:
        """Loop timing: the daemon's ``status`` (whole session) while current, else the stream's."""
        if self._status_current() and self.status.get("loop_timing"):
            timing = self.status["loop_timing"]
            lat = timing.get("lateness") or {}
            return {
                "source": "status",
                "lateness_p99_us": lat.get("p99_us"),
                "lateness_max_us": lat.get("max_us"),
                "overruns": timing.get("overruns"),
                "stalls": timing.get("stalls_over_10_periods"),
            }
        out = self.stream_timing.summary()
        return {"source": "stream" if out.pop("cycles") else None, **out}

    def header(self) -> dict[str, Any]:
        """Experiment, user and mode of the latest stream row (θ_ref's row); name, running and
        experiment time from ``status`` when it is current and names the same experiment."""
        st = self.status if self._status_current() else {}
        exp = self.experiment if self.experiment is not None else st.get("experiment")
        exp = _int(exp)
        same = exp is not None and _int(st.get("experiment")) == exp
        known = EXPERIMENTS.get(exp) if exp else None
        mode = self.mode
        return {
            "experiment": exp or None,  # the record's 0: none selected
            "experiment_name": st.get("experiment_name") if same else (known.name if known else None),
            "running": st.get("running") if same else None,
            "experiment_t_s": st.get("experiment_t_s") if same else None,
            "user": self.user if self.user is not None else st.get("user"),
            "mode": _mode_name(mode) or st.get("mode"),
        }

    def view(self, alive: bool) -> dict[str, Any]:
        """The strings the page puts on screen (header, live NRMSE, loop timing)."""
        h, tm, st = self.header(), self.timing(), self.status if self._status_current() else {}
        if h["experiment"]:
            state = "" if h["running"] is None else ("" if h["running"] else " (stopped)")
            user = h["user"] if h["user"] is not None else DASH
            experiment = f"{h['experiment']} {h['experiment_name'] or ''} · user {user}{state}"
        else:
            experiment = "none"
        seg = DASH
        if self.segment_start_t is not None:
            seg = f"#{self.segments} {h['mode'] or ''} since {self.segment_start_t:.1f} s"
            if isinstance(h["experiment_t_s"], int | float):
                seg += f" (exp t {h['experiment_t_s']:.1f} s)"
        bus = st.get("bus_load")
        bus_frac = bus.get("fraction") if isinstance(bus, dict) else None
        bus_pct = 100 * bus_frac if isinstance(bus_frac, int | float) else None
        src = {"status": "daemon status (session)", "stream": f"stream (last {self.window_s:g} s)"}
        return {
            "mode": h["mode"] or DASH,
            "experiment": experiment,
            "segment": seg,
            "nrmse": {k: _num(v, 3) for k, v in self.nrmse().items()},
            "timing": [
                ["lateness p99", _num(tm["lateness_p99_us"], 0, " µs")],
                ["lateness max", _num(tm["lateness_max_us"], 0, " µs")],
                ["overruns", _num(tm["overruns"], 0)],
                ["stalls > 10 periods", _num(tm["stalls"], 0)],
                ["CAN bus load", _num(bus_pct, 0, " %")],
                ["source", src.get(tm["source"] or "", DASH)],
            ],
        }

    def panel(self, alive: bool) -> dict[str, Any]:
        st = self.status
        latched_any = any(f.latched for f in self.flags.values())
        h = self.header()
        return {
            "type": "panel",
            "alive": alive,
            "t_s": self.last_t,
            "mode": h["mode"],
            "running": h["running"],
            "experiment": h["experiment"],
            "experiment_name": h["experiment_name"],
            "experiment_t_s": h["experiment_t_s"],
            "user": h["user"],
            "motor_enabled": st.get("motor_enabled"),
            "segment": {"index": self.segments, "start_t_s": self.segment_start_t, "mode_code": self.mode},
            "nrmse": self.nrmse(),
            "timing": self.timing(),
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
            "view": self.view(alive),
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
