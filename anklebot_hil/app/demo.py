"""``anklebot-hil demo``: emulator + daemon, progress, and a human-readable summary."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import orjson
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from anklebot_hil.app.session import run_emulated
from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ
from anklebot_hil.device.profile import Profile
from anklebot_hil.io.atomic import os_error_text, write_atomic
from anklebot_hil.io.outputs import Outputs
from anklebot_hil.process.signals import StopFlag, install_stop_handlers


def run_demo(
    profile: Profile,
    *,
    experiment: int = 1,
    user: int = 1,
    duration_s: float | None = None,
    realtime: bool = False,
    seed: int = 0,
    output: Path = Path("runs"),
    rate_hz: float = DEFAULT_RATE_HZ,
    faults: list[str] | None = None,
    log: bool = True,
    zenoh: bool = False,
    zenoh_config: Path | None = None,
    quiet: bool = False,
    profile_path: Path | None = None,
    device_id: str = "anklebot01",
    rt_priority: int | None = None,
    emulator: str = "process",
    emulator_profile: Profile | None = None,
    emulator_profile_path: Path | None = None,
    plant_seed: int | None = None,
) -> dict:
    """Run one emulated session and print/write its summary. ``emulator_profile`` (default: ``profile``)
    and ``plant_seed`` (default: ``seed``) choose the emulated robot, as ``study`` does."""
    console = Console(stderr=True, quiet=quiet)
    # SIGTERM/SIGINT (to this PID or the whole group) only set the flag; the loop then ramps the
    # torque to zero, the MCAP file is finished, and the summary says "interrupted".
    stop = StopFlag()
    restore_handlers = install_stop_handlers(stop)
    output.mkdir(parents=True, exist_ok=True)
    metadata = None
    if log:
        from anklebot_hil.io.mcap_log import build_session_metadata

        metadata = build_session_metadata(
            profile,
            user=user,
            experiment=experiment,
            device_id=device_id,
            config={
                "command": "demo",
                "clock": "realtime" if realtime else "lockstep",
                "rate_hz": rate_hz,
                "duration_s": duration_s,
                "seed": seed,
                "faults": faults or [],
                "emulator": emulator if realtime else "lockstep",
                "profile_path": str(profile_path) if profile_path else None,
                "emulator_profile_path": str(emulator_profile_path or profile_path or ""),
                "plant_seed": plant_seed,
            },
        )
    outputs = Outputs(
        device_id=device_id,
        log_dir=output if log else None,
        metadata=metadata,
        zenoh=zenoh,
        zenoh_config=zenoh_config,
    )
    closed: dict = {}
    with Progress(
        TextColumn("[bold]simulating" if not realtime else "[bold]realtime"),
        BarColumn(),
        TextColumn("{task.completed:.1f}/{task.total:.0f} s"),
        TimeElapsedColumn(),
        console=console,
        transient=True,
        disable=quiet,
    ) as bar:
        task = bar.add_task("run", total=1.0)

        def progress(t: float, total: float) -> None:
            bar.update(task, completed=t, total=total)

        try:
            result = run_emulated(
                profile,
                experiment=experiment,
                user=user,
                duration_s=duration_s,
                rate_hz=rate_hz,
                realtime=realtime,
                seed=seed,
                faults=faults,
                progress=progress,
                outputs=outputs,
                rt_priority=rt_priority,
                stop=stop.is_set,
                emulator=emulator,
                emulator_profile=emulator_profile,
                plant_seed=plant_seed,
                keep_records=False,  # the summary is streamed: memory flat in long sessions (#16)
            )
        finally:
            closed = outputs.close()  # bounded (io_process.CLOSE_TIMEOUT_S)
            restore_handlers()
    interrupted = stop.name
    if "error" in closed:
        console.print(f"[red]{closed['error']}")
    summary: dict[str, Any]
    if interrupted is not None:
        summary = {
            "interrupted": interrupted,
            "cycles": result.extras["daemon"].cycle_no,
            "motor_disabled": result.extras["daemon"].shutdown_done,
            "outputs": {k: v for k, v in closed.items() if k in ("mcap",)},
        }
        for k in ("mcap_stats", "zenoh", "error"):
            if k in closed:
                summary[k] = closed[k]
        write_summary(output, summary, console, closed.get("mcap"))
        console.print(f"stopped by {interrupted}; outputs closed: {summary['outputs']}")
        return summary
    summary = result.summary
    summary["outputs"] = {k: v for k, v in closed.items() if k in ("mcap",)}
    if "error" in closed:
        summary["error"] = closed["error"]
    if "zenoh" in closed:
        summary["zenoh"] = closed["zenoh"]
    written = write_summary(output, summary, console, closed.get("mcap"))
    if written is not None:
        summary["outputs"]["summary"] = written
    from anklebot_hil.evaluation.catalogue import (
        register_session,  # the session catalogue (evaluation/catalogue.py)
    )

    if (why := register_session(closed.get("mcap"))) is not None:
        console.print(f"[yellow]{why}")
    if not quiet:
        print_summary(summary, console)
    return summary


def write_summary(output: Path, summary: dict, console: Console, mcap: str | None = None) -> str | None:
    """``<mcap stem>.summary.json`` beside the session's log and ``output/summary.json`` (a copy of the
    latest session's, for compatibility), written atomically (:func:`~anklebot_hil.io.atomic.write_atomic`).

    A write that fails (disk full, I/O error) is ``LOG_WRITE_FAILED``, as for the MCAP log: one line on
    the console and in the summary's ``error`` (the demo exits 5, docs/shutdown-and-errors.md), the
    previous file left as it was, and the summary still returned (``--json`` prints it). Returns the
    per-session path (``summary.json`` without a log), or None.
    """
    paths = [Path(mcap).with_suffix(".summary.json")] if mcap else []
    paths.append(output / "summary.json")
    path = paths[0]
    try:
        data = orjson.dumps(summary, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY)
        for path in paths:
            write_atomic(path, data)
    except OSError as exc:
        why = os_error_text(exc)
        msg = f"LOG_WRITE_FAILED: summary {path} not written ({why}); any previous one is unchanged"
        console.print(f"[red]{msg}")
        summary["error"] = f"{summary['error']}; {msg}" if "error" in summary else msg
        summary["summary_write_failed"] = why
        return None
    return str(paths[0])


def print_summary(s: dict, console: Console) -> None:
    console.print(
        f"[bold]Experiment {s['experiment']}[/] ({s['experiment_name']}), user {s['user']}, "
        f"{s['clock']} at {s['rate_hz']:.0f} Hz: {s['cycles']} cycles, {s['simulated_s']:.1f} s in "
        f"{s['wall_s']:.1f} s wall ({s['speed_vs_realtime']:.1f}x real time)"
    )
    ff = s["feedforward"]
    onoff = {True: "on", False: "off"}
    console.print(f"feed-forward: friction {onoff[ff['friction']]}, gravity {onoff[ff['gravity']]}")
    void = s.get("metrics", {}).get("void_because", [])
    if void:  # the figures do not stand for the controller and observers: said, not tabulated
        console.print(
            "[bold red]metrics VOID[/]: " + "; ".join(void) + ". Tracking, NRMSE and lag of this session "
            "are not valid (summary.json keeps them, with metrics.valid = false)."
        )
    else:
        _metric_tables(s, console)
    _timing_lines(s, console)


def _metric_tables(s: dict, console: Console) -> None:
    t = Table(title=f"Tracking (first {s['transient_dropped_s']:.0f} s of each segment dropped)")
    for c in ("mode", "RMS error (rad)", "RMS of θ_ref (rad)", "relative", "corr(θ_ref, θ)"):
        t.add_column(c, justify="right")
    for mode, v in s["tracking_rms_rad"].items():
        t.add_row(
            mode,
            f"{v['rms_error_rad']:.4f}",
            f"{v['ref_rms_rad']:.4f}",
            f"{v['relative_error']:.2f}",
            f"{v['correlation']:.3f}",
        )
    console.print(t)
    if s.get("estimators"):
        e = Table(title="Estimators: NRMSE (Eq. 16) and lag vs reference")
        for c in ("mode", "model", "estimator", "NRMSE", "lag (s)"):
            e.add_column(c, justify="right")
        for r in s["estimators"]:
            e.add_row(r["mode"], r["model"], r["estimator"], f"{r['nrmse']:.3f}", f"{r['lag_s']:+.3f}")
        console.print(e)


def _timing_lines(s: dict, console: Console) -> None:
    tm = s["timing"]
    lt, cp = tm["lateness"], tm["compute"]
    console.print(
        f"lateness p50 {lt['p50_us']:.0f} µs, p99 {lt['p99_us']:.0f} µs, p99.9 {lt['p99_9_us']:.0f} µs, "
        f"max {lt['max_us']:.0f} µs; compute p50 {cp['p50_us']:.0f} µs, p99 {cp['p99_us']:.0f} µs, "
        f"max {cp['max_us']:.0f} µs (cycle {cp['max_at']}); "
        f"overruns {tm['overruns']} (longest streak {tm['max_overrun_streak']}), "
        f"stalls >10 periods {tm['stalls_over_10_periods']}, skipped deadlines {tm['skipped_deadlines']}"
    )
    bl = s["bus_load"]
    fr = s["frames"]
    console.print(
        f"bus load {100 * bl['fraction']:.1f} % of {bl['bitrate'] / 1e6:g} Mbit/s; frames sent {fr['sent']}, "
        f"received {fr['received']}, dropped {fr['dropped']}, malformed {fr['malformed']}, "
        f"sequence gaps {sum(fr['seq_gaps'].values())}"
    )
    sf = s["safety"]
    console.print(f"safety flags seen: {', '.join(sf['flags_seen']) or 'none'}")
    for k, v in s.get("outputs", {}).items():
        console.print(f"{k}: {v}")
