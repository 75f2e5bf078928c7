"""Firmware-paced operation: the daemon's ``firmware`` clock and the emulator's ``--paced`` mode.

The pair runs as two threads on python-can ``virtual`` buses (each side pacing off the other's frames
through a second, filtered socket: :class:`~anklebot_hil.device.frame_sync.FrameSync`). The daemon
stalls for longer than the firmware's 20 ms command watchdog every 40th cycle: a free-running
emulator would disable the motor; the paced one waits, so device time, not wall time, governs both
sides and the ankle follows theta_ref as in lockstep. Asserted in device time (ticks, cycles), never in
wall-clock durations.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import can
import numpy as np
import pytest
from helpers.faultlib import PROFILE

from anklebot_hil.app.session import virtual_buses
from anklebot_hil.device.frame_sync import FrameSync
from anklebot_hil.loop.clock import FirmwareClock
from anklebot_hil.loop.daemon import Daemon
from anklebot_hil.loop.driver import drive
from firmware_sim.firmware import Firmware

RATE = 200.0


@dataclass
class PacedPair:
    """A daemon and a paced emulator thread on ``virtual`` buses, each pacing off the other's frames."""

    fw: Firmware
    daemon: Daemon
    cmd_sync: FrameSync  # the emulator's: MOTOR_CMD
    tick_sync: FrameSync  # the daemon's firmware clock: LOAD_CELL
    stop: threading.Event = field(default_factory=threading.Event)
    timing: dict[str, float] = field(default_factory=dict)  # run_realtime's, once the thread has ended
    started: float = 0.0  # perf_counter() just before the emulator thread started


@contextmanager
def paced_pair(**run_kwargs: float) -> Iterator[PacedPair]:
    """Starts the emulator thread (``run_realtime(wait_command=..., **run_kwargs)``); on exit stops it
    (joined) and closes both sockets and buses."""
    d_bus, f_bus, _, _, channel = virtual_buses()
    fw = Firmware(PROFILE, 1, f_bus, seed=0, rate_hz=RATE)
    daemon = Daemon(PROFILE, d_bus, rate_hz=RATE, experiment=1, user=1, duration_s=60.0, sim_link=fw)
    ids = fw.proto.ids
    pair = PacedPair(fw, daemon, FrameSync("virtual", channel, ids["MOTOR_CMD"]),
                     FrameSync("virtual", channel, ids["LOAD_CELL"]))  # fmt: skip

    def run_fw() -> None:
        pair.timing.update(fw.run_realtime(pair.stop, wait_command=pair.cmd_sync.wait, **run_kwargs))

    fw_thread = threading.Thread(target=run_fw, daemon=True)
    try:
        pair.started = time.perf_counter()
        fw_thread.start()
        yield pair
        pair.stop.set()
        fw_thread.join(10)
    finally:
        pair.stop.set()
        pair.cmd_sync.close()
        pair.tick_sync.close()
        daemon.close()
        d_bus.shutdown()
        f_bus.shutdown()


def test_frame_sync_sees_only_its_id_and_leaves_the_main_socket_its_frames():
    d_bus, f_bus, _, _, channel = virtual_buses()
    sync = FrameSync("virtual", channel, 0x123)
    try:
        assert not sync.wait(0.0)
        f_bus.send(can.Message(arbitration_id=0x321, data=b"\x01", is_extended_id=False))
        assert not sync.wait(0.01)  # another id does not wake it
        for _ in range(3):
            f_bus.send(can.Message(arbitration_id=0x123, data=b"\x02", is_extended_id=False))
        assert sync.wait(1.0)
        assert sync.skipped == 2  # three queued: one wake, two counted as skipped
        assert not sync.wait(0.0)
        ids = [d_bus.recv(0.1).arbitration_id for _ in range(4)]  # the main socket still has all four
        assert ids == [0x321, 0x123, 0x123, 0x123]
        assert sync.timeouts == 3
    finally:
        sync.close()
        d_bus.shutdown()
        f_bus.shutdown()


