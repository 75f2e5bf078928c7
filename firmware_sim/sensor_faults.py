"""The DBC firmware's sensor frames (ENCODER, MOTOR_CURRENT, LOAD_CELL) of one tick while a sensor fault
of :mod:`firmware_sim.faults` is in force: ``freeze``, ``stuck``, ``noise`` or ``range`` (a raw value
outside the DBC's range)."""

from __future__ import annotations

from collections.abc import Callable, Mapping

from firmware_sim.faults import ActiveFaults, Fault, FaultPlan
from firmware_sim.robot import clip
from firmware_sim.sensors import Sensors


def faulted_value(
    target: str, value: float, af: ActiveFaults, plan: FaultPlan, frozen: Mapping[Fault, float]
) -> float | None:
    """Faulted physical value (rad, A, N) of sensor ``target``; None = send a raw out-of-DBC-range value."""
    f = af.sensor.get(target)
    if f is None:
        return value
    kind = f.kind
    if kind == "freeze":
        return frozen.get(f, value)
    if kind == "stuck":
        return f.params["value"]
    if kind == "noise":
        return value + f.params["sigma"] * plan.gauss.next()
    return None  # range


def faulted_sensor_frames(
    pk: Mapping[str, Callable[..., bytes]],
    sens: Sensors,
    af: ActiveFaults,
    plan: FaultPlan,
    frozen: Mapping[Fault, float],
    theta: float,
    current: float,
    force: float,
    sat: bool,
    seq: int,
    status: tuple[int, int, int, int],
) -> tuple[bytes, bytes, bytes]:
    """ENCODER, MOTOR_CURRENT and LOAD_CELL payloads of the true ``theta`` (rad), ``current`` (A) and
    ``force`` (N) with the sensor faults of ``af`` applied; ``status`` = MOTOR_CURRENT's (enable, fault,
    estop, watchdog) bits."""
    theta_f = faulted_value("encoder", theta, af, plan, frozen)
    current_f = faulted_value("current", current, af, plan, frozen)
    force_f = faulted_value("load_cell", force, af, plan, frozen)
    motor_f = faulted_value("motor_encoder", theta, af, plan, frozen)
    en, fault_bit, estop, wd = status
    mc = sens.motor_counts(theta if motor_f is None else motor_f)
    enc = b"\xff\x7f" + bytes((seq,)) if theta_f is None else pk["ENCODER"](sens.encoder_counts(theta_f), seq)
    cur = (
        b"\xff\x7f" + bytes((en | fault_bit << 1 | estop << 2 | wd << 3, seq, mc & 0xFF, mc >> 8))
        if current_f is None
        else pk["MOTOR_CURRENT"](clip(current_f, 20.0), en, fault_bit, estop, wd, seq, mc)
    )
    lc = (
        b"\xff\x7f" + bytes((1, seq))
        if force_f is None
        else pk["LOAD_CELL"](clip(force_f, 100.0), 1 if sat or abs(force_f) >= sens.range_n else 0, seq)
    )
    return enc, cur, lc
