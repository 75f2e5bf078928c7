"""``anklebot-hil monitor``: a live terminal dashboard of one daemon over Zenoh (its own process).

Subscribes to ``state``, ``estimates``, ``safety`` and the ``alive`` liveliness token of
``anklebot/<device_id>/`` and shows θ vs θ_ref, τ_r, every estimate against its reference (load cell
for ``*_int``, true τ_a for ``*_act`` when the emulator provides it), safety flags, message rates
and sequence drops. ``plain=True`` prints one line per second (headless / tests).

Login (:func:`monitor_login`, the dashboard's options): ``--zenoh-config FILE`` as is, ``--operator``
with the operator credential, else the observer credential (docs/security.md) and, if the daemon
refuses it, no credential (a daemon whose config has no authentication). A refused login ends the
monitor at once ("cannot log in"); no listener at the endpoint is waited for ("no daemon").
"""

from __future__ import annotations

import math
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import orjson
import zenoh

from anklebot_hil.core.record import estimate_fields
from anklebot_hil.io.security.credentials import OBSERVER_USER, credentials_dir, role_zenoh_config
from anklebot_hil.io.streaming.keys import Keys
from anklebot_hil.io.streaming.session import client_config, endpoint_listening, load_config
from anklebot_hil.observers.catalog import SUFFIX_REFERENCE
from anklebot_hil.process.signals import StopFlag, install_stop_handlers

WINDOW_S = 1.0
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


class MonitorError(RuntimeError):
    """The monitor could not open its session (one line: a refused login, or no daemon)."""


class _NoDaemon(MonitorError):
    pass


@dataclass(frozen=True)
class Login:
    """How to open the session: ``(how, config)`` tried in order, and the endpoints they connect to."""

    endpoints: tuple[str, ...]
    attempts: tuple[tuple[str, zenoh.Config], ...]


def monitor_login(
    connect: str | None = None,
    zenoh_config: Path | None = None,
    operator: bool = False,
    directory: str | Path | None = None,
) -> Login:
    """The dashboard's login options for a client session: ``zenoh_config`` (``connect``, if given,
    overrides its endpoints), ``operator`` (the operator credential), else the observer credential
    then none. Raises :class:`MonitorError` for a missing/unreadable config or operator credential."""
    try:
        if zenoh_config is not None:
            cfg = load_config(zenoh_config, connect=[connect] if connect else None)
            eps = tuple(orjson.loads(cfg.get_json("connect/endpoints")) or ())
            return Login(eps, ((f"with {zenoh_config}", cfg),))
        ep = connect or DEFAULT_CONNECT
        role = "operator" if operator else OBSERVER_USER
        cred = credentials_dir(directory) / f"{role}.json"
        if operator or cred.exists():
            attempts = [(f"as {role} ({cred})", role_zenoh_config(role, ep, directory))]
        else:
            attempts = [(f"without credentials (no {cred}: run `credentials init`)", client_config(ep))]
        if not operator and cred.exists():  # a daemon whose config has no authentication
            attempts.append(("without credentials", client_config(ep)))
        return Login((ep,), tuple(attempts))
    except (OSError, ValueError, zenoh.ZError) as exc:
        raise MonitorError(f"cannot log in: {exc}") from None


def open_session(login: Login) -> zenoh.Session:
    """The first attempt the daemon accepts. :class:`MonitorError` "cannot log in" when a listener at
    the endpoint refused every attempt (authentication), ``_NoDaemon`` when nothing listens there."""
    for _, cfg in login.attempts:
        try:
            return zenoh.open(cfg)
        except zenoh.ZError:
            continue
    eps = ", ".join(login.endpoints) or "(no connect endpoint)"
    tried = " and ".join(how for how, _ in login.attempts)
    listening = [endpoint_listening(ep) for ep in login.endpoints]
    if any(listening):
        raise MonitorError(f"cannot log in at {eps} (refused {tried}: wrong or missing credential)")
    if None in listening:  # a protocol the probe cannot tell (QUIC, UDP)
        raise _NoDaemon(f"no daemon at {eps}, or it refused the login {tried}")
    raise _NoDaemon(f"no daemon at {eps} (nothing listens there)")


