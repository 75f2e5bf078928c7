"""Declarative, seeded fault injection for the firmware emulator.

A :class:`FaultPlan` is data: a list of :class:`Fault` (kind, start, duration, target, params). The
:class:`~firmware_sim.firmware.Firmware` asks the plan once per tick (emulator time ``t = tick / rate``)
for the set of active faults and applies them; the set is rebuilt only when a fault starts or ends, so an
idle plan costs one float comparison per tick. Probabilistic faults (``p < 1``) use the plan's own seeded
generator, so a run is reproducible from ``(seed, plan)``.

Spec syntax (CLI ``--fault``, :meth:`Fault.parse`, several joined by ``;`` in :meth:`FaultPlan.parse`)::

    KIND[:TARGET]@START[+DURATION][,KEY=VALUE...]      times in seconds; no +DURATION = until the end

    drop:encoder@2.0+0.5            drop every ENCODER frame for 0.5 s
    drop:sensors@2+1,p=0.3          drop each sensor frame with probability 0.3
    delay:load_cell@1+2,ms=3        hold LOAD_CELL frames 3 ms (whole ticks), then send them after that
                                    tick's own frames: the daemon sees late, out-of-order seqs
    duplicate:current@1+0.1         send MOTOR_CURRENT twice
    dlc:encoder@3+0.01,dlc=2        wrong DLC (default: one byte short)
    freeze:load_cell@4+1            sensor value frozen at its value when the fault starts
    freeze:motor_encoder@4+1        MOTOR_CURRENT.motor_counts frozen (the current and bits go on)
    stuck:encoder@4+1,value=0.3     sensor reports a constant (rad, A or N)
    noise:load_cell@5+0.5,sigma=5   additive Gaussian noise burst (rad, A or N)
    range:current@6+0.01            value outside the DBC range on the wire (daemon: MalformedFrame RANGE);
                                    for the encoder (full int16 range) +32767 counts (~ +pi)
    unknown@7+0.1,id=0x555,dlc=8    an extra frame with an unknown ID every tick
    silence@8+0.05                  no frame at all on the control bus (rx still processed)
    drop:cmd@9+0.05                 incoming MOTOR_CMD lost (rx targets: cmd, daemon_heartbeat, display)
    estop@10+0.2                    E-stop pressed for 0.2 s (ESTOP latched until reset_faults)
    reboot@12+0.3                   firmware reboots: silent 0.3 s (default 0.2), then REBOOT latched
    fwfault:overtemp@14+1           latch a FW_STATUS fault bit (FaultBit name) while active

Tx targets: ``encoder current load_cell status heartbeat truth sensors all``; sensor targets (freeze,
stuck, noise, range): ``encoder current load_cell``, and ``motor_encoder`` for freeze, stuck and noise
(values in joint rad).

The CANopen devices (:mod:`firmware_sim.canopen_devices`) take ``drop``/``duplicate``/``dlc`` of the tx
targets ``drive_tpdo force_tpdo tpdo``, ``drop:cmd`` (RPDO1 lost), ``silence`` and these kinds (node
targets ``drive``, ``force``)::

    drivefault:overcurrent@3+0.5    drive FAULT with EMCY 0x2310 (targets: drive 0x1000, overcurrent,
                                    undervoltage 0x3220, following_error 0x8611); fault reset is refused
                                    while the cause lasts
    emcy:force@4,code=0x5000        one EMCY of that code from the node, no state change
    hbstop:drive@5+1                the node's heartbeat stops (the node otherwise works)
    nmtreset:force@6                the node resets itself (NMT reset node): boot-up, PRE-OPERATIONAL

:func:`check_protocol` refuses a kind or target the chosen emulator does not implement.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from types import MappingProxyType

import numpy as np

from firmware_sim.noise import Gauss

TX_TARGETS: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        "encoder": ("ENCODER",),
        "current": ("MOTOR_CURRENT",),
        "load_cell": ("LOAD_CELL",),
        "status": ("FW_STATUS",),
        "heartbeat": ("FW_HEARTBEAT",),
        "truth": ("SIM_TRUTH_A", "SIM_TRUTH_B"),
        "sensors": ("ENCODER", "MOTOR_CURRENT", "LOAD_CELL"),
        "drive_tpdo": ("DRIVE_TPDO",),
        "force_tpdo": ("FORCE_TPDO",),
        "tpdo": ("DRIVE_TPDO", "FORCE_TPDO"),
        "all": (
            "ENCODER",
            "MOTOR_CURRENT",
            "LOAD_CELL",
            "FW_STATUS",
            "FW_HEARTBEAT",
            "SIM_TRUTH_A",
            "SIM_TRUTH_B",
        ),
    }
)
RX_TARGETS: Mapping[str, str] = MappingProxyType(
    {"cmd": "MOTOR_CMD", "daemon_heartbeat": "DAEMON_HEARTBEAT", "display": "SIM_DISPLAY"}
)
SENSOR_TARGETS = ("encoder", "current", "load_cell")
#: value faults (freeze, stuck, noise) also take the motor-side encoder (MOTOR_CURRENT.motor_counts; its
#: value in joint rad, the angle the count is computed from); every 16-bit count is in range
VALUE_TARGETS = (*SENSOR_TARGETS, "motor_encoder")

# kind -> (allowed targets or None for no target, allowed params with defaults)
KINDS: Mapping[str, tuple[tuple[str, ...] | None, dict[str, float]]] = MappingProxyType(
    {
        "drop": ((*TX_TARGETS, *RX_TARGETS), {"p": 1.0}),
        "delay": (tuple(TX_TARGETS), {"ms": 1.0}),
        "duplicate": (tuple(TX_TARGETS), {"n": 1.0}),
        "dlc": (tuple(TX_TARGETS), {"dlc": -1.0}),
        "freeze": (VALUE_TARGETS, {}),
        "stuck": (VALUE_TARGETS, {"value": 0.0}),
        "noise": (VALUE_TARGETS, {"sigma": 1.0}),
        "range": (SENSOR_TARGETS, {}),
        "unknown": (None, {"id": 0x555, "dlc": 8.0}),
        "silence": (None, {}),
        "estop": (None, {}),
        "reboot": (None, {}),
        "fwfault": (
            (
                "watchdog",
                "estop",
                "overcurrent",
                "encoder_fault",
                "loadcell_fault",
                "reboot",
                "rom_limit",
                "overvelocity",
                "cmd_invalid",
                "overtemp",
                "bus_error",
            ),
            {},
        ),
        "drivefault": (("drive", "overcurrent", "undervoltage", "following_error"), {}),
        "emcy": (("drive", "force"), {"code": 0x1000}),
        "hbstop": (("drive", "force"), {}),
        "nmtreset": (("drive", "force"), {}),
    }
)
CANOPEN_KINDS = ("drivefault", "emcy", "hbstop", "nmtreset")
CANOPEN_TX_TARGETS = ("drive_tpdo", "force_tpdo", "tpdo")
PROTOCOLS = ("dbc", "canopen")

REBOOT_DEFAULT_S = 0.2


class FaultSpecError(ValueError):
    """A fault spec that cannot be parsed; the message names the spec and the reason."""


class Fault:
    """One fault: ``Fault(kind, start_s, duration_s=inf, target="", **params)`` (see module doc)."""

    __slots__ = ("kind", "start_s", "duration_s", "target", "params")

    def __init__(
        self, kind: str, start_s: float, duration_s: float = math.inf, target: str = "", **params: float
    ) -> None:
        if kind not in KINDS:
            raise FaultSpecError(f"unknown fault kind {kind!r} (have {', '.join(KINDS)})")
        targets, defaults = KINDS[kind]
        if targets is None:
            if target:
                raise FaultSpecError(f"{kind}: takes no target (got {target!r})")
        elif target not in targets:
            raise FaultSpecError(f"{kind}: target {target!r} not one of {', '.join(targets)}")
        bad = set(params) - set(defaults)
        if bad:
            raise FaultSpecError(
                f"{kind}: unknown parameter(s) {', '.join(sorted(bad))} (have {list(defaults)})"
            )
        if not (math.isfinite(start_s) and start_s >= 0):
            raise FaultSpecError(f"{kind}: start must be a finite time >= 0 s")
        if kind == "reboot" and math.isinf(duration_s):
            duration_s = REBOOT_DEFAULT_S
        if not duration_s >= 0:
            raise FaultSpecError(f"{kind}: duration must be >= 0 s")
        p = {**defaults, **{k: float(v) for k, v in params.items()}}
        if kind == "drop" and not 0.0 <= p["p"] <= 1.0:
            raise FaultSpecError("drop: p must be in [0, 1]")
        self.kind = kind
        self.start_s = float(start_s)
        self.duration_s = float(duration_s)
        self.target = target
        self.params: Mapping[str, float] = MappingProxyType(p)

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s

    def __repr__(self) -> str:
        return f"Fault({self.spec()!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Fault) and self.spec() == other.spec()

    def __hash__(self) -> int:
        return hash(self.spec())

    def spec(self) -> str:
        """The canonical spec string (round-trips through :meth:`parse`)."""
        s = self.kind + (f":{self.target}" if self.target else "") + f"@{self.start_s:g}"
        if math.isfinite(self.duration_s):
            s += f"+{self.duration_s:g}"
        defaults = KINDS[self.kind][1]
        extra = [f"{k}={v:g}" for k, v in self.params.items() if v != defaults[k]]
        return ",".join([s, *extra])

    @classmethod
    def parse(cls, spec: str) -> Fault:
        """Parse ``KIND[:TARGET]@START[+DURATION][,KEY=VALUE...]``; raises :class:`FaultSpecError`."""
        text = spec.strip()
        head, *kvs = [part.strip() for part in text.split(",")]
        if "@" not in head:
            raise FaultSpecError(f"{spec!r}: expected KIND[:TARGET]@START[+DURATION]")
        what, when = head.split("@", 1)
        kind, _, target = what.partition(":")
        try:
            if "+" in when:
                a, b = when.split("+", 1)
                start, dur = float(a), float(b)
            else:
                start, dur = float(when), math.inf
            params: dict[str, float] = {}
            for kv in kvs:
                if not kv:
                    continue
                k, sep, v = kv.partition("=")
                if not sep:
                    raise FaultSpecError(f"{spec!r}: parameter {kv!r} is not KEY=VALUE")
                params[k.strip()] = float(int(v, 0)) if v.strip().lower().startswith("0x") else float(v)
        except ValueError as exc:
            if isinstance(exc, FaultSpecError):
                raise
            raise FaultSpecError(f"{spec!r}: bad number ({exc})") from None
        try:
            return cls(kind.strip().lower(), start, dur, target.strip().lower(), **params)
        except FaultSpecError as exc:
            raise FaultSpecError(f"{spec!r}: {exc}") from None


def check_protocol(faults: Iterable[Fault], protocol: str) -> None:
    """Raise :class:`FaultSpecError` for a fault the ``protocol``'s emulator does not implement."""
    for f in faults:
        if protocol == "canopen":
            ok = f.kind in (*CANOPEN_KINDS, "silence") or (
                f.kind in ("drop", "duplicate", "dlc") and f.target in (*CANOPEN_TX_TARGETS, "cmd")
            )
            if f.kind == "duplicate" or f.kind == "dlc":
                ok = ok and f.target != "cmd"
        else:
            ok = f.kind not in CANOPEN_KINDS and f.target not in CANOPEN_TX_TARGETS
        if not ok:
            raise FaultSpecError(f"{f.spec()!r}: not implemented by the {protocol} emulator")


