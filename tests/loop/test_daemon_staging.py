"""No silent failure: a staged change that fails after it was acknowledged raises STAGING_FAILED (warn),
an operator event and a counter in ``status``; the running observer set keeps running."""

from __future__ import annotations

import pytest

from anklebot_hil.app.session import virtual_buses
from anklebot_hil.commands.inbox import CommandInbox
from anklebot_hil.core.record import COL
from anklebot_hil.device.profile import load_profile
from anklebot_hil.loop.daemon import Daemon
from anklebot_hil.observers import bank
from anklebot_hil.safety.flags import MASK
from firmware_sim.firmware import Firmware


def test_failed_staged_experiment_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    profile = load_profile()
    d_bus, f_bus, _, _, _ = virtual_buses()
    fw = Firmware(profile, 1, f_bus, seed=2)
    inbox = CommandInbox()
    daemon = Daemon(profile, d_bus, sim_link=fw, duration_s=10.0, inbox=inbox)
    before = daemon.observers
    k = 0

    def step() -> float:
        nonlocal k
        fw.tick()
        daemon.cycle(k * daemon.ts)
        k += 1
        return daemon.ring.buf[(daemon.ring.head - 1) % daemon.ring.capacity][COL["flags"]]

    try:
        for _ in range(100):
            step()

        def broken(*_a: object, **_k: object) -> None:
            raise RuntimeError("DARE did not converge")

        monkeypatch.setattr(bank, "build", broken)
        ok, msg = daemon.start_experiment(2, staged=True)
        assert ok and "preparing" in msg  # acknowledged before the work is done
        seen = 0
        for _ in range(2000):
            flags = int(step())
            if flags & MASK["STAGING_FAILED"]:
                seen += 1
            if daemon._staged is None and seen:
                break
        assert seen == 1  # an event: one cycle
        assert int(step()) & MASK["STAGING_FAILED"] == 0
        st = daemon.status()
        assert st["staging"]["failures"] == 1 and "DARE did not converge" in st["staging"]["last_error"]
        assert st["frames"]["staging_failures"] == 1 and st["experiment"] == 1
        assert daemon.observers is before  # the running set is untouched
        events = [e for e in inbox.audit if e[1] == "staging_failed"]
        assert (
            len(events) == 1 and events[0][3]["ok"] is False and "start_experiment 2" in events[0][3]["error"]
        )
    finally:
        daemon.close()
        d_bus.shutdown()
        f_bus.shutdown()