def _ref_of(est: str) -> str:
    """The reference column of an estimate column (``est_gmo_int_nm`` -> ``tau_lc_nm``)."""
    return SUFFIX_REFERENCE.get(est.removesuffix("_nm").rsplit("_", 1)[-1], "tau_lc_nm")


def _f(v: Any) -> float:
    return float("nan") if v is None else float(v)


class SequenceTracker:
    """Contiguity of batches on one key: cycle gaps (``seq_first``) and message gaps (``batch_seq``)."""

    def __init__(self) -> None:
        self.next_cycle: int | None = None
        self.next_batch: int | None = None
        self.lost_cycles = 0
        self.lost_batches = 0
        self.rows = 0
        self.messages = 0
        self.source_dropped = 0

    def update(self, msg: dict) -> None:
        first, count, bseq = int(msg["seq_first"]), int(msg["count"]), int(msg["batch_seq"])
        if self.next_cycle is not None and first != self.next_cycle:
            self.lost_cycles += max(0, first - self.next_cycle)
        if self.next_batch is not None and bseq != self.next_batch:
            self.lost_batches += max(0, bseq - self.next_batch)
        self.next_cycle = first + count
        self.next_batch = bseq + 1
        self.rows += count
        self.messages += 1
        self.source_dropped = int(msg.get("dropped_total", 0))


