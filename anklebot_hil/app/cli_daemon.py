"""``anklebot-hil demo``, ``run`` and ``doctor``: the daemon with the emulator, as a service; the host check.

Registered on the root app in ``cli.py``."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import orjson
import typer

from anklebot_hil.app import cli_values as cv
from anklebot_hil.app.cli_common import (
    EmulatorProfileOpt,
    PatientFormOpt,
    ProfileOpt,
    load_cli_profile,
    say_profile,
)
from anklebot_hil.app.cli_values import fail as _fail
from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ
from anklebot_hil.device.profile import DEFAULT_PROFILE, ProfileError, load_profile


def demo(
    experiment: Annotated[
        int,
        typer.Option(
            "--experiment",
            "-e",
            parser=cv.integer("--experiment", 1, 3),
            help="1 sine, 2/3 gait",
            metavar="N",
        ),
    ] = 1,
    user: Annotated[
        int,
        typer.Option("--user", "-u", parser=cv.integer("--user", 1), help="synthetic user 1-6", metavar="N"),
    ] = 1,
    duration: Annotated[
        float | None,
        typer.Option(parser=cv.seconds("--duration"), help="seconds (default: the protocol's)", metavar="S"),
    ] = None,
    realtime: Annotated[
        bool, typer.Option("--realtime", help="wall-clock 2 kHz instead of lockstep")
    ] = False,
    seed: Annotated[int, typer.Option(parser=cv.seed(), help="emulator seed", metavar="N")] = 0,
    output: Annotated[Path, typer.Option("--output", "-o", help="output directory", metavar="DIR")] = Path(
        "runs"
    ),
    rate: Annotated[
        float, typer.Option(parser=cv.rate_hz(), help="loop rate (Hz)", metavar="HZ")
    ] = DEFAULT_RATE_HZ,
    profile: ProfileOpt = DEFAULT_PROFILE,
    fault: Annotated[
        list[str] | None,
        typer.Option(parser=cv.fault_spec, help="emulator fault, e.g. drop:encoder@2.0+0.5", metavar="SPEC"),
    ] = None,
    log: Annotated[bool, typer.Option("--log/--no-log", help="write an MCAP session log")] = True,
    zenoh: Annotated[bool, typer.Option("--zenoh/--no-zenoh", help="publish on Zenoh (loopback)")] = False,
    zenoh_config: Annotated[Path | None, typer.Option(help="Zenoh JSON5 config", metavar="FILE")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print the summary as JSON")] = False,
    rt_priority: Annotated[
        int | None,
        typer.Option(
            parser=cv.fifo_priority("--rt-priority"),
            help="--realtime: SCHED_FIFO priority for the loop (needs root/CAP_SYS_NICE)",
            metavar="N",
        ),
    ] = None,
    emulator: Annotated[
        str | None,
        typer.Option(
            help="--realtime: where the emulator runs: 'process' (default; its own process and GIL, "
            "frames over shared memory) or 'thread' (beside the loop, sharing its GIL; for comparison)",
            metavar="KIND",
        ),
    ] = None,
    emulator_profile: EmulatorProfileOpt = None,
    plant_seed: Annotated[
        int | None,
        typer.Option(
            help="emulated robot and user drawn from this seed: the ones 'identify --seed S' measured "
            "(default: --seed); lockstep or --emulator thread",
            metavar="N",
        ),
    ] = None,
    patient_form: PatientFormOpt = None,
) -> None:
    """Emulator + daemon together: Experiment 1, user 1, lockstep, 60 s by default.

    With --realtime the loop runs on the wall clock and the emulator in its own process
    (docs/hot-path.md, "The pieces"); lockstep keeps both in one process.
    """
    from anklebot_hil.app.demo import run_demo
    from anklebot_hil.app.preflight import preflight_demo

    if emulator is not None and emulator not in ("process", "thread"):
        _fail(f"--emulator {emulator!r}: expected 'process' or 'thread'")
    if emulator is not None and not realtime:
        _fail("--emulator applies to --realtime only (lockstep runs the emulator in-process)")
    if plant_seed is not None and realtime and emulator != "thread":
        _fail("--plant-seed needs an in-process emulator: lockstep or --realtime --emulator thread")
    prof = load_cli_profile(profile, patient_form)
    cv.check_rate(prof, rate)  # before the I/O process and the emulator start
    emu_prof = load_cli_profile(emulator_profile, patient_form) if emulator_profile else None
    try:
        preflight_demo(prof, profile, user, output, zenoh, zenoh_config)
    except ProfileError as exc:
        _fail(str(exc))
    say_profile(prof, profile)
    if emu_prof is not None:
        say_profile(emu_prof, emulator_profile or "", "emulated plant from")
    from anklebot_hil.device.canopen_hardware import CanopenConfigError

    try:
        summary = run_demo(
            prof,
            experiment=experiment,
            user=user,
            duration_s=duration,
            realtime=realtime,
            seed=seed,
            output=output,
            rate_hz=rate,
            faults=fault or [],
            log=log,
            zenoh=zenoh,
            zenoh_config=zenoh_config,
            quiet=as_json,
            profile_path=profile,
            rt_priority=rt_priority,
            emulator=emulator or "process",
            emulator_profile=emu_prof,
            emulator_profile_path=emulator_profile,
            plant_seed=plant_seed,
        )
    except CanopenConfigError as exc:  # the CANopen start-up: one line saying what to fix
        _fail(str(exc))
    if as_json:
        sys.stdout.write(
            orjson.dumps(summary, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY).decode()
        )
        sys.stdout.write("\n")
    if "error" in summary:  # the I/O process did not finish the log in time (docs/shutdown-and-errors.md)
        from anklebot_hil.app.service import EXIT_IO

        raise typer.Exit(EXIT_IO)


def run(
    config: Annotated[Path, typer.Option("--config", "-c", help="daemon config (TOML)", metavar="FILE")],
    duration: Annotated[
        float | None,
        typer.Option(parser=cv.seconds("--duration"), help="stop after this many seconds", metavar="S"),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print a JSON summary at exit")] = False,
) -> None:
    """The service entry point: bus, profile, Zenoh and logs from the config file."""
    from anklebot_hil.app.config import load_config
    from anklebot_hil.app.preflight import preflight_config
    from anklebot_hil.app.service import run_service

    try:
        cfg = load_config(config)
        prof = load_profile(cfg.profile)
        preflight_config(cfg, prof, config)  # before any process is spawned
    except ProfileError as exc:
        _fail(str(exc))  # "FILE: field: reason", exit 2
    say_profile(prof, cfg.profile)
    code = run_service(cfg, prof, duration_s=duration, as_json=as_json)
    raise typer.Exit(code)


def doctor(
    config: Annotated[
        Path | None, typer.Option("--config", "-c", help="daemon config (TOML)", metavar="FILE")
    ] = None,
    profile: Annotated[
        Path | None,
        typer.Option(
            "--profile",
            help="device profile to check (default: the config's); CANopen: scaling and PDO mapping",
            metavar="FILE",
        ),
    ] = None,
) -> None:
    """Check this host for running the service and say what to fix (non-zero exit if it cannot run)."""
    from anklebot_hil.app.doctor import run_doctor

    code, lines = run_doctor(config, profile=profile)
    for line in lines:
        typer.echo(line)
    raise typer.Exit(code)
