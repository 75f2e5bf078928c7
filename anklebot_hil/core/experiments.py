"""The paper's experiment protocols as data (Section 2.2.1, Table 1; design notes)."""

from __future__ import annotations

from dataclasses import dataclass

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.trajectory import GAIT, SINE, SineComponent, Trajectory


@dataclass(frozen=True, slots=True)
class Segment:
    """From ``start_s`` on: instructed patient mode and impedance-controller gains (Eq. 1)."""

    start_s: float
    mode: Mode
    kv_nm_per_rad: float
    bv_nms_per_rad: float


@dataclass(frozen=True, slots=True)
class Experiment:
    number: int
    name: str
    trajectory: tuple[SineComponent, ...]
    duration_s: float
    segments: tuple[Segment, ...]

    @property
    def trajectory_name(self) -> str:
        return "sine" if len(self.trajectory) == 1 else "gait"

    def make_trajectory(self, ramp_s: float = 2.0) -> Trajectory:
        return Trajectory(self.trajectory, ramp_s=ramp_s)

    def segment_at(self, t: float) -> Segment:
        current = self.segments[0]
        for seg in self.segments:
            if t >= seg.start_s:
                current = seg
        return current

    def with_duration(self, duration_s: float) -> Experiment:
        """The same protocol over another duration; segment boundaries scale with it."""
        if duration_s <= 0:
            raise ValueError("duration_s must be > 0")
        k = duration_s / self.duration_s
        segs = tuple(Segment(s.start_s * k, s.mode, s.kv_nm_per_rad, s.bv_nms_per_rad) for s in self.segments)
        return Experiment(self.number, self.name, self.trajectory, duration_s, segs)


#: Cooperative mode uses reduced gains: half of (30, 5) (design notes).
EXPERIMENTS: dict[int, Experiment] = {
    1: Experiment(
        1,
        "sine: passive -> resistive -> cooperative",
        SINE,
        60.0,
        (
            Segment(0.0, Mode.PASSIVE, 30.0, 5.0),
            Segment(20.0, Mode.RESISTIVE, 30.0, 5.0),
            Segment(40.0, Mode.COOPERATIVE, 15.0, 2.5),
        ),
    ),
    2: Experiment(2, "gait: passive", GAIT, 30.0, (Segment(0.0, Mode.PASSIVE, 60.0, 5.0),)),
    3: Experiment(3, "gait: resistive", GAIT, 30.0, (Segment(0.0, Mode.RESISTIVE, 30.0, 5.0),)),
}


def get_experiment(number: int, duration_s: float | None = None) -> Experiment:
    if number not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {number} (have {sorted(EXPERIMENTS)})")
    exp = EXPERIMENTS[number]
    return exp if duration_s is None else exp.with_duration(duration_s)