class MonitorState:
    """Pure aggregation of received messages (testable without Zenoh)."""

    def __init__(self, device_id: str, clock: Callable[[], float] = time.monotonic) -> None:
        self.device_id = device_id
        self.clock = clock
        self.t0 = clock()
        self.seq = {"state": SequenceTracker(), "estimates": SequenceTracker()}
        self.latest: dict[str, float] = {}
        self.safety: dict | None = None
        self.safety_messages = 0
        self.alive: bool | None = None
        self._arrivals: dict[str, deque[tuple[float, int]]] = {
            k: deque() for k in ("state", "estimates", "safety")
        }
        self._est_window: deque[np.ndarray] = deque(maxlen=200)  # recent (est..., refs...) blocks
        self.bad_messages = 0

    def ingest(self, kind: str, payload: bytes) -> None:
        try:
            msg = orjson.loads(payload)
            now = self.clock()
            if kind in self.seq:
                self.seq[kind].update(msg)
                self._arrivals[kind].append((now, int(msg["count"])))
                for k, v in msg.items():
                    if isinstance(v, list) and v:
                        self.latest[k] = _f(v[-1])
                self.latest["cycle"] = float(msg["seq_first"] + msg["count"] - 1)
                if kind == "estimates":
                    cols = [msg[e] for e in estimate_fields()] + [msg[_ref_of(e)] for e in estimate_fields()]
                    self._est_window.append(np.array(cols, dtype=np.float64).T)
            elif kind == "safety":
                self.safety = msg
                self.safety_messages += 1
                self._arrivals["safety"].append((now, 1))
        except (orjson.JSONDecodeError, KeyError, TypeError, ValueError):
            self.bad_messages += 1

    def rates(self) -> dict[str, tuple[float, float]]:
        """key -> (messages/s, rows/s) over the last second."""
        now = self.clock()
        out = {}
        for k, dq in self._arrivals.items():
            while dq and now - dq[0][0] > WINDOW_S:
                dq.popleft()
            span = min(WINDOW_S, max(now - self.t0, 1e-9))
            out[k] = (len(dq) / span, sum(c for _, c in dq) / span)
        return out

    def estimate_errors(self, rows: int = 2000) -> dict[str, tuple[float, float]]:
        """estimate -> (latest value, RMS error against its reference over the last ``rows`` cycles)."""
        n = len(estimate_fields())
        if not self._est_window:
            return {e: (math.nan, math.nan) for e in estimate_fields()}
        block = np.concatenate(list(self._est_window))[-rows:]
        out = {}
        for i, e in enumerate(estimate_fields()):
            err = block[:, i] - block[:, n + i]
            err = err[np.isfinite(err)]
            rms = float(np.sqrt(np.mean(err**2))) if len(err) else math.nan
            out[e] = (self.latest.get(e, math.nan), rms)
        return out

    def summary(self) -> dict:
        s = self.safety or {}
        return {
            "device_id": self.device_id,
            "alive": self.alive,
            "cycle": self.latest.get("cycle"),
            "theta_rad": self.latest.get("theta_rad"),
            "theta_ref_rad": self.latest.get("theta_ref_rad"),
            "tau_r_nm": self.latest.get("tau_r_nm"),
            "tau_lc_nm": self.latest.get("tau_lc_nm"),
            "rates": self.rates(),
            "lost_cycles": {k: t.lost_cycles for k, t in self.seq.items()},
            "lost_batches": {k: t.lost_batches for k, t in self.seq.items()},
            "source_dropped": self.seq["state"].source_dropped,
            "rows": {k: t.rows for k, t in self.seq.items()},
            "safety_active": s.get("active", []),
            "severity": s.get("severity_name"),
            "latched": s.get("latched"),
            "estimates": self.estimate_errors(),
            "bad_messages": self.bad_messages,
        }

    def plain_line(self) -> str:
        s = self.summary()
        r = s["rates"]

        def g(v: Any) -> str:
            return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:+.4f}"

        est = " ".join(f"{e[4:-3]}={g(v)}" for e, (v, _) in s["estimates"].items())
        return (
            f"[{self.device_id}] alive={s['alive']} cycle={s['cycle'] and int(s['cycle'])} "
            f"theta={g(s['theta_rad'])} ref={g(s['theta_ref_rad'])} tau_r={g(s['tau_r_nm'])} "
            f"tau_lc={g(s['tau_lc_nm'])} {est} safety={','.join(s['safety_active']) or '-'}"
            f"/{s['severity']} latched={s['latched']} "
            f"rate state={r['state'][0]:.0f}msg/s {r['state'][1]:.0f}rows/s est={r['estimates'][0]:.0f}msg/s "
            f"safety={r['safety'][0]:.0f}msg/s lost_cycles={s['lost_cycles']['state']}/"
            f"{s['lost_cycles']['estimates']} lost_batches={s['lost_batches']['state']}/"
            f"{s['lost_batches']['estimates']} src_dropped={s['source_dropped']}"
        )

    def render(self) -> Any:
        from rich.console import Group
        from rich.table import Table

        s = self.summary()

        def g(v: Any, fmt: str = "+.4f") -> str:
            return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)

        head = Table(title=f"anklebot/{self.device_id}  alive={s['alive']}  cycle={g(s['cycle'], '.0f')}")
        for c in ("θ [rad]", "θ_ref [rad]", "θ_ref−θ [rad]", "τ_r [N m]", "τ_lc [N m]"):
            head.add_column(c, justify="right")
        th, tr = s["theta_rad"], s["theta_ref_rad"]
        err = tr - th if th is not None and tr is not None else None
        head.add_row(g(th), g(tr), g(err), g(s["tau_r_nm"]), g(s["tau_lc_nm"]))

        est = Table(title="estimates vs reference (RMS over last 1 s of rows)")
        est.add_column("estimate")
        est.add_column("value [N m]", justify="right")
        est.add_column("reference")
        est.add_column("RMS err [N m]", justify="right")
        for e, (v, rms) in s["estimates"].items():
            est.add_row(e, g(v), _ref_of(e), g(rms, ".4f"))

        sf = Table(title="safety / link")
        for c in (
            "flags",
            "severity",
            "latched",
            "msg/s st/est/saf",
            "lost cycles",
            "lost batches",
            "src dropped",
        ):
            sf.add_column(c)
        r = s["rates"]
        sf.add_row(
            ", ".join(s["safety_active"]) or "—",
            str(s["severity"]),
            str(s["latched"]),
            f"{r['state'][0]:.0f}/{r['estimates'][0]:.0f}/{r['safety'][0]:.0f}",
            f"{s['lost_cycles']['state']}/{s['lost_cycles']['estimates']}",
            f"{s['lost_batches']['state']}/{s['lost_batches']['estimates']}",
            str(s["source_dropped"]),
        )
        return Group(head, est, sf)


