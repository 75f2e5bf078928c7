"""Fault-injection rig for the lockstep fault tests: emulator + daemon on python-can virtual buses.

One :class:`Rig` = one session in simulated time (firmware tick k, then daemon cycle k at ``t = k Ts``),
with everything an integration test needs to judge a fault:

- the daemon's records (:class:`~anklebot_hil.app.session.Collector` on the daemon's ring);
- every frame on the control bus, seen by a third ``virtual`` bus on the same channel (a sniffer), filed
  under the cycle it was sent in: the firmware's tick-k frames and the daemon's cycle-k MOTOR_CMD;
- an :class:`~anklebot_hil.io.mcap_log.McapLogger` on the daemon's ring (``/safety`` read back with
  :func:`~anklebot_hil.io.mcap_recover.read_session` after :meth:`Rig.close`);
- the safety stream: a :class:`CapturePublisher` (the real :class:`Publisher` drain and change
  detection, with ``_put`` captured instead of going to Zenoh) or, with ``zenoh_port``, a real Publisher on
  a loopback session.

Latency convention (the README's fault table): cycles from the first cycle the daemon could see the fault
(the onset cycle ``k0``: in lockstep the daemon's cycle k drains the frames of firmware tick k, so a fault
starting at emulator time ``t0`` is visible in cycle ``k0 = round(t0 / Ts)``) to the first cycle whose
record carries the flag.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from unittest import mock

import can
import numpy as np
import orjson

from anklebot_hil.app.session import Collector, virtual_buses
from anklebot_hil.core.record import COL, RecordRing
from anklebot_hil.device.profile import Profile, load_profile
from anklebot_hil.device.protocol import MalformedFrame, Protocol
from anklebot_hil.io.mcap_log import McapLogger, build_session_metadata
from anklebot_hil.io.mcap_recover import read_session
from anklebot_hil.io.streaming.publisher import Publisher
from anklebot_hil.loop.daemon import Daemon
from anklebot_hil.observers import bank
from anklebot_hil.safety import MASK, MASK_NAMES, STOP_MASK, flag_names
from firmware_sim.faults import FaultPlan
from firmware_sim.firmware import Firmware

RATE_HZ = 2000.0
TS = 1.0 / RATE_HZ
PROFILE: Profile = load_profile()
PROTO = Protocol()
ID = PROTO.id
DEVICE = "faultbench"
TABLE_PATH = Path(__file__).resolve().parents[2] / "docs" / "faults.md"
#: docs pages that hold further rows of the same generated table -> the fault classes they document
EXTRA_TABLE_PATHS: dict[Path, tuple[str, ...]] = {
    Path(__file__).resolve().parents[2] / "docs" / "safety-plausibility.md": ("frozen sensor, live seq",),
}

_OBS_CACHE: dict[tuple, list] = {}
_BUILD = bank.build


def _cached_observers(profile, user_id, mode, omegas, ts, params=None, catalog=None):  # noqa: ANN001, ANN202
    """Memoised :func:`bank.build` (the DAREs cost ~0.2-1 s per daemon): a deep copy per daemon."""
    p = params.model_dump_json() if params else ""
    key = (id(profile), user_id, int(mode), tuple(omegas), ts, p, id(catalog))
    if key not in _OBS_CACHE:
        _OBS_CACHE[key] = _BUILD(profile, user_id, mode, omegas, ts, params, catalog)
    return copy.deepcopy(_OBS_CACHE[key])


def onset_cycle(t0_s: float) -> int:
    return int(round(t0_s * RATE_HZ))


class CapturePublisher(Publisher):
    """The real Publisher's drain/change detection/safety_message, with the Zenoh put captured."""

    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003
        super().__init__(*args, **kwargs)
        self.out: dict[str, list[dict]] = {"state": [], "estimates": [], "safety": []}

    def _put(self, key: str, payload: bytes) -> None:
        self.out[key].append(orjson.loads(payload))


