"""Command-line values, checked while typer parses them (``typer.Option(parser=...)``).

A bad value ends the command before anything starts with one line naming the option, the value and the
allowed range, exit 2 (docs/shutdown-and-errors.md): ``command line: --duration: -1: must be a
finite number in (0, 86400] s``. The ranges are the project's own: the config
validator's (``app/config.py``), the SCHED_FIFO priorities of this host, the emulator's fault-spec
parser, ``replay``'s ``--set`` parser; the bus-load limit of the profile's CAN bus is checked once the
profile is loaded (:func:`check_rate`). Each factory returns a parser for one option; typer calls it on
the given value and on the default.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import TYPE_CHECKING, NoReturn

import typer

if TYPE_CHECKING:
    from anklebot_hil.device.profile import Profile

Parser = Callable[[object], object]


def fail(msg: str, code: int = 2) -> NoReturn:
    """One red line on stderr, then exit ``code`` (2: bad input, nothing started)."""
    typer.secho(msg, err=True, fg=typer.colors.RED)
    raise typer.Exit(code)


def _bad(option: str, value: object, why: str) -> NoReturn:
    fail(f"command line: {option}: {value}: {why}")


def _float(option: str, value: object) -> float:
    try:
        return float(value)  # type: ignore[arg-type]  # a str from the command line, or the default
    except (TypeError, ValueError):
        _bad(option, repr(value), "not a number")


def _interval(lo: float, hi: float, lo_open: bool) -> str:
    if math.isinf(hi):
        return f"{'>' if lo_open else '>='} {lo:g}"
    return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}]"


def number(
    option: str, lo: float, hi: float = math.inf, *, lo_open: bool = False, unit: str = "", why: str = ""
) -> Parser:
    """A finite float in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``)."""

    def parse(value: object) -> float:
        x = _float(option, value)
        if not (math.isfinite(x) and lo <= x <= hi) or (lo_open and x == lo):
            span = _interval(lo, hi, lo_open) + (f" {unit}" if unit else "")
            _bad(option, value, f"must be a finite number {span}" + (f" ({why})" if why else ""))
        return x

    return parse


def integer(option: str, lo: int, hi: int | None = None, why: str = "") -> Parser:
    """An int ``>= lo`` (and ``<= hi``)."""

    def parse(value: object) -> int:
        try:
            n = int(str(value), 10)
        except ValueError:
            _bad(option, repr(value), "not an integer")
        if n < lo or (hi is not None and n > hi):
            span = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
            _bad(option, value, f"must be an integer {span}" + (f" ({why})" if why else ""))
        return n

    return parse


def seconds(option: str, lo: float = 0.0, *, lo_open: bool = True, why: str = "") -> Parser:
    """A finite duration in ``(lo, 24 h]`` (``[lo, 24 h]`` with ``lo_open=False``): the range of
    ``[experiment].duration_s``."""

    def parse(value: object) -> float:
        from anklebot_hil.app.config import MAX_DURATION_S  # imported when used: cheap --help

        return number(option, lo, MAX_DURATION_S, lo_open=lo_open, unit="s", why=why)(value)  # type: ignore[return-value]

    return parse


def rate_hz(option: str = "--rate") -> Parser:
    """A loop rate the daemon config allows with the default ``[safety]`` (``app.config.min_rate_hz``:
    100-5000 Hz); :func:`check_rate` then checks the bus load."""

    def parse(value: object) -> float:
        from anklebot_hil.app.config import RATE_MAX_HZ, min_rate_hz
        from anklebot_hil.safety.config import SafetyConfig

        lo, why = min_rate_hz(SafetyConfig())  # demo and study run the default [safety]
        return number(option, lo, RATE_MAX_HZ, unit="Hz", why=why)(value)  # type: ignore[return-value]

    return parse


def seed(option: str = "--seed") -> Parser:
    """A random seed: numpy's generators take integers >= 0 only."""
    return integer(option, 0, why="a numpy seed")


def fifo_priority(option: str) -> Parser:
    """A SCHED_FIFO priority of this host (Linux: 1-99)."""
    lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    return integer(option, lo, hi, why="SCHED_FIFO priorities")


def fault_spec(value: object) -> str:
    """An emulator fault (``--fault``), parsed by the emulator's own parser (``firmware_sim.faults``)."""
    from firmware_sim.faults import FaultPlan, FaultSpecError

    text = str(value)
    try:
        FaultPlan.parse(text)
    except FaultSpecError as exc:
        fail(f"command line: --fault: {exc}")
    return text


def observer_set(value: object) -> str:
    """``replay --set observer.param=value``, checked against the observer bank's bounds."""
    from anklebot_hil.evaluation.replay import ReplayError, parse_set

    text = str(value)
    try:
        parse_set(text)
    except ReplayError as exc:
        fail(f"command line: {exc}")
    return text


def check_rate(profile: Profile, rate: float, option: str = "--rate") -> None:
    """``rate`` within what the profile's CAN bus carries (``device/busload.py``), else exit 2."""
    from anklebot_hil.device.busload import BusLoadError, check_profile_bus_load

    try:
        check_profile_bus_load(profile.can, rate)
    except BusLoadError as exc:
        _bad(option, f"{rate:g} Hz", str(exc))
