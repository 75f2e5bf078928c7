"""Emulator plant: analytic free response, Karnopp stick-slip, gravity equilibrium, end stops, seeding."""

from __future__ import annotations

import math

import pytest

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.profile import load_profile
from firmware_sim.plant import Plant, PlantParams, true_parameters

DT = 5e-4


def _params(b: float = 0.7, k: float = 20.0, **kw: float) -> PlantParams:
    base = dict(
        robot_inertia=0.010,
        robot_damping=0.10,
        foot_inertia=0.016,
        impedance={m: (b, k) for m in Mode},
        static_friction=3.88,
        coulomb_friction=3.76,
        viscous_friction=0.61,
        stiction_velocity=0.05,
        gravity_mgx=1.507 * 9.81 * 0.05,
    )
    base.update(kw)
    return PlantParams(**base)


def _run(plant: Plant, tau_m: float, tau_a: float, seconds: float) -> list[tuple[float, float, float, float]]:
    out = []
    for _ in range(round(seconds / DT)):
        s = plant.step(tau_m, tau_a, DT)
        out.append((s.theta, s.dtheta, s.tau_friction, s.tau_int))
    return out


def test_free_response_matches_analytic_damped_oscillator() -> None:
    p = _params(b=0.7, k=20.0)
    plant = Plant(p, substeps=4, theta0=0.1, friction=False, gravity=False, end_stops=False)
    inertia, damping, stiff = p.total_inertia, p.robot_damping + 0.7, 20.0
    wn = math.sqrt(stiff / inertia)
    zeta = damping / (2.0 * math.sqrt(stiff * inertia))
    wd = wn * math.sqrt(1.0 - zeta * zeta)
    worst = 0.0
    for i, (th, _, _, _) in enumerate(_run(plant, 0.0, 0.0, 2.0), start=1):
        t = i * DT
        exact = 0.1 * math.exp(-zeta * wn * t) * (math.cos(wd * t) + zeta * wn / wd * math.sin(wd * t))
        worst = max(worst, abs(th - exact))
    assert 0.1 < zeta < 0.9
    assert worst < 0.01 * 0.1  # within 1 % of the initial amplitude (actually ~1e-4)


def test_step_response_settles_at_tau_over_k() -> None:
    plant = Plant(_params(b=0.7, k=25.0), theta0=0.0, friction=False, gravity=False, end_stops=False)
    th = _run(plant, 2.0, 0.5, 3.0)[-1][0]
    assert th == pytest.approx(2.5 / 25.0, rel=1e-4)


@pytest.mark.parametrize("frac", [0.0, 0.5, 0.9, 0.999])
def test_torque_below_static_friction_stays_stuck_without_chatter(frac: float) -> None:
    p = _params(k=0.0)
    plant = Plant(p, gravity=False, end_stops=False)
    tau = frac * p.static_friction
    rows = _run(plant, tau, 0.0, 2.0)
    assert all(th == 0.0 and v == 0.0 for th, v, _, _ in rows)  # exactly, every sample
    assert all(f == tau for _, _, f, _ in rows)  # friction balances the applied torque
    assert plant.state.stuck and plant.state.ddtheta == 0.0


def test_torque_above_static_friction_breaks_away_with_coulomb_viscous() -> None:
    p = _params(k=0.0)
    plant = Plant(p, gravity=False, end_stops=False)
    tau = 1.05 * p.static_friction
    rows = _run(plant, tau, 0.0, 1.0)
    v = [r[1] for r in rows]
    assert v[0] > 0.0 and all(b >= a for a, b in zip(v, v[1:], strict=False))  # accelerates monotonically
    s = plant.state
    assert not s.stuck
    assert s.tau_friction == pytest.approx(p.coulomb_friction + p.viscous_friction * s.dtheta)
    a_exp = (tau - s.tau_friction - (p.robot_damping + 0.7) * s.dtheta) / p.total_inertia
    assert s.ddtheta == pytest.approx(a_exp)
    # terminal velocity (tau - tau_c) / (tau_v + B)
    assert v[-1] == pytest.approx(
        (tau - p.coulomb_friction) / (p.viscous_friction + p.robot_damping + 0.7), rel=1e-3
    )


def test_breakaway_on_torque_ramp_at_static_friction() -> None:
    """Paper Eq. 5 ramp: motion starts when the applied torque reaches tau_s (within one ramp step)."""
    p = _params(k=0.0)
    plant = Plant(p, gravity=False, end_stops=False)
    h = 4.0  # N m/s
    for i in range(4000):
        tau = h * i * DT
        s = plant.step(tau, 0.0, DT)
        if s.dtheta != 0.0:
            break
    assert tau == pytest.approx(p.static_friction, abs=h * DT * 1.01)