class Rig:
    """Emulator + daemon + sniffer + logger + safety stream in lockstep (see the module docstring)."""

    def __init__(
        self,
        tmp_path: Path,
        faults: Iterable[str] = (),
        *,
        experiment: int | object = 1,
        duration_s: float = 30.0,
        seed: int = 0,
        safety: dict | None = None,
        fw_kwargs: dict | None = None,
        daemon_kwargs: dict | None = None,
        publisher: Callable[[RecordRing, Rig], Publisher] | None = None,
        sniff: bool = True,
    ) -> None:
        self.d_bus, self.f_bus, self.d_sim, self.f_sim, self.channel = virtual_buses()
        self.sniffer = can.Bus(interface="virtual", channel=self.channel) if sniff else None
        self.plan = FaultPlan.parse(list(faults), seed=seed)
        self.fw = Firmware(
            PROFILE, 1, self.f_bus, seed=seed, rate_hz=RATE_HZ, faults=self.plan, **(fw_kwargs or {})
        )
        self.ring = RecordRing(1 << 15)
        with mock.patch.object(bank, "build", _cached_observers):
            self.daemon = Daemon(
                PROFILE,
                self.d_bus,
                rate_hz=RATE_HZ,
                experiment=experiment,
                user=1,
                duration_s=duration_s if isinstance(experiment, int) else None,
                sim_link=self.fw,
                safety=safety,
                ring=self.ring,
                **(daemon_kwargs or {}),
            )
        self.collector = Collector(self.ring)
        self.pub = (
            publisher(self.ring, self)
            if publisher
            else CapturePublisher(
                self.ring,
                DEVICE,
                flag_names=MASK_NAMES,
                max_safety_changes_per_drain=1 << 30,
                latched=lambda: bool(self.daemon.supervisor.latched),
            )
        )
        md = build_session_metadata(PROFILE, user=1, experiment=1, device_id=DEVICE)
        self.logger = McapLogger(self.ring, tmp_path, DEVICE, md, flag_names=MASK_NAMES, poll_period_s=0.01)
        self.logger.start()
        self.k = 0
        self.frames: dict[int, list[tuple[int, bytes]]] = {}
        self.cmds: dict[int, dict] = {}
        self.exceptions: list[BaseException] = []
        self._rec: np.ndarray | None = None
        self.log: dict[str, list[dict]] | None = None
        self.closed = False

    # ------------------------------------------------------------------ running
    def step(
        self,
        n: int,
        before: Callable[[int], None] | None = None,
        t_of: Callable[[int], float] | None = None,
        lateness_of: Callable[[int], float] | None = None,
        fw_ticks_of: Callable[[int], int] | None = None,
    ) -> None:
        """``n`` lockstep periods. Hooks get the cycle number: ``before(k)`` runs after the firmware tick
        and before the daemon cycle; ``t_of(k)``/``lateness_of(k)`` override the times fed to cycle();
        ``fw_ticks_of(k)`` = firmware ticks before cycle k (default 1)."""
        d, fw = self.daemon, self.fw
        for _ in range(n):
            k = self.k
            for _ in range(fw_ticks_of(k) if fw_ticks_of else 1):
                fw.tick()
            if before is not None:
                before(k)
            t = t_of(k) if t_of else k * TS
            late = lateness_of(k) if lateness_of else 0.0
            d.cycle(t, late)  # an exception here fails the test: the loop must never raise
            self._sniff(k)
            self.k = k + 1
            if k % 200 == 199 and isinstance(self.pub, CapturePublisher):
                self.pub.drain()
        self._rec = None

    def _sniff(self, k: int) -> None:
        bus = self.sniffer
        if bus is None:
            return
        out = self.frames.setdefault(k, [])
        while True:
            m = bus.recv(0.0)
            if m is None:
                return
            if m.is_error_frame:
                continue
            data = bytes(m.data)
            out.append((m.arbitration_id, data))
            if m.arbitration_id == ID.MOTOR_CMD:
                try:
                    self.cmds[k] = PROTO.decode(ID.MOTOR_CMD, data)[1]
                except MalformedFrame as exc:  # the daemon must never send one
                    self.exceptions.append(exc)

    def discard_sniffed(self) -> None:
        """Drop what the sniffer has queued (frames a test injected itself, not sent by daemon/firmware)."""
        while self.sniffer is not None and self.sniffer.recv(0.0) is not None:
            pass

    def cycles_until(self, pred: Callable[[], bool], max_cycles: int, **kw) -> int:  # noqa: ANN003
        """Step one cycle at a time until ``pred()`` (checked after each cycle); returns cycles run."""
        for i in range(max_cycles):
            if pred():
                return i
            self.step(1, **kw)
        return max_cycles

    # ------------------------------------------------------------------ results
    @property
    def rec(self) -> np.ndarray:
        if self._rec is None:
            self._rec = self.collector.records()
        return self._rec

    def flags(self) -> np.ndarray:
        return self.rec[:, COL["flags"]].astype(np.int64)

    def first_cycle_with(self, name: str, start: int = 0) -> int | None:
        fl = self.flags()
        cyc = self.rec[:, COL["cycle"]].astype(np.int64)
        idx = np.flatnonzero(((fl & MASK[name]) != 0) & (cyc >= start))
        return int(cyc[idx[0]]) if len(idx) else None

    def row(self, k: int) -> np.ndarray:
        rec = self.rec
        i = int(np.searchsorted(rec[:, COL["cycle"]], k))
        assert rec[i, COL["cycle"]] == k
        return rec[i]

    def sensor(self, name: str, k: int) -> list[dict]:
        """Decoded frames of type ``name`` that the firmware put on the bus in tick k (valid ones)."""
        fid = PROTO.ids[name]
        out = []
        for i, data in self.frames.get(k, ()):
            if i == fid:
                try:
                    out.append(PROTO.decode(fid, data)[1])
                except MalformedFrame:
                    out.append({"malformed": True})
        return out

    def assert_stopped_in(self, k: int, on_wire: bool = True) -> None:
        """Stop-level reaction in cycle k: record tau_cmd 0 and motor off, MOTOR_CMD on the wire likewise
        (``on_wire=False``: the send itself is the fault, so cycle k may have no MOTOR_CMD on the bus)."""
        r = self.row(k)
        assert r[COL["tau_cmd_nm"]] == 0.0, (k, r[COL["tau_cmd_nm"]])
        assert r[COL["motor_enabled"]] == 0.0
        assert int(r[COL["severity"]]) == 3
        if not on_wire and k not in self.cmds:
            return
        cmd = self.cmds[k]
        assert cmd["torque_setpoint_nm"] == 0.0 and cmd["enable"] == 0, (k, cmd)

    def assert_running_in(self, k: int) -> None:
        r = self.row(k)
        cmd = self.cmds[k]
        assert r[COL["motor_enabled"]] == 1.0 and cmd["enable"] == 1, (k, flag_names(int(r[COL["flags"]])))
        assert r[COL["tau_cmd_nm"]] != 0.0 and cmd["torque_setpoint_nm"] != 0.0

    def recover(self, flag: str, max_cycles: int = 400, **step_kw) -> int:  # noqa: ANN003
        """``reset_faults()`` (retried each cycle while refused), then step until ``flag`` is gone and the
        torque is back on the wire; returns the cycle the torque came back."""
        d = self.daemon
        for _ in range(max_cycles):
            ok, why = d.reset_faults()
            if ok:
                break
            self.step(1, **step_kw)
        else:
            raise AssertionError(f"reset refused for {max_cycles} cycles: {why}")
        k_reset = self.k
        for _ in range(max_cycles):
            self.step(1, **step_kw)
            k = self.k - 1
            r = self.row(k)
            if (
                not int(r[COL["flags"]]) & (MASK[flag] | STOP_MASK)
                and r[COL["motor_enabled"]] == 1.0
                and self.cmds[k]["enable"] == 1
                and self.cmds[k]["torque_setpoint_nm"] != 0.0
            ):
                return k
        left = flag_names(int(self.row(self.k - 1)[COL["flags"]]))
        raise AssertionError(f"no recovery within {max_cycles} cycles after reset at {k_reset}: {left}")

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        if isinstance(self.pub, CapturePublisher):
            self.pub.drain()
        else:
            self.pub.close()
        self.logger.close()
        self.log = read_session(self.logger.path)
        self.daemon.close()
        for b in (self.d_bus, self.f_bus, self.d_sim, self.f_sim, self.sniffer):
            if b is not None:
                b.shutdown()

    def logged_safety(self, name: str, k: int) -> dict | None:
        """The /safety log message (flags changed) at cycle k naming ``name``."""
        assert self.log is not None, "close() first"
        for m in self.log.get("/safety", []):
            if m["cycle"] == k and name in m["active"]:
                return m
        return None

    def streamed_safety(self, name: str, k: int) -> dict | None:
        for m in self.pub.out["safety"] if isinstance(self.pub, CapturePublisher) else []:
            if m["cycle"] == k and name in m["active"]:
                return m
        return None


# ---------------------------------------------------------------------- measured latency table
@dataclass
class Measured:
    """One row of the README's fault table."""

    fault: str  # fault class (table row group)
    injection: str  # how: a fault spec or a daemon-side hook
    flag: str
    severity: str
    reaction: str
    latency: int | None  # cycles from the onset cycle (None: not detected)
    latency_cond: int | None  # cycles from the first cycle the flag's condition (incl. its count bound) holds
    note: str = ""


def nan_safe(x: float) -> float:
    return x if math.isfinite(x) else 0.0
