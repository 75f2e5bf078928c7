"""The emulated robot without a device front end: true parameters, plant, patient and sensor models,
one physics period, and the ground truth and statistics every front end reports.

:class:`~firmware_sim.firmware.Firmware` (the DBC frames) and
:class:`~firmware_sim.canopen_devices.CanopenEmulator` (CiA 402 drive + CiA 404 force sensor) both drive
a :class:`Robot` built by :func:`build_robot`, step it with :func:`physics_step` and report it with
:func:`robot_truth`, :func:`truth_sample` and :func:`robot_stats`.
"""

from __future__ import annotations

from dataclasses import replace as dc_replace
from typing import NamedTuple
from typing import Protocol as TypingProtocol

import numpy as np

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.profile import Profile
from firmware_sim.faults import FaultPlan
from firmware_sim.noise import child_rngs
from firmware_sim.patient import Patient, PatientParams
from firmware_sim.plant import Plant, PlantParams, PlantState, true_parameters
from firmware_sim.sensors import Sensors


class Stoppable(TypingProtocol):
    """What a device's run loop polls: a ``threading.Event`` or the CLI's signal flag."""

    def is_set(self) -> bool: ...


class SimLinkEnd(TypingProtocol):
    """The device's end of a sim channel that is not a bus
    (:class:`~anklebot_hil.device.shm_sim_link.ShmSimLink`)."""

    def write_truth(self, theta: float, dtheta: float, tau_int: float, tau_a: float) -> None: ...

    def read_display(self) -> tuple[float, int, int] | None: ...


class Truth(NamedTuple):
    """Ground truth at the end of the last tick (in-process evaluation; also sent as SIM_TRUTH_A/B)."""

    t: float
    seq: int
    theta: float
    dtheta: float
    ddtheta: float
    tau_int: float
    tau_a: float
    tau_motor: float
    tau_friction: float
    mode: int
    stuck: bool


def plant_rng(seed: int | None) -> np.random.Generator:
    """The stream an emulator seeded ``seed`` draws its true plant from (the first of its three child
    streams: plant, patient, sensors). ``Firmware(plant_seed=S)`` and reports that rebuild the plant of
    ``identify --seed S`` use this one rule."""
    return child_rngs(seed, 3)[0]


class Robot(NamedTuple):
    """The emulated robot and user without a bus: true parameters, plant, patient and sensor models."""

    params: PlantParams
    plant: Plant
    patient: Patient
    sensors: Sensors


def build_robot(
    prof: Profile,
    user_id: int | str,
    seed: int | None,
    dt: float,
    *,
    mode: Mode = Mode.PASSIVE,
    identification_error: float | None = None,
    theta0: float = 0.0,
    patient_params: PatientParams | None = None,
    friction: bool = True,
    gravity: bool = True,
    end_stops: bool = True,
    foot_attached: bool = True,
    plant_seed: int | None = None,
) -> Robot:
    """The robot every emulated device front end (:class:`~firmware_sim.firmware.Firmware`, the CANopen
    nodes of :mod:`firmware_sim.canopen_devices`) drives: ``seed`` splits into the plant, patient and sensor
    streams (:func:`plant_rng`); the arguments are :class:`~firmware_sim.firmware.Firmware`'s of the same
    names."""
    r_plant, r_patient, r_sensors = child_rngs(seed, 3)
    if plant_seed is not None:  # the same robot and users in every session (identify --seed S)
        r_plant = plant_rng(plant_seed)
    params: PlantParams = true_parameters(prof, user_id, r_plant, identification_error)
    if not foot_attached:  # unloaded robot (friction identification): no foot, no gravity, no patient
        params = dc_replace(
            params, foot_inertia=0.0, impedance={m: (0.0, 0.0) for m in Mode}, gravity_mgx=0.0
        )
    plant = Plant(
        params,
        prof.emulator.substeps,
        theta0=theta0,
        mode=mode,
        friction=friction,
        gravity=gravity,
        end_stops=end_stops,
    )
    pp = patient_params if patient_params is not None else PatientParams.from_profile(prof)
    if not foot_attached:
        pp = dc_replace(pp, effort_noise_nm=0.0)
    patient = Patient(pp, params, dt, r_patient, mode=mode)
    sensors = Sensors(prof, r_sensors)
    return Robot(params, plant, patient, sensors)


def physics_step(
    plant: Plant, patient: Patient, sensors: Sensors, tau_cmd: float, theta_ref: float, mode: int
) -> PlantState:
    """One period: the patient's torque from what it sees, then the plant with the torque the drive applies
    for the command ``tau_cmd`` (torque-gain error)."""
    s = plant.state
    tau_a = patient.update(s.theta, s.dtheta, theta_ref, mode)
    plant.foot_damping = patient.damping
    plant.foot_stiffness = patient.stiffness
    return plant.step(sensors.applied_torque(tau_cmd), tau_a, patient.dt)


def robot_truth(plant: Plant, patient: Patient, t: float, seq: int) -> Truth:
    """:class:`Truth` of the plant's state at emulator time ``t`` with the front end's sequence number."""
    s = plant.state
    return Truth(t, seq, s.theta, s.dtheta, s.ddtheta, s.tau_int, s.tau_a, s.tau_motor, s.tau_friction,
                 int(patient.mode), s.stuck)  # fmt: skip


def truth_sample(plant: Plant) -> tuple[float, float, float, float]:
    """``(theta, dtheta, tau_int, tau_a)`` of the truth without building it (the daemon's in-process
    :class:`~anklebot_hil.loop.ports.SimLink`, every cycle)."""
    s = plant.state
    return s.theta, s.dtheta, s.tau_int, s.tau_a


def robot_stats(
    ticks: int, faults: FaultPlan, params: PlantParams, sensors: Sensors, **device: object
) -> dict[str, object]:
    """A front end's statistics: ``ticks``, then its own ``device`` entries (state, counters...), then the
    fault specs and the true parameter factors and torque gain it emulates."""
    return {
        "ticks": ticks,
        **device,
        "faults": faults.specs(),
        "true_parameter_factors": dict(params.factors),
        "torque_gain": sensors.torque_gain,
    }


def clip(x: float, lim: float) -> float:
    """``x`` clipped to ``[-lim, lim]``."""
    return lim if x > lim else (-lim if x < -lim else x)


def clip_int(x: int, lim: int) -> int:
    """``x`` clipped to a signed integer's range ``[-lim - 1, lim]``."""
    return lim if x > lim else (-lim - 1 if x < -lim - 1 else x)
