"""Stand-ins for the daemon's control surface and its loop thread, for CommandInbox tests."""

from __future__ import annotations

import threading
import time

from anklebot_hil.commands.inbox import CommandInbox
from anklebot_hil.commands.parsing import DaemonControl
from anklebot_hil.core.protocol_of_use import Mode


class FakeControl:
    """Records every call; ``refuse`` makes a verb return (False, reason) and change nothing."""

    def __init__(self, refuse: set[str] | None = None) -> None:
        self.calls: list[tuple] = []
        self.state = {"mode": Mode.PASSIVE, "experiment": None, "motor": False, "params": {}}
        self.refuse = refuse or set()

    def _do(self, verb: str, *args: object) -> tuple[bool, str]:
        self.calls.append((verb, *args))
        if verb in self.refuse:
            return False, f"{verb} refused by the safety supervisor"
        return True, f"{verb} done"

    def set_mode(self, mode: Mode) -> tuple[bool, str]:
        ok, why = self._do("set_mode", mode)
        if ok:
            self.state["mode"] = mode
        return ok, why

    def start_experiment(
        self, experiment: int, user: int | None, duration_s: float | None
    ) -> tuple[bool, str]:
        ok, why = self._do("start_experiment", experiment, user, duration_s)
        if ok:
            self.state["experiment"] = experiment
        return ok, why

    def stop_experiment(self) -> tuple[bool, str]:
        ok, why = self._do("stop_experiment")
        if ok:
            self.state["experiment"] = None
        return ok, why

    def enable_motor(self) -> tuple[bool, str]:
        ok, why = self._do("enable_motor")
        if ok:
            self.state["motor"] = True
        return ok, why

    def disable_motor(self) -> tuple[bool, str]:
        ok, why = self._do("disable_motor")
        if ok:
            self.state["motor"] = False
        return ok, why

    def reset_faults(self) -> tuple[bool, str]:
        return self._do("reset_faults")

    def set_observer_param(self, observer: str, param: str, value: float) -> tuple[bool, str]:
        ok, why = self._do("set_observer_param", observer, param, value)
        if ok:
            self.state["params"][(observer, param)] = value
        return ok, why


class LoopThread:
    """Stands in for the 2 kHz loop: polls the inbox every 0.5 ms."""

    def __init__(self, inbox: CommandInbox, control: DaemonControl) -> None:
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._run, args=(inbox, control), daemon=True)

    def _run(self, inbox: CommandInbox, control: DaemonControl) -> None:
        k = 0
        while not self.stop.is_set():
            inbox.poll(control, t_s=k * 5e-4)
            k += 1
            time.sleep(5e-4)

    def __enter__(self) -> LoopThread:
        self.th.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.th.join(2)
