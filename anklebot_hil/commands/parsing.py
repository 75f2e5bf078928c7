"""Operator commands' requests: the verbs, their strict models with bounds, parsing and dispatch.

A command is a verb and a JSON object payload. :func:`parse_command` validates it (JSON, verb, types,
bounds: :class:`CommandError` with the reason, nothing applied); :func:`apply_command` hands a valid
one to the loop's :class:`DaemonControl` (in the loop thread, from
:class:`~anklebot_hil.commands.inbox.CommandInbox`).
"""

from __future__ import annotations

import math
from typing import Any, Literal, Protocol, runtime_checkable

import orjson
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.observers import bank


def __getattr__(name: str) -> object:
    """``OBSERVERS`` (instance names, algorithm_model) and ``PARAM_BOUNDS`` (algorithm -> parameter
    -> inclusive (low, high)): read from the observer bank at the time of the lookup. GMO gain K_I
    (Eqs. 8-10); KF / KF-M process and measurement noise scale q, r (Eqs. 13-15, 18-20)."""
    if name == "OBSERVERS":
        return bank.names()
    if name == "PARAM_BOUNDS":
        return bank.param_bounds()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


#: Stop-class verbs: a priority lane in the inbox, their own queryable (never behind other commands).
STOP_VERBS: frozenset[str] = frozenset({"disable_motor", "stop_experiment"})

#: Upper bound of an experiment's duration (s).
MAX_DURATION_S = 3600.0
MAX_PAYLOAD_BYTES = 4096


def observer_algorithm(observer: str) -> str:
    """``"kfm_int"`` -> ``"kfm"``."""
    return observer.rsplit("_", 1)[0]


class CommandModel(BaseModel):
    """Strict: no extra keys, no type coercion ("1" is not 1, true is not 1)."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class SetMode(CommandModel):
    mode: Literal["passive", "resistive", "cooperative"]

    @property
    def mode_enum(self) -> Mode:
        return Mode[self.mode.upper()]


class StartExperiment(CommandModel):
    experiment: int = Field(ge=1, le=3, description="1 sine, 2 gait passive, 3 gait resistive")
    user: int | None = Field(default=None, ge=1, le=6)
    duration_s: float | None = Field(default=None, gt=0.0, le=MAX_DURATION_S, allow_inf_nan=False)


class StopExperiment(CommandModel):
    pass


class EnableMotor(CommandModel):
    pass


class DisableMotor(CommandModel):
    pass


class ResetFaults(CommandModel):
    pass


class SetObserverParam(CommandModel):
    observer: str  # an instance of the observer bank (bank.names()), checked below
    param: str
    value: float = Field(allow_inf_nan=False)

    @model_validator(mode="after")
    def _in_table(self) -> SetObserverParam:
        if self.observer not in bank.names():
            raise ValueError(f"unknown observer {self.observer!r} (one of {', '.join(bank.names())})")
        table = bank.param_bounds()[observer_algorithm(self.observer)]
        if self.param not in table:
            raise ValueError(
                f"param {self.param!r} is not tunable on {self.observer} (tunable: {sorted(table)})"
            )
        lo, hi = table[self.param]
        if not (lo <= self.value <= hi) or not math.isfinite(self.value):
            raise ValueError(f"{self.observer}.{self.param} = {self.value} out of bounds [{lo:g}, {hi:g}]")
        return self


#: verb -> request model.
VERBS: dict[str, type[CommandModel]] = {
    "set_mode": SetMode,
    "start_experiment": StartExperiment,
    "stop_experiment": StopExperiment,
    "enable_motor": EnableMotor,
    "disable_motor": DisableMotor,
    "reset_faults": ResetFaults,
    "set_observer_param": SetObserverParam,
}


@runtime_checkable
class DaemonControl(Protocol):
    """What the loop implements. Each method runs in the loop thread and returns ``(ok, reason)``.

    A refusal (``ok`` False, e.g. the supervisor refuses ``reset_faults`` while a fault persists)
    must leave the daemon unchanged.
    """

    def set_mode(self, mode: Mode) -> tuple[bool, str]: ...

    def start_experiment(
        self, experiment: int, user: int | None, duration_s: float | None
    ) -> tuple[bool, str]: ...

    def stop_experiment(self) -> tuple[bool, str]: ...

    def enable_motor(self) -> tuple[bool, str]: ...

    def disable_motor(self) -> tuple[bool, str]: ...

    def reset_faults(self) -> tuple[bool, str]: ...

    def set_observer_param(self, observer: str, param: str, value: float) -> tuple[bool, str]: ...


class CommandError(ValueError):
    """A command rejected before it reached the loop; the message is the reason."""


def _format_validation(err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<payload>"
        msg = e["msg"].removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}")
    return "; ".join(parts)


def parse_command(verb: str, payload: bytes | bytearray | str | None) -> CommandModel:
    """Validate one command; raise :class:`CommandError` with the reason. Empty payload = ``{}``."""
    model = VERBS.get(verb)
    if model is None:
        raise CommandError(f"unknown verb {verb!r} (known: {', '.join(VERBS)})")
    if payload is None or len(payload) == 0:
        data: Any = {}
    else:
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise CommandError(f"payload too large ({len(payload)} > {MAX_PAYLOAD_BYTES} bytes)")
        try:
            data = orjson.loads(payload)
        except orjson.JSONDecodeError as exc:
            raise CommandError(f"bad JSON: {exc}") from None
    if not isinstance(data, dict):
        raise CommandError(f"payload must be a JSON object, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise CommandError(_format_validation(err)) from None


def apply_command(verb: str, cmd: CommandModel, control: DaemonControl) -> tuple[bool, str]:
    """Dispatch a validated command to the loop's control surface (loop thread)."""
    if isinstance(cmd, SetMode):
        return control.set_mode(cmd.mode_enum)
    if isinstance(cmd, StartExperiment):
        return control.start_experiment(cmd.experiment, cmd.user, cmd.duration_s)
    if isinstance(cmd, SetObserverParam):
        return control.set_observer_param(cmd.observer, cmd.param, cmd.value)
    return getattr(control, verb)()
