"""Per-cycle cost of each patient form beside ``tracking``, interleaved, as a share of the 500 us period.

    .venv/bin/python benchmarks/patient_forms_cost.py [--rounds 15] [--cycles 4000]

One emulated robot per form (``firmware.build_robot``, user 1, seed 0, cooperative mode, effort noise
on). Each round runs ``--cycles`` periods of ``physics_step`` (patient + plant + drive) with the motor
alternating +-8 N m at 2 Hz against a sine reference, for every form in turn (the order rotates each
round, so that every form sees the same host drift). Prints per form the minimum and median us per
cycle over the rounds, the difference to ``tracking`` and the share of the 2 kHz period. Not a test:
docs/emulator.md, "Patient forms".
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.patient_forms import FORMS
from anklebot_hil.device.profile import load_profile, with_patient_form
from firmware_sim.robot import Robot, build_robot, physics_step

DT = 5e-4
PERIOD_US = DT * 1e6


def _run(robot: Robot, k0: int, cycles: int) -> float:
    """Seconds per cycle of ``cycles`` physics steps from cycle ``k0`` on."""
    plant, patient, sensors = robot.plant, robot.patient, robot.sensors
    t0 = time.perf_counter()
    for k in range(k0, k0 + cycles):
        t = k * DT
        tau = 8.0 if (2.0 * t) % 1.0 < 0.5 else -8.0
        physics_step(plant, patient, sensors, tau, 0.17 * math.sin(1.57 * t), 2)
    return (time.perf_counter() - t0) / cycles


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--cycles", type=int, default=4000)
    a = ap.parse_args()
    prof = load_profile()
    forms = list(FORMS)
    robots = {f: build_robot(with_patient_form(prof, f), 1, 0, DT, mode=Mode.COOPERATIVE) for f in forms}
    for f in forms:  # warm-up
        _run(robots[f], 0, 500)
    times: dict[str, list[float]] = {f: [] for f in forms}
    for r in range(a.rounds):
        order = forms[r % len(forms) :] + forms[: r % len(forms)]
        for f in order:
            times[f].append(_run(robots[f], 500 + r * a.cycles, a.cycles) * 1e6)
    base = min(times["tracking"])
    print(f"physics_step (patient + plant + drive) per 2 kHz cycle, {a.rounds} rounds x {a.cycles} cycles")
    print(f"{'form':<10} {'min us':>8} {'median us':>10} {'+ vs tracking':>14} {'% of 500 us':>12}")
    for f in forms:
        lo, med = min(times[f]), statistics.median(times[f])
        print(f"{f:<10} {lo:8.2f} {med:10.2f} {lo - base:+14.2f} {100 * lo / PERIOD_US:11.2f}%")


if __name__ == "__main__":
    main()
