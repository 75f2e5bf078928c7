"""Simulated patient: the active ankle torque tau_a and the foot impedance per instructed mode.

Pure, float-only per call. The design notes leave the patient to the emulator; this model makes the three
modes of paper Section 2.2 differ as described there:

* **passive** - relaxed: no intended torque, only effort noise; foot impedance = the passive (B_p, K_p).
* **resistive** - co-contraction: the foot impedance becomes the resistive (B_r, K_r) (the plant's foot
  side), *plus* active resistance against the robot's motion: a delayed hold-neutral PD
  ``u = -k_r th - b_r th'`` (``k_r`` a fraction of the true resistive stiffness); effort noise doubled.
* **cooperative** - the patient follows the reference shown on the screen while the daemon reduces the
  robot's gains; foot impedance = ``User.impedance(COOPERATIVE)`` (mean). The intention shifts the
  ankle's equilibrium to the (anticipated) reference - ``K_h th_ref + B_h th_ref'`` (the equilibrium-point
  view of voluntary movement), compensates most of gravity, and closes a delayed PD on the tracking error.

Muscle delay: the intended torque ``u`` is computed from what the patient perceives now (angle, velocity,
screen) and emitted ``profile.emulator.muscle_delay_ms`` later through a preallocated delay line; a change
of instructed mode also takes effect after the delay, and the impedance then blends to the new mode's value
with a first-order time constant (co-contraction takes time). The cooperative feed-forward anticipates the
(predictable) reference by the same delay (linear extrapolation), so it lines up with the reference as a
trained tracker would; the feedback part is not anticipated. Effort noise: seeded white noise low-pass
filtered (4 Hz), steady-state std ``profile.emulator.effort_noise_nm`` x a per-mode gain, added after the
delay. ``|u|`` is capped at ``max_torque_nm``.

Forms (:mod:`firmware_sim.patients`, ``PatientParams.form`` = the profile's ``[emulator.patient]``): a
form scales or replaces the intended torque before the delay (``fatigue``, ``bursts``) or adds an
involuntary torque after it (``spastic``, ``clonus``, ``tremor``), in every mode; the default
``tracking`` is this patient unchanged.

Stability: the delayed gains are kept below the non-delayed ones they act against (``k_r``, ``k_t`` below
the joint stiffness; ``b_r``, ``b_t`` below the joint damping), for which the loop is stable for any delay.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from anklebot_hil.core.frozen import reduce_by_constructor
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.patient_forms import PatientForm
from anklebot_hil.device.profile import Profile
from firmware_sim.noise import LowPassNoise
from firmware_sim.patients import FormModel, make_form
from firmware_sim.plant import PlantParams


@dataclass(frozen=True, slots=True)
class PatientParams:
    """Patient behaviour constants (SI units)."""

    def __reduce__(self) -> tuple[type, tuple[Any, ...]]:  # copy/pickle, also when compiled
        return reduce_by_constructor(self)

    delay_s: float = 0.12
    effort_noise_nm: float = 0.15
    noise_cutoff_hz: float = 4.0
    noise_gain: tuple[float, float, float] = (1.0, 2.0, 1.5)  # passive, resistive, cooperative
    resist_stiffness_fraction: float = 0.5  # k_r / K_h(resistive)
    resist_damping_nms: float = 1.0  # b_r
    coop_feedforward: float = 1.0  # fraction of the own impedance moved to the reference
    coop_gravity_comp: float = 0.8  # fraction of G(theta) compensated when following
    coop_stiffness_nm: float = 20.0  # k_t, tracking-error feedback
    coop_damping_nms: float = 0.3  # b_t
    anticipation_s: float | None = None  # default: = delay_s
    max_torque_nm: float = 20.0
    impedance_tau_s: float = 0.15
    dref_cutoff_hz: float = 8.0  # low-pass of the differentiated screen reference
    #: the form (``[emulator.patient]``, :mod:`firmware_sim.patients`); ``None``: ``tracking``
    form: PatientForm | None = None

    @classmethod
    def from_profile(cls, profile: Profile, **overrides: object) -> PatientParams:
        e = profile.emulator
        kw: dict[str, object] = {
            "delay_s": e.muscle_delay_ms * 1e-3,
            "effort_noise_nm": e.effort_noise_nm,
            "form": e.patient,
        }
        kw.update(overrides)
        return cls(**kw)  # type: ignore[arg-type]


class Patient:
    """``update(theta, dtheta, theta_ref, mode) -> tau_a`` once per control period ``dt``.

    After each update, ``damping``/``stiffness`` hold the foot impedance the plant must use this period
    and ``mode`` the mode currently in effect (the instructed one, delayed).
    """

    __slots__ = (
        "pp",
        "dt",
        "_imp",
        "_mgx",
        "_noise",
        "_gain",
        "_n",
        "_u",
        "_m",
        "_i",
        "_alpha",
        "_antic",
        "_kr",
        "_ref_prev",
        "_dref",
        "_dref_a",
        "_primed",
        "damping",
        "stiffness",
        "mode",
        "intent",
        "form",
        "_vol",
        "_invol",
    )

    def __init__(
        self,
        params: PatientParams,
        plant_params: PlantParams,
        dt: float,
        rng: np.random.Generator | int | None = 0,
        mode: Mode = Mode.PASSIVE,
    ) -> None:
        if dt <= 0:
            raise ValueError("dt must be > 0")
        self.pp = params
        self.dt = dt
        self._imp = {Mode(m): v for m, v in plant_params.impedance.items()}
        self._mgx = plant_params.gravity_mgx
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        self._noise = LowPassNoise(gen, params.effort_noise_nm, params.noise_cutoff_hz, dt)
        self._gain = params.noise_gain
        self._n = max(0, round(params.delay_s / dt))
        self._u = [0.0] * max(self._n, 1)
        self._m = [int(mode)] * max(self._n, 1)
        self._i = 0
        self._alpha = 1.0 - math.exp(-dt / params.impedance_tau_s) if params.impedance_tau_s > 0 else 1.0
        self._antic = params.delay_s if params.anticipation_s is None else params.anticipation_s
        self._kr = params.resist_stiffness_fraction * self._imp[Mode.RESISTIVE][1]
        self._ref_prev = 0.0
        self._dref = 0.0
        self._dref_a = math.exp(-2.0 * math.pi * params.dref_cutoff_hz * dt)
        self._primed = False
        self.damping, self.stiffness = self._imp[Mode(mode)]
        self.mode = Mode(mode)
        self.intent = 0.0
        self.form: FormModel = make_form(params.form, dt, gen)  # after the noise: its stream is spawned
        self._vol = self.form.VOLUNTARY
        self._invol = self.form.INVOLUNTARY

    @property
    def delay_samples(self) -> int:
        return self._n

    @property
    def resist_stiffness_nm_rad(self) -> float:
        """k_r of the delayed resistance (N m/rad): ``resist_stiffness_fraction`` x the resistive K."""
        return self._kr

    def _intent(self, mode: int, theta: float, dtheta: float, ref: float, dref: float) -> float:
        pp = self.pp
        if mode == Mode.RESISTIVE:
            u = -self._kr * theta - pp.resist_damping_nms * dtheta
        elif mode == Mode.COOPERATIVE:
            b_h, k_h = self._imp[Mode.COOPERATIVE]
            ref_p = ref + dref * self._antic
            u = (
                pp.coop_feedforward * (k_h * ref_p + b_h * dref)
                + pp.coop_gravity_comp * self._mgx * math.cos(ref_p)
                + pp.coop_stiffness_nm * (ref - theta)
                + pp.coop_damping_nms * (dref - dtheta)
            )
        else:
            u = 0.0
        lim = pp.max_torque_nm
        return lim if u > lim else (-lim if u < -lim else u)

    def update(
        self, theta: float, dtheta: float, theta_ref: float, mode: int, dtheta_ref: float | None = None
    ) -> float:
        """Active torque tau_a (N m) for this period; ``dtheta_ref`` is differentiated if not given."""
        if dtheta_ref is None:
            if not self._primed:
                self._ref_prev = theta_ref
                self._primed = True
            raw = (theta_ref - self._ref_prev) / self.dt
            self._ref_prev = theta_ref
            a = self._dref_a
            self._dref = a * self._dref + (1.0 - a) * raw
            dtheta_ref = self._dref
        n = self._n
        u_now = self._intent(mode, theta, dtheta, theta_ref, dtheta_ref)
        if self._vol:
            u_now = self.form.voluntary(u_now, int(mode))
        if n == 0:
            u, m = u_now, int(mode)
        else:
            i = self._i  # slot written n periods ago
            u, m = self._u[i], self._m[i]
            self._u[i] = u_now
            self._m[i] = int(mode)
            self._i = i + 1 if i + 1 < n else 0
        self.mode = Mode(m) if m != self.mode else self.mode
        b_t, k_t = self._imp[self.mode]
        al = self._alpha
        self.damping += al * (b_t - self.damping)
        self.stiffness += al * (k_t - self.stiffness)
        self.intent = u
        if self._invol:  # involuntary torque after the delay; the sum capped like the intent
            lim = self.pp.max_torque_nm
            u += self.form.involuntary(theta, dtheta, m)
            u = lim if u > lim else (-lim if u < -lim else u)
        return u + self._gain[m] * self._noise.next()
