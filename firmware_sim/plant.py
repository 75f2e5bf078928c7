"""Coupled robot + foot plant for the firmware emulator (design notes "Physics", paper Eqs. 3-4).

Pure, float-only (no numpy in :meth:`Plant.step`): in in-process realtime runs the emulator shares the
GIL with the daemon, so a control period must cost a few microseconds.

One rigid 1-DoF joint; two bodies share ``theta`` and are joined through the AFO load cell:

* robot side: ``I_r th'' + B_r th' + tau_f(th') + tau_stop(th, th') = tau_r + tau_int``
* foot side:  ``I_h th'' + B_h th' + K_h th + G(th) = tau_a - tau_int``,  ``G = m g x_cm cos(th)``

Summing gives the paper's Eq. 3 (``I_hr = I_r + I_h``, ``B_hr = B_r + B_h``); ``tau_int`` then follows from
the robot-side equation (the rigid-joint constraint). ``tau_int`` is signed "positive = torque acting on
the robot in +theta", which is what the load cell measures and the interaction observers estimate.

Friction (Eq. 4, read as in the design notes) is evaluated with a Karnopp stick-slip test *inside* the
integrator, not a smooth approximation:

* stuck (``th' = 0`` exactly): friction balances the net non-friction torque ``F`` on the joint while
  ``|F| <= tau_s``; the body does not move (no chatter);
* breakaway (``|th'| <= delta`` and ``|F| >= tau_s``): ``tau_c sgn(F)``;
* sliding: ``tau_c sgn(th') + tau_v th'``;
* a sliding joint sticks (``th'`` set to exactly 0) when its velocity enters the ``delta`` band or
  crosses zero within a sub-step while ``|F| < tau_s``.

Departure from Eq. 4: the paper tests ``|tau_r|`` against ``tau_s``; physically the joint friction sees
the *net* applied torque (motor + patient - spring - gravity - end stop), so that is used here. The
observers' nominal model (``anklebot_hil.core.model.friction_eq4``) keeps the paper's ``tau_r`` reading: the
difference is a genuine model mismatch, as on the real robot.

Integrator: semi-implicit (symplectic) Euler with ``profile.emulator.substeps`` fixed sub-steps per control
period, inputs held (zero-order hold) over the period. Justification: one force evaluation per sub-step
(cheap), no energy drift on the lightly damped joint, and with discontinuous friction and the stick/slip
switching a higher-order Runge-Kutta loses its order at every switch anyway. At Ts = 0.5 ms and 4
sub-steps, ``omega h <= 0.04`` even against the end stops, far inside the stability limit ``omega h < 2``;
the free response matches the analytic one to ~0.15 % of the amplitude (tests; the error is
first order in h, from the explicit damping term).

Hard end stops (optional, on by default) are a one-sided stiff spring-damper at the profile's
``range_of_motion.hard_*_rad`` acting on the robot side (they are part of the mechanism).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from anklebot_hil.core.frozen import reduce_by_constructor
from anklebot_hil.core.protocol_of_use import Impedance, Mode, User
from anklebot_hil.device.profile import Profile


def _sgn(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@dataclass(frozen=True, slots=True)
class PlantParams:
    """True physical parameters of one robot + user (SI units, names as in the design notes)."""

    def __reduce__(self) -> tuple[type, tuple[Any, ...]]:  # copy/pickle, also when compiled
        return reduce_by_constructor(self)

    robot_inertia: float  # I_r, kg m^2
    robot_damping: float  # B_r, N m s/rad
    foot_inertia: float  # I_h, kg m^2
    impedance: dict[Mode, tuple[float, float]]  # mode -> (B_h, K_h) of the foot side
    static_friction: float  # tau_s, N m
    coulomb_friction: float  # tau_c, N m
    viscous_friction: float  # tau_v, N m s/rad
    stiction_velocity: float  # delta, rad/s
    gravity_mgx: float  # m g x_cm, N m
    hard_min: float = -0.75  # rad
    hard_max: float = 0.55  # rad
    stop_stiffness: float = 2000.0  # N m/rad
    stop_damping: float = 10.0  # N m s/rad
    factors: dict[str, float] = field(default_factory=dict)  # true/nominal ratio per parameter

    @property
    def total_inertia(self) -> float:
        return self.robot_inertia + self.foot_inertia


def true_parameters(
    profile: Profile,
    user_id: int | str,
    seed: int | np.random.SeedSequence | np.random.Generator | None = 0,
    identification_error: float | None = None,
) -> PlantParams:
    """True parameters = profile nominal x (1 + e), e ~ U(-eps, +eps) per parameter, seeded.

    ``eps`` defaults to ``profile.emulator.identification_error`` (15 %). Perturbed: I_r, B_r, I_h, the
    passive and resistive (B_h, K_h), tau_s, tau_c, tau_v, and the user's own m and x_cm (the daemon's
    nominal gravity uses the profile's averaged m, x_cm, paper Sec. 2.3, a second genuine mismatch). The
    stiction band delta is a numerical band, not perturbed. tau_s keeps its excess over tau_c:
    ``tau_s = tau_c' + (tau_s - tau_c) x factor`` (independent 15 % errors on 3.88 and 3.76 would make
    tau_s < tau_c half the time). Cooperative impedance
    = ``User.impedance(COOPERATIVE)`` of the perturbed user (mean of passive and resistive unless the
    profile sets it).
    """
    eps = profile.emulator.identification_error if identification_error is None else identification_error
    if not 0.0 <= eps < 1.0:
        raise ValueError("identification_error must be in [0, 1)")
    rng = np.random.default_rng(seed)
    names = (
        "robot_inertia",
        "robot_damping",
        "foot_inertia",
        "passive_damping",
        "passive_stiffness",
        "resistive_damping",
        "resistive_stiffness",
        "cooperative_damping",
        "cooperative_stiffness",
        "static_excess",
        "coulomb_friction",
        "viscous_friction",
        "mass",
        "com",
    )
    draws = rng.uniform(-eps, eps, size=len(names)) if eps > 0 else np.zeros(len(names))
    fac = {n: float(1.0 + d) for n, d in zip(names, draws, strict=True)}
    user: User = profile.user(user_id)
    coop = user.cooperative
    true_user = replace_user(
        user,
        foot_inertia_kgm2=user.foot_inertia_kgm2 * fac["foot_inertia"],
        passive=Impedance(
            damping_nms_per_rad=user.passive.damping_nms_per_rad * fac["passive_damping"],
            stiffness_nm_per_rad=user.passive.stiffness_nm_per_rad * fac["passive_stiffness"],
        ),
        resistive=Impedance(
            damping_nms_per_rad=user.resistive.damping_nms_per_rad * fac["resistive_damping"],
            stiffness_nm_per_rad=user.resistive.stiffness_nm_per_rad * fac["resistive_stiffness"],
        ),
        cooperative=None
        if coop is None
        else Impedance(
            damping_nms_per_rad=coop.damping_nms_per_rad * fac["cooperative_damping"],
            stiffness_nm_per_rad=coop.stiffness_nm_per_rad * fac["cooperative_stiffness"],
        ),
    )
    imp = {
        m: (true_user.impedance(m).damping_nms_per_rad, true_user.impedance(m).stiffness_nm_per_rad)
        for m in Mode
    }
    f = profile.friction
    tau_c = f.coulomb_nm * fac["coulomb_friction"]
    tau_s = tau_c + (f.static_nm - f.coulomb_nm) * fac["static_excess"]
    rom = profile.range_of_motion
    return PlantParams(
        robot_inertia=profile.robot.inertia_kgm2 * fac["robot_inertia"],
        robot_damping=profile.robot.damping_nms_per_rad * fac["robot_damping"],
        foot_inertia=true_user.foot_inertia_kgm2,
        impedance=imp,
        static_friction=tau_s,
        coulomb_friction=tau_c,
        viscous_friction=f.viscous_nms_per_rad * fac["viscous_friction"],
        stiction_velocity=f.stiction_velocity_rad_s,
        gravity_mgx=user.mass_kg * fac["mass"] * profile.gravity.g_m_s2 * user.com_m * fac["com"],
        hard_min=rom.hard_min_rad,
        hard_max=rom.hard_max_rad,
        factors=fac,
    )


def replace_user(user: User, **changes: object) -> User:
    """A copy of a (frozen) pydantic ``User`` with some fields changed."""
    data = user.model_dump()
    data.update({k: (v.model_dump() if isinstance(v, Impedance) else v) for k, v in changes.items()})
    return User.model_validate(data)


@dataclass(slots=True)
class PlantState:
    """Plant state at the end of the last :meth:`Plant.step` (one object, updated in place)."""

    t: float = 0.0
    theta: float = 0.0  # rad
    dtheta: float = 0.0  # rad/s
    ddtheta: float = 0.0  # rad/s^2
    tau_int: float = 0.0  # N m, load-cell torque, positive = acting on the robot in +theta
    tau_friction: float = 0.0  # N m, friction on the robot (left-hand side of the robot equation)
    tau_stop: float = 0.0  # N m, end-stop torque (left-hand side of the robot equation)
    tau_motor: float = 0.0  # N m, motor torque actually applied over the last period
    tau_a: float = 0.0  # N m, patient active torque over the last period
    stuck: bool = True

    def copy(self) -> PlantState:
        return replace(self)


class Plant:
    """Integrates the coupled plant; ``step(tau_motor, tau_a, dt)`` advances one control period.

    ``friction``, ``gravity`` and ``end_stops`` switch the respective terms (tests). The foot impedance
    ``foot_damping``/``foot_stiffness`` are plain attributes the patient model updates each period
    (co-contraction, cooperative = mean; ``set_mode``).
    """

    __slots__ = (
        "p",
        "substeps",
        "friction",
        "gravity",
        "end_stops",
        "foot_damping",
        "foot_stiffness",
        "state",
        "_theta",
        "_v",
        "_stuck",
        "_t",
    )

    def __init__(
        self,
        params: PlantParams,
        substeps: int = 4,
        theta0: float = 0.0,
        dtheta0: float = 0.0,
        mode: Mode = Mode.PASSIVE,
        friction: bool = True,
        gravity: bool = True,
        end_stops: bool = True,
    ) -> None:
        if substeps < 1:
            raise ValueError("substeps must be >= 1")
        self.p = params
        self.substeps = int(substeps)
        self.friction = friction
        self.gravity = gravity
        self.end_stops = end_stops
        self.foot_damping, self.foot_stiffness = params.impedance[Mode(mode)]
        self._theta = float(theta0)
        self._v = float(dtheta0)
        self._stuck = friction and self._v == 0.0
        self._t = 0.0
        self.state = PlantState(theta=self._theta, dtheta=self._v, stuck=self._stuck)

    def set_mode(self, mode: Mode) -> None:
        """Jump the foot impedance to the true value of ``mode`` (the patient model blends instead)."""
        self.foot_damping, self.foot_stiffness = self.p.impedance[Mode(mode)]

    def _forces(self, th: float, v: float, tau_in: float) -> tuple[float, float, float]:
        """(F_static, F_damp, tau_stop): non-friction torque on the joint split as F = F_static - F_damp."""
        p = self.p
        f_static = tau_in - self.foot_stiffness * th
        if self.gravity:
            f_static -= p.gravity_mgx * math.cos(th)
        ts = 0.0
        if self.end_stops:
            if th > p.hard_max:
                ts = p.stop_stiffness * (th - p.hard_max) + p.stop_damping * v
                if ts < 0.0:
                    ts = 0.0
            elif th < p.hard_min:
                ts = p.stop_stiffness * (th - p.hard_min) + p.stop_damping * v
                if ts > 0.0:
                    ts = 0.0
        return f_static - ts, (p.robot_damping + self.foot_damping) * v, ts

    def _friction(self, v: float, f_static: float, f_net: float, stuck: bool) -> tuple[float, bool]:
        """(tau_f, stuck) by the Karnopp test (Eq. 4 as in the design notes)."""
        p = self.p
        if stuck or abs(v) <= p.stiction_velocity:
            if abs(f_static) < p.static_friction:
                return f_static, True  # stuck: friction balances the applied torque
            return p.coulomb_friction * _sgn(f_net), False  # breakaway
        return p.coulomb_friction * _sgn(v) + p.viscous_friction * v, False

    def step(self, tau_motor: float, tau_a: float, dt: float) -> PlantState:
        """Advance one control period ``dt`` with ``tau_motor`` (robot) and ``tau_a`` (patient) held.

        Returns :attr:`state` (the same object every call, updated in place; ``.copy()`` to keep one).
        """
        n = self.substeps
        h = dt / n
        p = self.p
        inertia = p.robot_inertia + p.foot_inertia
        tau_in = tau_motor + tau_a
        th = self._theta
        v = self._v
        stuck = self._stuck
        friction = self.friction
        delta = p.stiction_velocity
        tau_s = p.static_friction
        for _ in range(n):
            f_static, f_damp, _ts = self._forces(th, v, tau_in)
            if friction:
                if stuck:
                    if abs(f_static) <= tau_s:
                        continue  # stays stuck: th' = 0 exactly, th unchanged
                    stuck = False
                    tf = p.coulomb_friction * _sgn(f_static)
                elif abs(v) <= delta:
                    if abs(f_static) < tau_s:
                        stuck = True
                        v = 0.0
                        continue
                    tf = p.coulomb_friction * _sgn(f_static - f_damp)
                else:
                    tf = p.coulomb_friction * (1.0 if v > 0.0 else -1.0) + p.viscous_friction * v
            else:
                tf = 0.0
            a = (f_static - f_damp - tf) / inertia
            v_new = v + a * h
            th += v_new * h
            if friction and (v_new * v < 0.0 or abs(v_new) <= delta) and abs(f_static) < tau_s:
                stuck = True
                v_new = 0.0
            v = v_new
        self._theta = th
        self._v = v
        self._stuck = stuck
        self._t += dt
        # Report forces, acceleration and tau_int at the end-of-period state (same inputs held).
        f_static, f_damp, ts = self._forces(th, v, tau_in)
        if friction:
            tf, now_stuck = self._friction(v, f_static, f_static - f_damp, stuck)
        else:
            tf, now_stuck = 0.0, False
        a = 0.0 if now_stuck else (f_static - f_damp - tf) / inertia
        s = self.state
        s.t = self._t
        s.theta = th
        s.dtheta = v
        s.ddtheta = a
        s.tau_friction = tf
        s.tau_stop = ts
        s.tau_motor = tau_motor
        s.tau_a = tau_a
        s.stuck = stuck
        # Robot side: I_r th'' + B_r th' + tau_f + tau_stop = tau_r + tau_int.
        s.tau_int = p.robot_inertia * a + p.robot_damping * v + tf + ts - tau_motor
        return s
