"""The DBC firmware node's real-time run loop (its own thread or process; lockstep tests call ``tick()``)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple
from typing import Protocol as TypingProtocol

from firmware_sim.robot import Stoppable


class TickedNode(TypingProtocol):
    """What the loop ticks: :class:`~firmware_sim.firmware.Firmware`."""

    dt: float
    cmd_tick: int  # tick of the last command (-1: not commanded yet)

    def tick(self) -> None: ...


class Pacing(NamedTuple):
    """How :func:`run_realtime` keeps time (see there)."""

    spin_s: float = 0.0
    max_catchup_ticks: int = 20
    wait_command: Callable[[float], bool] | None = None
    pace_timeout_s: float = 1.0
    pace_idle_s: float = 0.0


def run_realtime(node: TickedNode, stop_event: Stoppable, pacing: Pacing) -> dict[str, float]:
    """``node.tick()`` at ``1 / node.dt`` on absolute deadlines (sleep, then spin the last ``spin_s``)
    until ``stop_event`` is set. Late ticks are caught up back-to-back (emulator time stays ``k Ts``);
    beyond ``max_catchup_ticks`` behind, the schedule is re-based and the missed periods counted.
    The default ``spin_s=0`` (sleep only, ~0.1 ms jitter) suits a thread sharing the GIL with the daemon;
    a separate process (``python -m firmware_sim``) spins 0.2 ms. Returns timing statistics.

    ``wait_command`` (paced mode, ``--paced``): once the daemon has sent a MOTOR_CMD, each tick
    also waits (up to ``pace_timeout_s``) for the next one, and the schedule is re-anchored instead
    of caught up: emulator time never runs ahead of the wall clock and stretches when the daemon
    is slow, so a slow host changes how long a run takes, not its physics. Real firmware does not
    wait for its host; the watchdog still trips (in ticks) when the commands stop. Until the first
    command, a paced node ticks at most once per ``pace_idle_s`` of wall time (0: at its rate): the
    daemon's handshake needs one frame of each kind, and a daemon that decodes more slowly than the
    full-rate stream arrives (CI's emulated guest on a loaded host) drains in its first cycle until
    it catches up, if ever (seen: 50 s, then the command watchdog; docs/emulator.md)."""
    spin_s, max_catchup_ticks, wait_command, pace_timeout_s, pace_idle_s = pacing
    dt = node.dt
    perf = time.perf_counter
    t0 = perf()
    n = 0
    late_max = 0.0
    late_max_at = 0.0  # emulator time of that tick (s): when in a session the worst stall came
    overruns = 0
    rebased = 0
    paced = 0
    pace_timeouts = 0
    idle = 0  # paced ticks before the first command, slowed to pace_idle_s
    while not stop_event.is_set():
        if wait_command is not None and node.cmd_tick >= 0:
            if not wait_command(pace_timeout_s):
                pace_timeouts += 1
            now = perf()
            if now > t0 + n * dt:  # the command came after this tick's deadline: re-anchor
                t0 = now - n * dt
                paced += 1
        elif wait_command is not None and pace_idle_s > 0.0 and n > 0:  # paced, not commanded yet
            time.sleep(pace_idle_s)
            t0 = perf() - n * dt  # re-anchored: no catch-up burst
            idle += 1
        deadline = t0 + n * dt
        now = perf()
        rem = deadline - now
        if rem > spin_s:
            time.sleep(rem - spin_s)
        while perf() < deadline:
            pass
        late = perf() - deadline
        if late > late_max:
            late_max = late
            late_max_at = n * dt
        if late > dt:
            overruns += 1
            if late > max_catchup_ticks * dt:
                skip = int(late / dt)
                t0 += skip * dt
                rebased += skip
        node.tick()
        n += 1
    out = {
        "ticks": float(n),
        "late_max_s": late_max,
        "late_max_at_s": late_max_at,
        "overruns": float(overruns),
    }
    out["rebased"] = float(rebased)
    if wait_command is not None:
        out["paced_ticks"] = float(paced)
        out["pace_timeouts"] = float(pace_timeouts)
        out["idle_ticks"] = float(idle)
    return out