def test_sliding_spring_mass_sticks_once_and_never_chatters() -> None:
    """Released from 0.3 rad on a spring: slides, reverses a few times, sticks where |K th| < tau_s."""
    p = _params(b=0.2, k=20.0)
    plant = Plant(p, theta0=0.3, gravity=False, end_stops=False)
    rows = _run(plant, 0.0, 0.0, 3.0)
    stick = next(i for i, r in enumerate(rows) if r[1] == 0.0 and all(q[1] == 0.0 for q in rows[i:]))
    assert stick < len(rows) // 2
    tail = rows[stick:]
    assert len({r[0] for r in tail}) == 1  # angle frozen
    assert abs(20.0 * tail[0][0]) < p.static_friction
    signs = [math.copysign(1.0, r[2]) for r in tail if r[2] != 0.0]
    assert all(s == signs[0] for s in signs)  # friction sign never flips while stuck
    v_sign_changes = sum(1 for a, b in zip(rows, rows[1:], strict=False) if a[1] * b[1] < 0.0)
    assert v_sign_changes <= 6  # a handful of physical reversals, no chatter


def test_gravity_equilibrium() -> None:
    """Frictionless foot on its passive spring sags to K th + m g x cos th = 0."""
    p = _params(b=0.7, k=20.0)
    plant = Plant(p, friction=False, end_stops=False)
    th = _run(plant, 0.0, 0.0, 4.0)[-1][0]
    x = 0.0
    for _ in range(50):  # Newton on f(x) = K x + mgx cos x
        x -= (20.0 * x + p.gravity_mgx * math.cos(x)) / (20.0 - p.gravity_mgx * math.sin(x))
    assert x < -0.03
    assert th == pytest.approx(x, abs=1e-6)
    # Motor holding the foot at 0 against gravity: tau_m = mgx, tau_int = -tau_m.
    plant = Plant(_params(b=0.7, k=0.0), friction=False, end_stops=False)
    s = _run(plant, p.gravity_mgx, 0.0, 1.0)[-1]
    assert s[0] == pytest.approx(0.0, abs=1e-12)
    assert s[3] == pytest.approx(-p.gravity_mgx, abs=1e-9)


def test_static_friction_holds_foot_against_gravity() -> None:
    """|G| = 0.74 N m < tau_s: the foot does not sag from rest with friction on."""
    plant = Plant(_params(b=0.7, k=0.0), end_stops=False)
    rows = _run(plant, 0.0, 0.0, 1.0)
    assert all(r[0] == 0.0 and r[1] == 0.0 for r in rows)


def test_interaction_torque_satisfies_both_body_equations() -> None:
    p = _params(b=0.9, k=30.0)
    plant = Plant(p, theta0=0.2)
    for i in range(3000):
        tau_m = 8.0 * math.sin(2 * math.pi * 1.3 * i * DT)
        tau_a = 1.5 * math.cos(2 * math.pi * 0.7 * i * DT)
        s = plant.step(tau_m, tau_a, DT)
        robot = p.robot_inertia * s.ddtheta + p.robot_damping * s.dtheta + s.tau_friction + s.tau_stop
        foot = (
            p.foot_inertia * s.ddtheta + 0.9 * s.dtheta + 30.0 * s.theta + p.gravity_mgx * math.cos(s.theta)
        )
        assert robot == pytest.approx(tau_m + s.tau_int, abs=1e-9)
        assert foot == pytest.approx(tau_a - s.tau_int, abs=1e-9)


def test_end_stop_limits_travel() -> None:
    p = _params(b=0.7, k=0.0)
    plant = Plant(p, gravity=False)
    th = max(r[0] for r in _run(plant, 12.0, 0.0, 2.0))
    assert p.hard_max < th < p.hard_max + 12.0 / p.stop_stiffness + 0.01
    s = plant.state
    assert s.stuck and s.dtheta == 0.0  # at rest on the stop, friction holding the remainder
    assert abs(12.0 - s.tau_stop) <= p.static_friction + 1e-9


def test_true_parameters_seeded_and_bounded() -> None:
    prof = load_profile()
    a = true_parameters(prof, 1, seed=3)
    b = true_parameters(prof, 1, seed=3)
    c = true_parameters(prof, 1, seed=4)
    assert a == b and a != c
    assert all(0.85 <= f <= 1.15 for f in a.factors.values())
    assert a.static_friction >= a.coulomb_friction
    zero = true_parameters(prof, 2, seed=3, identification_error=0.0)
    u = prof.user(2)
    assert zero.foot_inertia == u.foot_inertia_kgm2
    assert zero.impedance[Mode.RESISTIVE] == (2.4, 95.0)
    assert zero.impedance[Mode.COOPERATIVE] == pytest.approx((0.5 * (0.9 + 2.4), 0.5 * (28.0 + 95.0)))
    assert zero.gravity_mgx == pytest.approx(u.mass_kg * 9.81 * u.com_m)
    wide = true_parameters(prof, 1, seed=3, identification_error=0.3)
    assert max(abs(f - 1.0) for f in wide.factors.values()) > 0.15
    with pytest.raises(ValueError):
        true_parameters(prof, 1, identification_error=1.5)
