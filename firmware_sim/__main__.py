"""``python -m firmware_sim``: run the emulated firmware node in real time on any python-can bus.

Example::

    python -m firmware_sim --interface socketcan --channel vcan0 --sim-interface socketcan \\
        --sim-channel vcan1 --user 1 --rate 2000 --seed 7 --fault drop:encoder@2.0+0.5 --fault estop@10+0.2

Runs until SIGINT/SIGTERM (or ``--duration`` seconds), then prints the counters as JSON on stderr.

``--protocol canopen`` runs the CANopen devices instead (:mod:`firmware_sim.canopen_devices`: a CiA 402
drive and a CiA 404 force sensor, node ids and EDS from a CANopen profile, by default
``anklebot_canopen.toml``); they tick once per SYNC the master sends and free-run after ``--sync-wait-ms``
without one::

    python -m firmware_sim --protocol canopen --interface socketcan --channel vcan0 --fault hbstop:force@5+1
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Annotated

import can
import typer

from anklebot_hil.app import cli_values as cv
from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.device.canopen_profile import DEFAULT_CANOPEN_PROFILE, load_canopen_profile
from anklebot_hil.device.frame_sync import FrameSync
from anklebot_hil.device.patient_forms import CLI_HELP
from anklebot_hil.device.profile import DEFAULT_PROFILE, ProfileError, load_profile, with_patient_form
from anklebot_hil.process.signals import StopFlag, install_stop_handlers
from firmware_sim.canopen_devices import CanopenEmulator
from firmware_sim.faults import PROTOCOLS, FaultPlan, FaultSpecError, check_protocol
from firmware_sim.firmware import Firmware

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


def _fail(msg: str, code: int = 2) -> None:
    typer.secho(msg, err=True, fg=typer.colors.RED)
    raise typer.Exit(code)


@app.command()
def main(
    interface: Annotated[str, typer.Option(help="python-can interface of the control bus")] = "socketcan",
    channel: Annotated[str, typer.Option(help="control bus channel")] = "vcan0",
    sim_interface: Annotated[str | None, typer.Option(help="sim-channel interface (default: none)")] = None,
    sim_channel: Annotated[
        str | None, typer.Option(help="sim-channel channel (SIM_TRUTH/SIM_DISPLAY)")
    ] = None,
    protocol: Annotated[
        str, typer.Option(help="device protocol: dbc (our firmware frames) or canopen (CiA 402 + 404 nodes)")
    ] = "dbc",
    profile: Annotated[
        Path | None,
        typer.Option(help="device profile (TOML; default anklebot.toml, canopen: anklebot_canopen.toml)"),
    ] = None,
    user: Annotated[int, typer.Option(min=1, help="user id in the profile")] = 1,
    rate: Annotated[
        float | None,
        typer.Option(min=1.0, help=f"tick rate (Hz; default {DEFAULT_RATE_HZ:g}, canopen: the profile's)"),
    ] = None,
    seed: Annotated[
        int, typer.Option(parser=cv.seed(), help="seed of parameters, patient, sensors and faults")
    ] = 0,
    fault: Annotated[list[str] | None, typer.Option(help="fault spec, repeatable (see faults.py)")] = None,
    mode: Annotated[int, typer.Option(min=0, max=2, help="initial patient mode 0/1/2")] = 0,
    patient_form: Annotated[str | None, typer.Option(help=CLI_HELP)] = None,
    identification_error: Annotated[
        float | None, typer.Option(help="true/nominal parameter error (default: profile)")
    ] = None,
    spin_us: Annotated[float, typer.Option(min=0.0, help="busy-wait before each deadline (us)")] = 200.0,
    duration: Annotated[float | None, typer.Option(min=0.0, help="stop after this many seconds")] = None,
    paced: Annotated[
        bool,
        typer.Option(
            help="once commanded, each tick also waits for the next MOTOR_CMD: emulator time follows "
            "a slow daemon instead of tripping its watchdog (slow or emulated hosts, e.g. CI's vcan VM)"
        ),
    ] = False,
    pace_timeout_ms: Annotated[
        float, typer.Option(min=1.0, help="--paced: longest wait for a MOTOR_CMD before ticking anyway")
    ] = 1000.0,
    pace_idle_hz: Annotated[
        float,
        typer.Option(
            min=0.0,
            help="--paced: tick rate until the first MOTOR_CMD (0 = the full rate): a daemon slower than "
            "the full-rate stream still empties its queue before its first cycle",
        ),
    ] = 20.0,
    sync_wait_ms: Annotated[
        float, typer.Option(min=1.0, help="canopen: free-run after this long without a SYNC")
    ] = 100.0,
    idle_hz: Annotated[
        float, typer.Option(min=0.0, help="canopen: free-running tick rate without SYNC (0 = --rate)")
    ] = 0.0,
) -> None:
    """Emulated Anklebot firmware: answers MOTOR_CMD, streams sensors, simulates plant and patient."""
    if protocol not in PROTOCOLS:
        _fail(f"bad --protocol {protocol!r}: one of {', '.join(PROTOCOLS)}")
    try:
        if protocol == "canopen":
            profile = profile or DEFAULT_CANOPEN_PROFILE
            prof, co_settings = load_canopen_profile(profile)
        else:
            prof = load_profile(profile or DEFAULT_PROFILE)
        prof = with_patient_form(prof, patient_form)
    except ProfileError as exc:
        _fail(f"bad profile:\n{exc}")
    try:
        plan = FaultPlan.parse(fault or [], seed=seed)
        check_protocol(plan.faults, protocol)
    except FaultSpecError as exc:
        _fail(f"bad --fault: {exc}")
    if protocol == "canopen" and paced:
        _fail("--paced is for --protocol dbc: the canopen devices tick once per SYNC already")
    if (sim_interface is None) != (sim_channel is None):
        _fail("--sim-interface and --sim-channel go together")
    try:
        bus = can.Bus(interface=interface, channel=channel)
        sim_bus = can.Bus(interface=sim_interface, channel=sim_channel) if sim_interface else None
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        _fail(f"cannot open CAN bus: {exc}", 3)
    # SIGTERM/SIGINT (to this PID or its group) only set the flag (no lock, safe in a handler);
    # run_realtime polls it every tick, then the counters are printed and the process exits 0.
    stop = StopFlag()
    restore_handlers = install_stop_handlers(stop)
    timer = threading.Timer(duration, stop.set) if duration is not None else None
    sync: FrameSync | None = None
    try:
        if protocol == "canopen":
            try:
                emu = CanopenEmulator(
                    prof, co_settings, user, bus, sim_bus, seed=seed, rate_hz=rate, faults=plan,
                    profile_path=profile, mode=Mode(mode), identification_error=identification_error,
                )  # fmt: skip
            except (KeyError, ValueError) as exc:
                _fail(f"cannot start: {exc}")
            typer.echo(
                f"firmware_sim: {prof.name} user {user} as CANopen drive node {co_settings.drive.node_id} + "
                f"force sensor node {co_settings.force_sensor.node_id} at {emu.rate_hz:g} Hz per SYNC on "
                f"{interface}:{channel}" + (f", faults: {'; '.join(plan.specs())}" if plan else ""),
                err=True,
            )
            if timer is not None:
                timer.start()
            ticks = emu.run(stop, sync_wait_s=sync_wait_ms * 1e-3, idle_hz=idle_hz or None)
            out = emu.stats()
            out["timing"] = ticks
            typer.echo(json.dumps(out, default=str), err=True)
            return
        rate = DEFAULT_RATE_HZ if rate is None else rate
        try:
            fw = Firmware(
                prof, user, bus, sim_bus, seed=seed, rate_hz=rate, faults=plan, mode=Mode(mode),
                identification_error=identification_error,
            )  # fmt: skip
        except (KeyError, ValueError) as exc:
            _fail(f"cannot start: {exc}")
        typer.echo(
            f"firmware_sim: {prof.name} user {user} at {rate:g} Hz on {interface}:{channel}"
            + (f" (sim {sim_interface}:{sim_channel})" if sim_bus else "")
            + (f", faults: {'; '.join(plan.specs())}" if plan else ""),
            err=True,
        )
        if paced:  # a second socket that sees only MOTOR_CMD (device.frame_sync)
            sync = FrameSync(interface, channel, fw.proto.ids["MOTOR_CMD"])
        if timer is not None:
            timer.start()
        timing = fw.run_realtime(
            stop,
            spin_s=spin_us * 1e-6,
            wait_command=sync.wait if sync is not None else None,
            pace_timeout_s=pace_timeout_ms * 1e-3,
            pace_idle_s=1.0 / pace_idle_hz if pace_idle_hz > 0 else 0.0,
        )
        out = fw.stats()
        out["timing"] = timing
        typer.echo(json.dumps(out, default=str), err=True)
    finally:
        if timer is not None:
            timer.cancel()
        bus.shutdown()
        if sync is not None:
            sync.close()
        if sim_bus is not None:
            sim_bus.shutdown()
        restore_handlers()


if __name__ == "__main__":
    app()
