"""``[emulator.patient]``: which form of patient the emulator simulates, and its parameters.

One pydantic model per form, told apart by ``form`` (a discriminated union). Each parameter carries its
physical range (:class:`~anklebot_hil.device.bounds.Within`): a value outside it, or an unknown form,
fails at load with one line naming the file, the field, the value and the range. The equations, the
sources and the runtime models are in :mod:`firmware_sim.patients` (one module per form); this module is
the schema only, so that the daemon's profile loader does not import the emulator.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from anklebot_hil.device.bounds import Within, fmt, out_of_range


class _Form(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


class Tracking(_Form):
    """Today's patient (``firmware_sim.patient``): no parameters beyond ``[emulator]``'s."""

    form: Literal["tracking"] = "tracking"


class Spastic(_Form):
    """Velocity-dependent stretch reflex of the plantarflexors with catch-and-release."""

    form: Literal["spastic"] = "spastic"
    velocity_threshold_rad_s: Annotated[
        float, Within(0.05, 3.0, "rad/s", "stretch-reflex velocity thresholds after stroke, 3-170 deg/s")
    ] = 0.2
    reflex_gain_nms_rad: Annotated[
        float, Within(0.0, 20.0, "N m s/rad", "reflexive ankle viscosity after stroke stays below ~10")
    ] = 6.0
    reflex_delay_ms: Annotated[
        float, Within(20.0, 100.0, "ms", "short-latency triceps surae stretch reflex, 30-60 ms")
    ] = 40.0
    catch_onset_ms: Annotated[
        float, Within(1.0, 100.0, "ms", "twitch rise time of the reflex contraction")
    ] = 15.0
    release_ms: Annotated[
        float, Within(20.0, 2000.0, "ms", "release of the catch once the stretch slows (clasp-knife)")
    ] = 250.0


class Clonus(_Form):
    """Stretch-triggered, decaying 5-8 Hz oscillatory plantarflexor contraction."""

    form: Literal["clonus"] = "clonus"
    frequency_hz: Annotated[float, Within(5.0, 8.0, "Hz", "ankle clonus beats at 5-8 Hz")] = 6.0
    amplitude_nm: Annotated[float, Within(0.0, 10.0, "N m", "peak clonic torque, below the 12 N m clip")] = (
        2.0
    )
    decay_s: Annotated[float, Within(0.1, 10.0, "s", "clonus fades within a few beats to seconds")] = 1.0
    trigger_velocity_rad_s: Annotated[
        float, Within(0.05, 3.0, "rad/s", "a brisk dorsiflexion stretch sets clonus off")
    ] = 0.25
    reflex_delay_ms: Annotated[
        float, Within(20.0, 100.0, "ms", "short-latency triceps surae stretch reflex, 30-60 ms")
    ] = 40.0


class Tremor(_Form):
    """4-6 Hz rest tremor whose amplitude and frequency drift (seeded)."""

    form: Literal["tremor"] = "tremor"
    frequency_hz: Annotated[float, Within(4.0, 6.0, "Hz", "parkinsonian rest tremor, 4-6 Hz")] = 5.0
    frequency_drift_hz: Annotated[
        float, Within(0.0, 0.5, "Hz", "std of the drift; the peak stays within 4-6 Hz")
    ] = 0.2
    amplitude_nm: Annotated[float, Within(0.0, 5.0, "N m", "tremor torque at the ankle, ~0.1-3 N m")] = 1.0
    amplitude_drift: Annotated[float, Within(0.0, 0.8, "", "relative std of the amplitude drift")] = 0.3
    drift_cutoff_hz: Annotated[
        float, Within(0.01, 1.0, "Hz", "amplitude and frequency wander over seconds, below the tremor")
    ] = 0.1


class Bursts(_Form):
    """Voluntary pushes at random onsets, of random duration and amplitude, ignoring the reference."""

    form: Literal["bursts"] = "bursts"
    mean_interval_s: Annotated[float, Within(0.5, 60.0, "s", "mean time between pushes (Poisson)")] = 3.0
    min_duration_s: Annotated[float, Within(0.1, 5.0, "s", "a voluntary push lasts 0.1 s to seconds")] = 0.3
    max_duration_s: Annotated[float, Within(0.1, 10.0, "s", "a voluntary push lasts 0.1 s to seconds")] = 1.5
    max_amplitude_nm: Annotated[
        float, Within(0.0, 15.0, "N m", "a push, well below a patient's maximal voluntary ~20-100 N m")
    ] = 4.0

    @model_validator(mode="after")
    def _durations_ordered(self) -> Bursts:
        if self.max_duration_s < self.min_duration_s:
            raise out_of_range(
                self.max_duration_s,
                f"[{fmt(self.min_duration_s)}, 10] s",
                "at least min_duration_s",
                field="max_duration_s",
            )
        return self


class Fatigue(_Form):
    """The tracking patient whose voluntary effort decays exponentially over the session."""

    form: Literal["fatigue"] = "fatigue"
    time_constant_s: Annotated[
        float, Within(5.0, 3600.0, "s", "endurance time of submaximal repeated contractions")
    ] = 60.0
    residual_effort: Annotated[
        float, Within(0.0, 1.0, "", "fraction of the effort left when fully tired")
    ] = 0.3


PatientForm = Annotated[Tracking | Spastic | Clonus | Tremor | Bursts | Fatigue, Field(discriminator="form")]

#: ``--patient-form``'s help (demo, study, identify, ``python -m firmware_sim``)
CLI_HELP = (
    "the emulated patient's form, with its default parameters, instead of the profile's "
    "[emulator.patient]: tracking, spastic, clonus, tremor, bursts, fatigue (docs/emulator.md)"
)

#: form name -> its model (``--patient-form NAME`` builds the form with its default parameters)
FORMS: dict[str, type[_Form]] = {
    m.model_fields["form"].default: m for m in (Tracking, Spastic, Clonus, Tremor, Bursts, Fatigue)
}
