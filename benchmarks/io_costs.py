"""Per-call cost of two things the loop does every cycle, in microseconds and in loop units.

- ``CanFrameLog.log_can_frame`` (the MCAP logger's CAN frame queue, once per frame);
- ``CommandInbox.poll`` with no command pending (once per cycle).

Loop unit: the time of a 10^6-iteration ``s += i`` loop measured in the same run (machine speed
varies about 4x from day to day; compare figures in loop units). Run: ``python benchmarks/io_costs.py``.
"""

from __future__ import annotations

import time

from loopunit import loop_unit

from anklebot_hil.commands.inbox import CommandInbox
from anklebot_hil.io.ports import CanFrameLog


class _Control:
    def __getattr__(self, name: str) -> object:  # never called while the inbox is empty
        raise AssertionError(name)


def per_call_us(fn, n: int) -> float:  # noqa: ANN001
    t0 = time.perf_counter()
    for i in range(n):
        fn(i)
    return (time.perf_counter() - t0) / n * 1e6


def main() -> None:
    unit = loop_unit()
    q = CanFrameLog(capacity=200_000)
    data = bytes(8)
    inbox, ctl = CommandInbox(), _Control()
    figures = {
        "CanFrameLog.log_can_frame": per_call_us(
            lambda i: q.log_can_frame("rx", i * 5e-4, 0x100, data), 100_000
        ),
        "CommandInbox.poll (empty)": per_call_us(lambda i: inbox.poll(ctl), 200_000),  # type: ignore[arg-type]
    }
    print(f"loop unit (10^6 x s += i): {unit:.3f} s")
    for name, us in figures.items():
        print(f"{name:28s} {us:6.2f} us per call  = {us * 1e-6 / unit * 1e6:6.2f} us per loop-unit-second")


if __name__ == "__main__":
    main()
