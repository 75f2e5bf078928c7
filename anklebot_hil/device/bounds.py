"""Physical bounds on the settings that can disable or blunt a safety check (issue #36).

A field annotated ``Annotated[float, Within(lo, hi, unit, why)]`` is refused outside ``[lo, hi]`` by
pydantic with one message naming the value and the allowed range, ``why`` being the physical argument
for the range. Cross-field rules (an offset within its sensor's range, a count within one second at
the loop rate) raise :func:`out_of_range` from model or field validators.

The only switch that lifts these bounds is the device profile's ``unsafe_for_testing = true``: the
profile validates inside :func:`unsafe_for_testing`, and so does the daemon's ``[safety]`` table when
it is built for such a profile (``loop.daemon.Daemon``). ``anklebot-hil run`` refuses such a profile
and ``doctor`` reports it as a failure (``app.preflight.check_not_unsafe``); ``demo`` and tests may use
it. A daemon config file's ``[safety]`` table is always validated with the bounds.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, GetCoreSchemaHandler
from pydantic_core import PydanticCustomError, core_schema

#: the error type of every bound refusal (``profile.format_validation_error`` reads its ``field``)
ERROR_TYPE = "physical_range"

_LIFTED: ContextVar[bool] = ContextVar("anklebot_hil_unsafe_for_testing", default=False)


@contextmanager
def unsafe_for_testing(enabled: bool = True) -> Iterator[None]:
    """Validate with the physical bounds lifted while inside (``enabled=False``: no change)."""
    token = _LIFTED.set(enabled or _LIFTED.get())
    try:
        yield
    finally:
        _LIFTED.reset(token)


def bounds_lifted() -> bool:
    """True inside :func:`unsafe_for_testing` (the profile said ``unsafe_for_testing = true``)."""
    return _LIFTED.get()


def fmt(value: Any) -> str:
    """A value as the refusal prints it (``1e+300``, ``99999999999``, ``0x0``)."""
    if isinstance(value, bool) or not isinstance(value, float):
        return str(value)
    return f"{value:g}"


def out_of_range(value: Any, allowed: str, why: str, field: str = "") -> PydanticCustomError:
    """The refusal: ``VALUE is outside the allowed range ALLOWED (WHY)``; ``field`` names the field
    when a model validator (loc: the model) raises it for one of its fields."""
    return PydanticCustomError(
        ERROR_TYPE,
        "{value} is outside the allowed range {allowed} ({why})",
        {"value": fmt(value), "allowed": allowed, "why": why, "field": field},
    )


@dataclass(frozen=True)
class Within:
    """Annotated metadata: ``lo <= value <= hi`` (strict at an ``open_*`` end), unless
    :func:`bounds_lifted`."""

    lo: float
    hi: float
    unit: str
    why: str
    open_lo: bool = False
    open_hi: bool = False

    @property
    def allowed(self) -> str:
        lo, hi = "(" if self.open_lo else "[", ")" if self.open_hi else "]"
        return f"{lo}{fmt(self.lo)}, {fmt(self.hi)}{hi} {self.unit}".rstrip()

    def check(self, value: Any) -> Any:
        above = value > self.lo if self.open_lo else value >= self.lo
        below = value < self.hi if self.open_hi else value <= self.hi
        if not _LIFTED.get() and not (above and below):
            raise out_of_range(value, self.allowed, self.why)
        return value

    def __get_pydantic_core_schema__(
        self, source: Any, handler: GetCoreSchemaHandler
    ) -> core_schema.CoreSchema:
        return core_schema.no_info_after_validator_function(self.check, handler(source))


def within_fields(model: type[BaseModel], prefix: str = "") -> Iterator[tuple[str, Within]]:
    """(dotted field path, bound) of every :class:`Within` field of ``model`` and its sub-models."""
    for name, info in model.model_fields.items():
        path = f"{prefix}{name}"
        for meta in info.metadata:
            if isinstance(meta, Within):
                yield path, meta
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            yield from within_fields(ann, f"{path}.")


def bounds_table(*tables: tuple[str, type[BaseModel]]) -> str:
    """The markdown table of docs/safety.md ("Bounded settings"): one row per :class:`Within` field."""
    rows = ["| field | allowed range | why |", "|---|---|---|"]
    for where, model in tables:
        for path, b in within_fields(model):
            rows.append(f"| {where}`{path}` | {b.allowed} | {b.why} |")
    return "\n".join(rows)