class ActiveFaults:
    """The faults active at one instant, indexed for the firmware's per-tick use."""

    __slots__ = ("faults", "drop_tx", "drop_rx", "delay_tx", "dup_tx", "dlc_tx", "sensor", "silence", "estop",
                 "rebooting", "unknown", "fw_bits")  # fmt: skip

    def __init__(self, faults: Iterable[Fault]) -> None:
        self.faults = tuple(faults)
        self.drop_tx: dict[str, float] = {}
        self.drop_rx: dict[str, float] = {}
        self.delay_tx: dict[str, float] = {}
        self.dup_tx: dict[str, int] = {}
        self.dlc_tx: dict[str, int] = {}
        self.sensor: dict[str, Fault] = {}
        self.silence = False
        self.estop = False
        self.rebooting: Fault | None = None
        self.unknown: list[tuple[int, int]] = []
        self.fw_bits: tuple[str, ...] = ()
        bits = []
        for f in self.faults:
            k, tg, p = f.kind, f.target, f.params
            if k == "drop":
                if tg in RX_TARGETS:
                    self.drop_rx[RX_TARGETS[tg]] = p["p"]
                else:
                    for n in TX_TARGETS[tg]:
                        self.drop_tx[n] = p["p"]
            elif k == "delay":
                for n in TX_TARGETS[tg]:
                    self.delay_tx[n] = p["ms"] * 1e-3
            elif k == "duplicate":
                for n in TX_TARGETS[tg]:
                    self.dup_tx[n] = max(1, int(p["n"]))
            elif k == "dlc":
                for n in TX_TARGETS[tg]:
                    self.dlc_tx[n] = int(p["dlc"])
            elif k in ("freeze", "stuck", "noise", "range"):
                self.sensor[tg] = f  # last one listed wins
            elif k == "silence":
                self.silence = True
            elif k == "estop":
                self.estop = True
            elif k == "reboot":
                self.rebooting = f
            elif k == "unknown":
                self.unknown.append((int(p["id"]), int(p["dlc"])))
            elif k == "fwfault":
                bits.append(tg)
        self.fw_bits = tuple(bits)

    def __bool__(self) -> bool:
        return bool(self.faults)

    def newly_active(self, before: ActiveFaults) -> list[Fault]:
        """The faults active here that were not in ``before``, in plan order."""
        was = set(before.faults)
        return [f for f in self.faults if f not in was]

    def truncated(self, name: str, data: bytes) -> bytes:
        """``data`` of frame ``name`` cut (zero-padded) to the DLC its ``dlc`` fault gives (-1: one byte
        short), or as it is."""
        dlc = self.dlc_tx.get(name)
        if dlc is None:
            return data
        return (data + bytes(8))[: max(0, min(8, len(data) - 1 if dlc < 0 else dlc))]


