"""Closing the loop (Section 2.3 -> 3): the study run with the default profile and with the identified one.

All studies run the same seeds against the same emulated robot and users: the emulator's true plant is
drawn from the input profile with ``plant_seed`` = the identification's seed (the robot ``identify``
measured), only the daemon's profile differs. The comparison is the interaction model's median NRMSE
(Eq. 16) per estimator and condition. A third study gives the daemon the emulator's own true
parameters (report only: the emulator's truth never reaches the identification): how much of the
observers' error any identification could remove at all.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.profile import Profile, load_profile

CONDITION = ["trajectory", "mode"]


@dataclass(frozen=True)
class Comparison:
    """Median interaction-model NRMSE per (trajectory, mode, estimator) for both profiles."""

    table: pd.DataFrame  # columns trajectory, mode, estimator, default, identified, ratio[, truth]
    default_dir: Path
    identified_dir: Path

    @property
    def never_worse(self) -> bool:
        return bool((self.table["identified"] <= self.table["default"]).all())

    @property
    def mean_ratio(self) -> float:
        return float(self.table["ratio"].mean())


def medians(observations: pd.DataFrame) -> pd.Series:
    """Median NRMSE of the interaction model per condition and estimator."""
    obs = observations[observations["model"] == "interaction"]
    return obs.groupby([*CONDITION, "estimator"])["nrmse"].median()


def compare_tables(
    default_obs: pd.DataFrame, identified_obs: pd.DataFrame, truth_obs: pd.DataFrame | None = None
) -> pd.DataFrame:
    cols = {"default": medians(default_obs), "identified": medians(identified_obs)}
    if truth_obs is not None:
        cols["truth"] = medians(truth_obs)
    both = pd.concat(cols, axis=1).dropna().reset_index()
    both["ratio"] = both["identified"] / both["default"]
    if truth_obs is not None:
        both["truth_ratio"] = both["truth"] / both["default"]
    return both


def true_profile(base: Profile, plant_seed: int) -> Profile:
    """The input profile with the emulator's true robot, friction and user impedances for
    ``plant_seed`` (what a perfect identification would write; gravity stays the profile's average)."""
    from firmware_sim.plant import true_parameters
    from firmware_sim.robot import plant_rng

    d = base.model_dump(exclude={"source"})
    for u in base.users:
        p = true_parameters(base, u, plant_rng(plant_seed))
        du = d["users"][u]
        du["foot_inertia_kgm2"] = p.foot_inertia
        for m in Mode:
            b, k = p.impedance[m]
            du[m.name.lower()] = {"damping_nms_per_rad": b, "stiffness_nm_per_rad": k}
    # robot and friction: the same for every user (one draw from the same stream), so the last user's p
    d["robot"].update(inertia_kgm2=p.robot_inertia, damping_nms_per_rad=p.robot_damping)
    d["friction"].update(
        static_nm=p.static_friction, coulomb_nm=p.coulomb_friction, viscous_nms_per_rad=p.viscous_friction
    )
    d["name"] = f"{base.name}-emulator-truth-{plant_seed}"
    return Profile.model_validate(d)


def run_comparison(
    input_profile: Path,
    identified_profile: Path,
    out_dir: Path,
    *,
    plant_seed: int,
    seed: int = 0,
    users: Iterable[int] = range(1, 7),
    duration_s: float | None = None,
    workers: int | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    scheduler: str | None = None,
) -> Comparison:
    """Three studies (no logs) into ``out_dir/study-{default,identified,truth}``."""
    from anklebot_hil.app.study import run_study
    from anklebot_hil.identification.profile_writer import to_toml

    truth_path = out_dir / "emulator-truth.toml"
    truth_path.write_text(to_toml(true_profile(load_profile(input_profile), plant_seed)))
    dirs = {name: out_dir / f"study-{name}" for name in ("default", "identified", "truth")}
    profiles = {"default": input_profile, "identified": identified_profile, "truth": truth_path}
    obs = {}
    for name, d in dirs.items():

        def step(i: int, n: int, _key: str, name: str = name) -> None:
            if progress is not None:
                progress(name, i, n)

        run_study(
            profiles[name],
            d,
            users=list(users),
            seed=seed,
            duration_s=duration_s,
            workers=workers,
            write_logs=False,
            progress=step,
            emulator_profile_path=input_profile,
            plant_seed=plant_seed,
            scheduler=scheduler,
        )
        obs[name] = pd.read_csv(d / "observations.csv")
    table = compare_tables(obs["default"], obs["identified"], obs["truth"])
    return Comparison(table, dirs["default"], dirs["identified"])


def comparison_section(c: Comparison, plant_seed: int, seed: int) -> list[str]:
    """The identification report's section (markdown lines)."""
    truth = "truth" in c.table
    out = [
        "## The study with the identified profile",
        "",
        f"`study --seed {seed} --plant-seed {plant_seed}` against the same emulated robot and users "
        f"(true plant drawn from the input profile with the identification's seed {plant_seed}), with "
        "the input (default, mismatched) profile in the daemon, with `identified.toml`"
        + (
            ", and with the emulator's true parameters (`emulator-truth.toml`, report only: what a "
            "perfect identification would give)"
            if truth
            else ""
        )
        + ". Interaction model, median NRMSE (Eq. 16) over the users; ratio = identified / default.",
        "",
        "| trajectory | mode | estimator | default | identified | ratio |"
        + (" truth | truth / default |" if truth else ""),
        "|---|---|---|---|---|---|" + ("---|---|" if truth else ""),
    ]
    for r in c.table.itertuples(index=False):
        mark = "" if r.identified <= r.default else " (worse)"
        row = (
            f"| {r.trajectory} | {r.mode} | {r.estimator} | {r.default:.3f} | {r.identified:.3f} "
            f"| {r.ratio:.2f}{mark} |"
        )
        if truth:
            row += f" {r.truth:.3f} | {r.truth_ratio:.2f} |"
        out.append(row)
    worse = int((c.table["identified"] > c.table["default"]).sum())
    out += [
        "",
        f"Mean ratio {c.mean_ratio:.2f}; identified worse than default in {worse} of {len(c.table)} "
        f"cells. Reports: `{c.default_dir.name}/report.md`, `{c.identified_dir.name}/report.md`.",
    ]
    if truth:
        t_worse = int((c.table["truth"] > c.table["default"]).sum())
        out.append(
            f"With the true parameters: mean ratio {c.table['truth_ratio'].mean():.2f}, worse than default "
            f"in {t_worse} of {len(c.table)} cells (`study-truth/report.md`)."
        )
    out.append("")
    return out
