"""The hardware boundary: what the daemon's cycle reads from and writes to the robot, whatever the bus.

The cycle (:mod:`anklebot_hil.loop.daemon`) talks to one :class:`Hardware`, in the manner of ros2_control's
``SystemInterface``: :meth:`Hardware.read` leaves this cycle's measurements in a preallocated
:class:`Sensors` (updated in place, nothing allocated per cycle), :meth:`Hardware.write` sends the
command, and a lifecycle (:class:`HwState`, :class:`Lifecycle`) says what the device should be doing.
Frames, object dictionaries and device state machines stay behind it: the cycle never sees a frame id.

Implementations are chosen by name (the device profile's ``[can] protocol``, default ``"dbc"``): a name
registered with :func:`register`, or else the module ``anklebot_hil.device.<name>_hardware``, which
registers itself when imported. A new implementation is one such module plus the profile entry.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import pkgutil
import re
from collections.abc import Callable
from enum import IntEnum
from typing import TYPE_CHECKING, Any, Protocol

from anklebot_hil.device.frames import FrameCounters, Freshness

if TYPE_CHECKING:  # the profile imports this module to check ``[can] protocol``
    import can

    from anklebot_hil.device.profile import Profile

NAN = float("nan")


class HwState(IntEnum):
    """Lifecycle state of the hardware (ros2_control's, plus FAULT as a state of its own).

    UNCONFIGURED: built, the device not yet brought up (a lockstep emulator runs the cycle from here);
    INACTIVE: the device answers, the motor is held disabled; ACTIVE: the drive may be given torque
    (:meth:`Hardware.write` ``enable``); FAULT: a stop-level fault is latched, torque off until reset.
    """

    UNCONFIGURED = 0
    INACTIVE = 1
    ACTIVE = 2
    FAULT = 3


class Sensors:
    """This cycle's measurements and device state, updated in place by :meth:`Hardware.read`.

    SI units. An implementation fills what its device measures and derives the rest: a drive that
    reports torque sets ``tau_motor_nm`` and the equivalent ``current_a`` (``Units.current_of_tau``),
    one that reports current the other way round. ``fault_word`` uses the bits of
    :class:`~anklebot_hil.device.protocol.FaultBit` and ``state`` the values of
    :class:`~anklebot_hil.device.protocol.FwState` (the supervisor's vocabulary); an implementation
    maps its device's status word and emergencies onto them. The bus-health fields marked "delta" are
    counts since the consumer last zeroed them (the supervisor's input, once per evaluation).
    """

    __slots__ = (
        "theta", "motor_angle_rad", "current_a", "tau_motor_nm", "force_n", "tau_lc_nm", "force_saturated",
        "drive_enabled", "estop", "watchdog", "fault_word", "state", "status_age", "reboots",
        "counters", "freshness", "slots", "cmd_seq", "truth",
        "error_frames", "send_failures", "tx_queue_full", "malformed", "bus_off", "emcy_code", "emcy_node",
    )  # fmt: skip

    def __init__(self, counters: FrameCounters | None = None) -> None:
        self.theta = 0.0  # joint angle (rad), zero offset removed
        # motor-side encoder (rad of the motor shaft, continuous, arbitrary origin), sampled with the
        # motor current (its freshness is the current's); NaN = this hardware reports none
        self.motor_angle_rad = NAN
        self.current_a = 0.0  # motor current (A, as reported or derived from the torque)
        self.tau_motor_nm = 0.0  # joint torque of the motor (N m): tau_r of the observers
        self.force_n = 0.0  # load-cell force (N, before tare)
        self.tau_lc_nm = 0.0  # interaction torque from the load cell (N m, tare removed)
        self.force_saturated = False
        self.drive_enabled = False  # the drive reports its power stage enabled
        self.estop = False  # E-stop pressed now
        self.watchdog = False  # the device's command watchdog tripped
        self.fault_word = 0  # FaultBit bits
        self.state = 0  # FwState value
        self.status_age = 0  # cycles since the last status report of the device
        self.reboots = 0  # device reboots seen (cumulative)
        self.counters = counters if counters is not None else FrameCounters()
        self.freshness = Freshness(self.counters)  # per sensor (SENSORS): seq, age, gaps, periods
        self.slots = self.freshness.slots
        self.cmd_seq = 0  # sequence number of the last command written
        self.truth = [NAN, NAN, NAN, NAN]  # emulator truth (theta, dtheta, tau_int, tau_a); NaN on a robot
        self.error_frames = 0  # bus error frames (delta)
        self.send_failures = 0  # frames that could not be sent (delta)
        self.tx_queue_full = 0  # ... of which because the transmit queue was full (delta)
        self.malformed = 0  # received frames that could not be used (delta)
        self.bus_off = False  # the controller is bus-off (state)
        self.emcy_code = 0  # error code of the device's last emergency (CANopen EMCY; 0 = none)
        self.emcy_node = 0  # ... and the node that sent it (recorded: the /safety event log's source)


class Lifecycle:
    """The hardware's state machine (:class:`HwState`), one per implementation (it owns one).

    ``activate`` / ``deactivate`` (the operator's ``enable_motor`` / ``disable_motor``) are remembered
    across configuration and faults; ``configured`` (the implementation's bring-up succeeded) leaves
    UNCONFIGURED; ``error`` (the supervisor latched a stop-level fault) enters FAULT from any state;
    ``reset`` (``reset_faults``) calls ``on_reset`` (what the device needs to clear its own latches,
    e.g. one fault-reset command) and returns to where the device would otherwise be. Plain state: an
    implementation reads :attr:`state` where its device needs it (a CiA 402 drive's target state).
    """

    def __init__(self, on_reset: Callable[[], None] | None = None) -> None:
        self.state = HwState.UNCONFIGURED
        self.want_active = False  # the operator asked for the motor (enable_motor, not disable_motor)
        self.is_configured = False
        self._on_reset = on_reset

    def _settled(self) -> HwState:
        if not self.is_configured:
            return HwState.UNCONFIGURED
        return HwState.ACTIVE if self.want_active else HwState.INACTIVE

    def configured(self) -> None:
        self.is_configured = True
        if self.state != HwState.FAULT:
            self.state = self._settled()

    def activate(self) -> tuple[bool, str]:
        if self.state == HwState.FAULT:
            return False, "hardware in fault: reset_faults first"
        self.want_active = True
        self.state = self._settled()
        return True, f"hardware {self.state.name.lower()}"

    def deactivate(self) -> tuple[bool, str]:
        self.want_active = False
        if self.state != HwState.FAULT:
            self.state = self._settled()
        return True, f"hardware {self.state.name.lower()}"

    def error(self) -> None:
        self.state = HwState.FAULT

    def reset(self) -> None:
        if self._on_reset is not None:
            self._on_reset()
        self.state = self._settled()


class Hardware(Protocol):
    """What the cycle calls. ``read`` and ``write`` run once per cycle in every lifecycle state (a
    lockstep emulator needs no bring-up), allocate nothing, never block and never raise."""

    name: str  # the registered name (``[can] protocol``)
    sensors: Sensors  # the one object :meth:`read` updates
    lifecycle: Lifecycle

    def read(self, t: float) -> Sensors:
        """Take in everything the device sent since the last call; returns :attr:`sensors`."""
        ...

    def write(self, t: float, tau_cmd: float, enable: bool, theta_ref: float, mode: int) -> None:
        """Send this cycle's torque command (N m) and drive enable; ``theta_ref`` (rad) and ``mode``
        (:class:`~anklebot_hil.core.protocol_of_use.Mode`) are what an emulated patient is shown. A device
        that needs a cycle trigger (a CANopen SYNC) sends it here, after the command."""
        ...

    def configure(self, timeout_s: float, poll_s: float, stop: Callable[[], bool] | None) -> bool:
        """Bring the device up and wait until every sensor has reported, then sensor ages restart and
        ``lifecycle.configured()``. False on timeout or ``stop()`` (still UNCONFIGURED)."""
        ...


class HardwareSetup:
    """What the daemon hands an implementation's factory. ``sim_bus``: the emulator's truth and display
    channel, if it has one; ``can_log``: where raw frames go (``loop.ports.CanLog``), for
    implementations that have frames; ``options``: implementation-specific (the ``dbc`` one takes
    ``protocol``, a loaded :class:`~anklebot_hil.device.protocol.Protocol`). A plain class, not a
    dataclass: compiled, a dataclass would need ``Profile`` at run time (imported for types only)."""

    def __init__(
        self,
        profile: Profile,
        bus: can.BusABC | None,
        rate_hz: float,
        sim_bus: can.BusABC | None = None,
        can_log: Any = None,
        options: dict[str, Any] | None = None,
    ) -> None:
        self.profile = profile
        self.bus = bus
        self.rate_hz = rate_hz
        self.sim_bus = sim_bus
        self.can_log = can_log
        self.options = options


Factory = Callable[[HardwareSetup], Hardware]
_REGISTRY: dict[str, Factory] = {}
_NAME = re.compile(r"[a-z][a-z0-9_]*")
_SUFFIX = "_hardware"


class UnknownHardware(ValueError):
    """A ``[can] protocol`` that names no implementation (the message lists the known ones)."""


def register(name: str, factory: Factory) -> None:
    """Make ``factory`` the implementation called ``name`` (replacing any of that name)."""
    if not _NAME.fullmatch(name):
        raise ValueError(f"hardware name {name!r}: lower-case letters, digits and _ only")
    _REGISTRY[name] = factory


def _module_of(name: str) -> str:
    return f"{__package__}.{name}{_SUFFIX}"


def known() -> list[str]:
    """Registered names and the ``*_hardware`` modules of this package (not imported), sorted."""
    names = set(_REGISTRY)
    spec = importlib.util.find_spec(__package__ or "anklebot_hil.device")
    for mod in pkgutil.iter_modules(spec.submodule_search_locations if spec is not None else None):
        if mod.name.endswith(_SUFFIX) and _NAME.fullmatch(stem := mod.name[: -len(_SUFFIX)]):
            names.add(stem)
    return sorted(names)


def check_name(name: str) -> str:
    """``name`` if an implementation of that name exists (without importing it), else UnknownHardware."""
    if name in _REGISTRY or (_NAME.fullmatch(name) and importlib.util.find_spec(_module_of(name))):
        return name
    raise UnknownHardware(f"unknown hardware protocol {name!r} (known: {', '.join(known())})")


def factory(name: str) -> Factory:
    """The factory registered as ``name``, importing ``anklebot_hil.device.<name>_hardware`` first if
    needed (the module registers itself)."""
    if name not in _REGISTRY:
        importlib.import_module(_module_of(check_name(name)))
        if name not in _REGISTRY:
            raise UnknownHardware(f"module {_module_of(name)} registers no hardware called {name!r}")
    return _REGISTRY[name]


def build(setup: HardwareSetup) -> Hardware:
    """The implementation the profile names (``[can] protocol``), constructed (UNCONFIGURED)."""
    return factory(setup.profile.can.protocol)(setup)


def receiver(bus: Any) -> Callable[[], Any]:
    """The non-blocking receive an implementation's drain calls: ``bus.poll`` where the bus has one
    (the project's in-process and shared-memory buses: python-can's ``recv(0)`` adds a timestamp and
    a log call per frame on the hot path), else ``bus.recv(0.0)`` (SocketCAN, python-can's own buses)."""
    poll = getattr(bus, "poll", None)
    if callable(poll):
        return poll  # type: ignore[no-any-return]
    return functools.partial(bus.recv, 0.0)