def run_monitor(
    connect: str = DEFAULT_CONNECT,
    device_id: str = "anklebot01",
    duration_s: float | None = None,
    *,
    plain: bool = False,
    out: TextIO | None = None,
    config: zenoh.Config | None = None,
    login: Login | None = None,
) -> dict:
    """Run the dashboard until ``duration_s`` (None: until Ctrl-C / SIGTERM). Returns the final summary.

    ``login`` (:func:`monitor_login`; default: observer credential, then none, at ``connect``) or
    ``config`` (one session config as is). Raises :class:`MonitorError` if the daemon refuses the
    login, or if no daemon appeared before ``duration_s``.

    SIGINT and SIGTERM set a flag the loops poll (installed explicitly: a monitor started in the
    background by a non-interactive shell inherits SIGINT ignored, and Python then never raises
    KeyboardInterrupt, so Ctrl-C-by-signal from a script did nothing)."""
    if login is None:
        login = Login((connect,), (("with the given config", config),)) if config else monitor_login(connect)
    keys = Keys(device_id)
    state = MonitorState(device_id)
    out = out or sys.stdout
    t_end = None if duration_s is None else time.monotonic() + duration_s
    stop = StopFlag()
    restore_handlers = install_stop_handlers(stop)
    try:
        return _monitor(keys, state, out, t_end, stop, login, device_id, plain)
    finally:
        restore_handlers()


def _monitor(
    keys: Keys,
    state: MonitorState,
    out: TextIO,
    t_end: float | None,
    stop: StopFlag,
    login: Login,
    device_id: str,
    plain: bool,
) -> dict:
    def running() -> bool:
        return not stop.is_set() and (t_end is None or time.monotonic() < t_end)

    while True:  # a client needs the daemon up: wait for it (a refused login is final)
        try:
            session = open_session(login)
            break
        except _NoDaemon as exc:
            if not running():
                raise MonitorError(f"[{device_id}] {exc}") from None
            eps = ", ".join(login.endpoints)
            print(f"[{device_id}] waiting for a daemon at {eps} ...", file=out, flush=True)
            time.sleep(1.0)
        except MonitorError as exc:
            raise MonitorError(f"[{device_id}] {exc}") from None
    inbox: deque[tuple[str, bytes]] = deque(maxlen=100_000)

    def cb(kind: str) -> Callable[[zenoh.Sample], None]:
        return lambda smp: inbox.append((kind, smp.payload.to_bytes()))

    subs = [
        session.declare_subscriber(keys.state, cb("state")),
        session.declare_subscriber(keys.estimates, cb("estimates")),
        session.declare_subscriber(keys.safety, cb("safety")),
    ]

    def on_alive(smp: zenoh.Sample) -> None:
        state.alive = smp.kind == zenoh.SampleKind.PUT

    subs.append(session.liveliness().declare_subscriber(keys.alive, on_alive, history=True))
    next_print = time.monotonic() + 1.0

    def pump() -> None:
        while inbox:
            kind, payload = inbox.popleft()
            state.ingest(kind, payload)

    try:
        if plain:
            while running():
                pump()
                if time.monotonic() >= next_print:
                    print(state.plain_line(), file=out, flush=True)
                    next_print += 1.0
                time.sleep(0.02)
        else:
            from rich.console import Console
            from rich.live import Live

            with Live(state.render(), console=Console(file=out), refresh_per_second=4) as live:
                while running():
                    pump()
                    live.update(state.render())
                    time.sleep(0.1)
        pump()
    except KeyboardInterrupt:
        pass
    finally:
        for s in subs:
            s.undeclare()
        session.close()
    return state.summary()


if __name__ == "__main__":  # python -m anklebot_hil.app.monitor [connect] [device_id] [--plain]
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    run_monitor(*(args[:2] or []), plain="--plain" in sys.argv)  # type: ignore[arg-type]  # <= 2 strs
