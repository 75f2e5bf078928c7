"""``anklebot-hil run --config FILE``: the service entry point (systemd unit, or by hand).

Bus, profile, Zenoh and logs come from the config. Start-up order: bus-load check (refuse above
the profile's limit), buses, logger process, firmware handshake (every sensor frame type seen; CANopen:
its start-up, where a refused or mismatched node is one ``refusing to start:`` line and exit 2), Zenoh,
then READY=1 to systemd, real-time scheduling for the loop thread, and the loop itself.
SIGTERM/SIGINT ramp the torque to zero, disable the motor, finish the MCAP file and exit 0
(before the loop runs: stop waiting, exit 0). The handler only sets a flag
(:mod:`anklebot_hil.process.signals`); if the I/O process does not report closing within
``io_process.CLOSE_TIMEOUT_S`` the daemon says so and exits :data:`EXIT_IO` (log recoverable).
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
import time

import can
import orjson

from anklebot_hil.app.config import BusConfig, DaemonConfig
from anklebot_hil.app.session import Collector
from anklebot_hil.device.busload import BusLoadError, check_profile_bus_load
from anklebot_hil.device.canopen_hardware import CanopenConfigError
from anklebot_hil.device.frame_sync import FrameSync
from anklebot_hil.device.profile import Profile
from anklebot_hil.device.protocol import Protocol, ProtocolError
from anklebot_hil.evaluation.streaming_summary import StreamingSummary
from anklebot_hil.evaluation.summary import bus_load_dict, session_summary
from anklebot_hil.io.outputs import Outputs
from anklebot_hil.loop.clock import FirmwareClock, LockstepClock, RealtimeClock
from anklebot_hil.loop.daemon import Daemon
from anklebot_hil.loop.driver import drive
from anklebot_hil.process.signals import StopFlag, install_stop_handlers

log = logging.getLogger("anklebot_hil")

#: Exit codes (systemd Restart=on-failure restarts on non-zero).
EXIT_OK, EXIT_CONFIG, EXIT_BUS, EXIT_HANDSHAKE = 0, 2, 3, 4
#: The I/O process did not finish in time at shutdown: the MCAP file needs recovery.
EXIT_IO = 5


def open_bus(cfg: BusConfig, profile: Profile) -> can.BusABC:
    kwargs: dict = {"interface": cfg.interface, "channel": cfg.channel}
    if cfg.interface != "virtual":
        kwargs["bitrate"] = cfg.bitrate or profile.can.bitrate
        if cfg.fd if cfg.fd is not None else profile.can.fd:
            kwargs["fd"] = True
            kwargs["data_bitrate"] = profile.can.data_bitrate
    if cfg.receive_own_messages:
        kwargs["receive_own_messages"] = True
    return can.Bus(**kwargs)


def run_service(
    cfg: DaemonConfig, profile: Profile, duration_s: float | None = None, as_json: bool = False
) -> int:
    from anklebot_hil.app.service_notify import LoopHealth, ServiceNotifier, configure_logging
    from anklebot_hil.loop.rt import setup_realtime, tune_can_socket

    configure_logging()
    stop = StopFlag()  # SIGTERM/SIGINT set it (no lock: safe in a handler); the loop polls it
    install_stop_handlers(stop)
    rate = cfg.loop.rate_hz
    try:
        load = check_profile_bus_load(profile.can, rate, bitrate=cfg.bus.bitrate, fd=cfg.bus.fd)
    except BusLoadError as exc:
        log.error("refusing to start: %s", exc)
        return EXIT_CONFIG
    log.info("bus load at %.0f Hz: %.1f %% (%s)", rate, 100 * load.fraction, load.describe())
    try:  # [bus].dbc names another DBC; default: the packaged anklebot.dbc
        protocol = Protocol(path=cfg.bus.dbc) if cfg.bus.dbc is not None else None
    except ProtocolError as exc:
        log.error("refusing to start: %s", exc)
        return EXIT_CONFIG

    try:
        bus = open_bus(cfg.bus, profile)
        sim_bus = open_bus(cfg.sim_bus, profile) if cfg.sim_bus.enabled else None
    except (can.CanError, OSError, ValueError) as exc:
        log.error("cannot open CAN bus %s/%s: %s", cfg.bus.interface, cfg.bus.channel, exc)
        return EXIT_BUS
    for b in (bus, sim_bus):
        if b is not None and cfg.bus.interface == "socketcan":
            tune_can_socket(b)
    sync = None
    if cfg.loop.clock == "firmware":  # a second socket that sees only the firmware's sync frame
        co = getattr(profile.can, "canopen", None)  # CANopen: the force sensor's TPDO, the last of a SYNC's
        sync_id = (
            0x180 + co.force_sensor.node_id
            if co is not None
            else (protocol or Protocol()).ids[cfg.loop.sync_frame]
        )
        try:
            sync = FrameSync(cfg.bus.interface, cfg.bus.channel, sync_id)
        except (can.CanError, OSError, ValueError) as exc:
            log.error("cannot open the sync socket on %s/%s: %s", cfg.bus.interface, cfg.bus.channel, exc)
            return EXIT_BUS

    metadata = None
    if cfg.log.enabled:
        from anklebot_hil.io.mcap_log import build_session_metadata

        metadata = build_session_metadata(
            profile,
            user=cfg.experiment.user,
            experiment=cfg.experiment.number,
            device_id=cfg.device_id,
            config=cfg.model_dump(mode="json"),
        )
    outputs = Outputs(
        device_id=cfg.device_id,
        log_dir=cfg.log.dir if cfg.log.enabled else None,
        metadata=metadata,
        zenoh=cfg.zenoh.enabled,
        zenoh_config=cfg.zenoh.config,
        batch_ms=cfg.zenoh.batch_ms,
    )
    realtime = cfg.loop.clock == "realtime"
    daemon = Daemon(
        profile,
        bus,
        rate_hz=rate,
        sim_bus=sim_bus,
        experiment=cfg.experiment.number,
        user=cfg.experiment.user,
        duration_s=cfg.experiment.duration_s,
        ramp_s=cfg.experiment.ramp_s,
        autostart=False,
        observer_params=cfg.observers.model_dump(),
        safety=cfg.safety.model_dump(),
        ring=outputs.ring,
        can_log=outputs.can,
        inbox=outputs.inbox,
        realtime=realtime,
        protocol=protocol,
    )
    daemon.bus_load = bus_load_dict(load)
    # the JSON summary is streamed (no records held: memory flat in long sessions, issue #16)
    collector = (
        Collector(daemon.ring, keep=False, summary=StreamingSummary(daemon.ts))
        if (as_json and duration_s is not None)
        else None
    )
    notifier = ServiceNotifier(LoopHealth(lambda: daemon.cycle_no, max_age_s=0.25))
    code = EXIT_OK
    try:
        notifier.extend_timeout(120)
        log.info("waiting for the firmware on %s/%s", cfg.bus.interface, cfg.bus.channel)
        try:
            ready = daemon.wait_for_firmware(timeout_s=120.0, stop=stop.is_set)
        except CanopenConfigError as exc:  # the CANopen start-up: one line saying what to fix
            log.error("refusing to start: %s", exc)
            return EXIT_CONFIG
        if not ready:
            if stop.is_set():
                log.info("stopped (%s) before the firmware handshake", stop.name)
                return EXIT_OK
            log.error("no sensor frames from the firmware within 120 s: is it powered and on the bus?")
            return EXIT_HANDSHAKE
        outputs.attach(daemon)
        if cfg.experiment.autostart:
            daemon.start_experiment(cfg.experiment.number, cfg.experiment.user, cfg.experiment.duration_s)
        notifier.ready(_status_line(daemon))
        notifier.start()
        if realtime and cfg.loop.realtime_scheduling:
            rep = setup_realtime(cfg.loop.sched_priority, cfg.loop.cpu, cfg.loop.lock_memory)
            log.info("real-time setup: %s", rep.summary())
        # Frames queued since the handshake (logger start, Zenoh, RT setup) are stale: drain them now,
        # not in cycle 0 (a long first cycle = overrun streak + clock jump latched); ages restart at 0.
        n_queued = daemon.counters.received
        daemon.wait_for_firmware(timeout_s=5.0)
        daemon.counters.mark_loop_start()  # losses in that backlog are counted apart
        log.info(
            "loop starting at %g Hz (%d queued frames drained, %d lost before the loop)",
            rate,
            daemon.counters.received - n_queued,
            daemon.counters.lost_before_loop,
        )
        clock: RealtimeClock | LockstepClock | FirmwareClock
        if realtime:
            clock = RealtimeClock(daemon.ts)
            clock.start()
            daemon.timing.anchor(clock.t0, threading.get_native_id())  # for kernel-trace correlation
        elif sync is not None:
            sync.flush()
            clock = FirmwareClock(daemon.ts, sync.wait, cfg.loop.sync_timeout_ms * 1e-3)
        else:
            clock = LockstepClock(daemon.ts)
        n_max = int(round(duration_s * rate)) if duration_s is not None else None
        wall0 = time.perf_counter()
        next_status = 0

        def after_cycle(_: int) -> bool:  # the service's hook of the one loop driver (loop.driver)
            nonlocal next_status
            k = daemon.cycle_no
            if stop.signum is not None or (n_max is not None and k >= n_max):
                if not daemon.ramp.active:
                    log.info("stopping (%s): ramping torque to zero", _why(stop.signum))
                    notifier.stopping("ramping torque to zero")
                    daemon.begin_shutdown()
                elif daemon.shutdown_done:
                    return True
            if k >= next_status:
                next_status = k + int(rate)
                notifier.status(_status_line(daemon))
            return False

        if collector is not None:
            collector.start()  # drains off the loop thread (the streamed summary's FFT work)
        drive(daemon, clock, after_cycle=after_cycle)
        if isinstance(clock, RealtimeClock):
            daemon.timing.skipped_deadlines = clock.skipped
        elif isinstance(clock, FirmwareClock):
            daemon.timing.sync_timeouts = clock.timeouts
        wall = time.perf_counter() - wall0
    finally:
        notifier.stop()
        figures = collector.figures() if collector is not None else None
        closed = outputs.close()  # bounded: io_process.CLOSE_TIMEOUT_S
        from anklebot_hil.evaluation.catalogue import (
            register_session,  # the session catalogue, beside the logs
        )

        if (why := register_session(closed.get("mcap"))) is not None:
            log.warning("%s", why)
        if "error" in closed:
            log.error("%s", closed["error"])
            code = EXIT_IO
        daemon.close()
        for b in (bus, sim_bus):
            if b is not None:
                b.shutdown()
        if sync is not None:
            sync.close()
    if as_json:
        if figures is not None:
            summary = session_summary(
                figures,
                daemon,
                wall_s=wall,
                realtime=realtime,
                bus_load=daemon.bus_load,
                collector_dropped=collector.dropped,  # type: ignore[union-attr]  # as_json: a collector
                channel=cfg.bus.channel,
            )
        else:
            summary = daemon.status()
        summary["outputs"] = {k: v for k, v in closed.items() if k in ("mcap", "error")}
        sys.stdout.write(
            orjson.dumps(summary, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY).decode() + "\n"
        )
    return code


def _why(signum: int | None) -> str:
    return signal.Signals(signum).name if signum else "duration reached"


def _status_line(d: Daemon) -> str:
    tm = d.timing.summary()
    exp = d.experiment
    sf = d.supervisor
    latched = ",".join(sf.flag_names(sf.latched)) or "none"
    return (
        f"exp {exp.number if exp else '-'} user {d.user} mode {d.mode.name.lower()} "
        f"{'running' if d.running else 'idle'}; loop p99 late {tm['lateness']['p99_us']:.0f}us "
        f"overruns {tm['overruns']}; latched {latched}; dropped {sum(d.counters.lost.values())}"
        + ("; LOG WRITE FAILED (LOG_WRITE_FAILED)" if d.log_write_failed else "")
    )