class FaultPlan:
    """``FaultPlan([Fault(...), ...], seed=0)``; ``at(t)`` returns the :class:`ActiveFaults` at ``t``."""

    def __init__(self, faults: Iterable[Fault] = (), seed: int | None = 0) -> None:
        self.faults: tuple[Fault, ...] = tuple(faults)
        self._events = sorted({0.0, *(f.start_s for f in self.faults), *(f.end_s for f in self.faults)})
        self._events = [e for e in self._events if math.isfinite(e)]
        self._lo = -math.inf
        self._hi = -math.inf
        self._active = ActiveFaults(())
        rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
        self._u = rng
        self.gauss = Gauss(rng)
        self._ubuf: list[float] = []
        self._ui = 0

    @classmethod
    def parse(cls, specs: str | Iterable[str], seed: int | None = 0) -> FaultPlan:
        """From one ``;``-separated string or an iterable of spec strings."""
        items = specs.split(";") if isinstance(specs, str) else [p for s in specs for p in s.split(";")]
        return cls([Fault.parse(s) for s in items if s.strip()], seed=seed)

    def __len__(self) -> int:
        return len(self.faults)

    def __bool__(self) -> bool:
        return bool(self.faults)

    def at(self, t: float) -> ActiveFaults:
        """Active faults at time ``t`` (cheap unless ``t`` crossed a start or end)."""
        if self._lo <= t < self._hi:
            return self._active
        self._active = ActiveFaults(f for f in self.faults if f.active(t))
        lo, hi = -math.inf, math.inf
        for e in self._events:
            if e <= t:
                lo = e
            else:
                hi = e
                break
        self._lo, self._hi = lo, hi
        return self._active

    def uniform(self) -> float:
        """A seeded U[0, 1) sample for probabilistic faults."""
        if self._ui >= len(self._ubuf):
            self._ubuf = self._u.random(1024).tolist()
            self._ui = 0
        x = self._ubuf[self._ui]
        self._ui += 1
        return x

    def hits(self, p: float | None) -> bool:
        """Whether a fault of probability ``p`` (None: no such fault) strikes now (draws only if p < 1)."""
        return p is not None and (p >= 1.0 or self.uniform() < p)

    def specs(self) -> list[str]:
        return [f.spec() for f in self.faults]