def test_paced_emulator_follows_a_stalling_daemon_without_tripping_its_watchdog():
    n = 1200
    theta, ref = np.zeros(n), np.zeros(n)
    with paced_pair(pace_timeout_s=5.0) as p:
        fw, daemon, cmd_sync = p.fw, p.daemon, p.cmd_sync
        assert fw.watchdog_ticks == 4  # 20 ms at 200 Hz: a 30 ms stall would trip a free-running node
        assert daemon.wait_for_firmware(timeout_s=10.0)
        p.tick_sync.flush()
        clock = FirmwareClock(daemon.ts, p.tick_sync.wait, timeout_s=5.0)
        ticks0 = fw.tick_count
        skipped0 = cmd_sync.skipped

        def after_cycle(k: int) -> bool:
            theta[k - 1], ref[k - 1] = fw.truth.theta, fw.theta_ref
            if k % 40 == 0:
                time.sleep(0.03)  # a host stall of 6 periods, longer than the 20 ms watchdog
            return False

        assert drive(daemon, clock, n_cycles=n, after_cycle=after_cycle) == n
    timing = p.timing
    stats = fw.stats()["counters"]
    assert not any(k.startswith("watchdog_trips") for k in stats), stats
    assert fw.fault_word == 0
    assert clock.timeouts == 0
    # device time is shared: one emulator tick per daemon cycle, + the free-run ticks before the
    # first command took effect (2 here: the one whose LOAD_CELL started cycle 1 and the one that read
    # its command; a loaded host may add one or two), - a command still in flight when the daemon
    # stopped. A command that arrived while the emulator was still ticking on the one before (its
    # thread descheduled) is taken by the same wait and counted as skipped: each is a tick or a skip
    ticks, skipped = fw.tick_count - ticks0, cmd_sync.skipped - skipped0
    assert n - 2 <= ticks + skipped <= n + 4, (ticks, skipped, timing)
    assert skipped <= n // 40, (ticks, skipped, timing)  # a few on a loaded host, not a free run
    assert timing["paced_ticks"] >= n // 40 - 1  # each stall re-anchored the emulator's schedule
    assert daemon.supervisor.latched == 0, daemon.supervisor.flag_names(daemon.supervisor.latched)
    half = slice(n // 2, n)  # passive mode: the ankle follows theta_ref (Eq. 1)
    corr = float(np.corrcoef(theta[half], ref[half])[0, 1])
    assert corr > 0.9, corr


def test_firmware_clock_config_names_file_field_and_reason(tmp_path):
    from anklebot_hil.app.config import load_config
    from anklebot_hil.device.profile import ProfileError

    good = tmp_path / "good.toml"
    good.write_text('[loop]\nrate_hz = 100\nclock = "firmware"\nsync_timeout_ms = 500\n')
    cfg = load_config(good)
    assert (cfg.loop.clock, cfg.loop.sync_frame, cfg.loop.sync_timeout_ms) == ("firmware", "LOAD_CELL", 500.0)
    bad = tmp_path / "bad.toml"
    bad.write_text('[loop]\nclock = "firmware"\nsync_frame = "MOTOR_CMD"\n')
    with pytest.raises(ProfileError) as exc:
        load_config(bad)
    msg = str(exc.value)
    assert "bad.toml" in msg and "loop.sync_frame" in msg and "LOAD_CELL" in msg, msg


def test_frames_lost_before_the_loop_are_counted_apart_from_the_loops_own():
    """`run` drains the backlog that piled up during start-up (on a slow host a receive buffer can
    overflow then): those losses are `dropped_before_loop`; `dropped` counts what the loop lost."""
    d_bus, f_bus, _, _, _ = virtual_buses()
    fw = Firmware(PROFILE, 1, f_bus, seed=0, rate_hz=RATE)
    daemon = Daemon(PROFILE, d_bus, rate_hz=RATE, experiment=1, user=1, duration_s=60.0, sim_link=fw)
    enc = fw.proto.ids["ENCODER"]

    def tick_losing_one_encoder_frame() -> None:  # the firmware sends; one ENCODER never arrives
        fw.tick()
        fw.tick()
        msgs = []
        while (m := d_bus.recv(0.0)) is not None:
            msgs.append(m)
        lost = [i for i, m in enumerate(msgs) if m.arbitration_id == enc][-2]  # the next one shows the gap
        for i, m in enumerate(msgs):
            if i != lost:
                f_bus.send(m)  # back to the daemon's socket (virtual: every other node receives it)

    try:
        for _ in range(5):
            fw.tick()
        tick_losing_one_encoder_frame()  # start-up backlog with a gap
        assert daemon.wait_for_firmware(timeout_s=5.0)
        daemon.counters.mark_loop_start()
        c = daemon.counters.as_dict()
        assert (c["dropped_before_loop"], c["seq_gaps_before_loop"], c["dropped"]) == (1, 1, 0), c
        for k in range(10):
            fw.tick()
            daemon.cycle(k * daemon.ts)
        tick_losing_one_encoder_frame()  # a loss while the loop runs
        daemon.cycle(10 * daemon.ts)
        c = daemon.counters.as_dict()
        assert (c["dropped"], c["seq_gaps"]["encoder"], c["dropped_before_loop"]) == (1, 1, 1), c
    finally:
        daemon.close()
        d_bus.shutdown()
        f_bus.shutdown()


def test_a_paced_emulator_ticks_slowly_until_its_first_command():
    """``--paced`` with ``--pace-idle-hz``: until the first MOTOR_CMD the stream is slowed, so a daemon
    that decodes more slowly than the full-rate stream still empties its queue before its first cycle
    (the vcan check once saw a 50 s first cycle, then the watchdog); once commanded, a tick per
    command. Counted in ticks against an upper bound from the elapsed time: a loaded host makes fewer."""
    idle_s = 0.05
    n = 100
    with paced_pair(pace_timeout_s=5.0, pace_idle_s=idle_s) as p:
        fw, daemon, cmd_sync = p.fw, p.daemon, p.cmd_sync
        assert daemon.wait_for_firmware(timeout_s=10.0)  # one frame of each kind is enough
        time.sleep(0.4)
        before, wall = fw.tick_count, time.perf_counter() - p.started
        assert 1 <= before <= wall / idle_s + 2, (before, wall)  # at its rate: RATE * wall (> 80)
        p.tick_sync.flush()
        clock = FirmwareClock(daemon.ts, p.tick_sync.wait, timeout_s=5.0)
        assert drive(daemon, clock, n_cycles=n) == n
    timing = p.timing
    stats = fw.stats()["counters"]
    assert not any(k.startswith("watchdog_trips") for k in stats), stats
    ticks = fw.tick_count - before
    assert n - 2 <= ticks + cmd_sync.skipped <= n + 4, (ticks, cmd_sync.skipped, timing)  # one per cycle
    assert 1 <= timing["idle_ticks"] <= before + 1, timing
    assert daemon.supervisor.latched == 0, daemon.supervisor.flag_names(daemon.supervisor.latched)
