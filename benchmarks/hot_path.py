"""Hot-path costs, old arrangement next to new, measured interleaved in one run.

    python benchmarks/hot_path.py [--cycles 4000] [--rounds 3]

Prints, per 500 µs cycle (median of ``--rounds`` interleaved A/B rounds):
  codec  - one cycle's frames through the codec (firmware packs ENCODER, MOTOR_CURRENT, LOAD_CELL,
           the daemon decodes them, packs MOTOR_CMD, the firmware decodes it): cantools path
           (``Protocol(compiled=False)``) vs the codecs compiled from the DBC;
  bus    - the same four frames sent and received: python-can ``virtual`` vs ``InprocBus``;
  cycle  - a lockstep session (emulator + daemon): the daemon's compute p50 and the wall time per
           period, old (virtual + cantools) vs new (inproc + compiled), as a fraction of the period.
All figures also in loop units: 1 lu = the time of a 10^6-iteration ``s += i`` loop measured in this
run (so runs on slow and fast hosts compare). Not a test: figures to compare.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import can  # noqa: E402
from loopunit import loop_unit  # noqa: E402

from anklebot_hil.app.session import make_bus_pair, run_lockstep  # noqa: E402
from anklebot_hil.core.record import RecordRing  # noqa: E402
from anklebot_hil.device.profile import load_profile  # noqa: E402
from anklebot_hil.device.protocol import Protocol  # noqa: E402
from anklebot_hil.loop.daemon import Daemon  # noqa: E402
from firmware_sim.firmware import Firmware  # noqa: E402

PERIOD_S = 500e-6


def codec_cycle(proto: Protocol, n: int) -> float:
    """Seconds per cycle for one cycle's encodes and decodes."""
    enc, cur, lc, cmd = (proto.packer(x) for x in ("ENCODER", "MOTOR_CURRENT", "LOAD_CELL", "MOTOR_CMD"))
    ids = proto.id
    decode = proto.decode
    t0 = time.perf_counter()
    for k in range(n):
        seq = k & 0xFF
        m1 = can.Message(arbitration_id=ids.ENCODER, data=enc(1234, seq), is_extended_id=False)
        m2 = can.Message(
            arbitration_id=ids.MOTOR_CURRENT, data=cur(1.25, 1, 0, 0, 0, seq), is_extended_id=False
        )
        m3 = can.Message(arbitration_id=ids.LOAD_CELL, data=lc(-12.5, 0, seq), is_extended_id=False)
        decode(m1)
        decode(m2)
        decode(m3)
        m4 = can.Message(arbitration_id=ids.MOTOR_CMD, data=cmd(3.5, 1, 0, seq), is_extended_id=False)
        decode(m4)
    return (time.perf_counter() - t0) / n


def bus_cycle(kind: str, n: int) -> float:
    """Seconds per cycle for three sensor frames one way and one command back, sent and received."""
    d_bus, f_bus, d_sim, f_sim, _ = make_bus_pair(kind)
    frames = [can.Message(arbitration_id=0x110 + i, data=bytes(4), is_extended_id=False) for i in range(3)]
    cmd = can.Message(arbitration_id=0x100, data=bytes(4), is_extended_id=False)
    try:
        t0 = time.perf_counter()
        for _ in range(n):
            for m in frames:
                f_bus.send(m, timeout=0.0)
            while d_bus.recv(0.0) is not None:
                pass
            d_bus.send(cmd, timeout=0.0)
            while f_bus.recv(0.0) is not None:
                pass
        return (time.perf_counter() - t0) / n
    finally:
        for b in (d_bus, f_bus, d_sim, f_sim):
            b.shutdown()


def session_cycle(kind: str, compiled: bool, n: int) -> tuple[float, float]:
    """(daemon compute p50, wall per period incl. the emulator) in seconds, lockstep."""
    prof = load_profile()
    proto = Protocol(compiled=compiled)
    d_bus, f_bus, d_sim, f_sim, _ = make_bus_pair(kind)
    fw = Firmware(prof, 1, f_bus, seed=0, protocol=proto)
    daemon = Daemon(prof, d_bus, duration_s=n / 2000.0, sim_link=fw, ring=RecordRing(1 << 14), protocol=proto)
    try:
        t0 = time.perf_counter()
        run_lockstep(daemon, fw, n)
        wall = (time.perf_counter() - t0) / n
        return daemon.timing.summary()["compute"]["p50_us"] * 1e-6, wall
    finally:
        daemon.close()
        for b in (d_bus, f_bus, d_sim, f_sim):
            b.shutdown()


def interleaved(rounds: int, a: Callable[[], object], b: Callable[[], object]) -> tuple[list, list]:
    ra, rb = [], []
    for _ in range(rounds):
        ra.append(a())
        rb.append(b())
    return ra, rb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=4000, help="cycles per measurement")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved A/B rounds (median)")
    args = ap.parse_args()
    n, r = args.cycles, args.rounds
    med = statistics.median
    lus = [loop_unit()]
    old_p, new_p = Protocol(compiled=False), Protocol()
    c_old, c_new = interleaved(r, lambda: codec_cycle(old_p, n), lambda: codec_cycle(new_p, n))
    lus.append(loop_unit())
    b_old, b_new = interleaved(r, lambda: bus_cycle("virtual", n), lambda: bus_cycle("inproc", n))
    lus.append(loop_unit())
    s_old, s_new = interleaved(
        r, lambda: session_cycle("virtual", False, n), lambda: session_cycle("inproc", True, n)
    )
    lus.append(loop_unit())
    lu = med(lus)

    def row(what: str, old: float, new: float) -> None:
        print(
            f"{what:28s} {old * 1e6:9.1f} µs {new * 1e6:9.1f} µs   x{old / new:5.2f}   "
            f"{old / lu * 1e6:7.1f} {new / lu * 1e6:7.1f} µlu   {old / PERIOD_S:6.1%} {new / PERIOD_S:6.1%}"
        )

    spread = f"min {min(lus):.3f}, max {max(lus):.3f}"
    print(f"loop unit (10^6-iteration loop): {lu:.3f} s ({spread}); {n} cycles, {r} rounds")
    head = f"{'old':>12s} {'new':>12s}   speedup   {'old':>7s} {'new':>7s}"
    print(f"{'per cycle':28s} {head}       of 500 µs period")
    row("codec (cantools -> compiled)", med(c_old), med(c_new))
    row("bus (virtual -> inproc)", med(b_old), med(b_new))
    row("daemon compute p50", med(x[0] for x in s_old), med(x[0] for x in s_new))
    row("whole period (daemon + fw)", med(x[1] for x in s_old), med(x[1] for x in s_new))  # mean per period
    print("µlu = 1e-6 loop units; 'old' = the new daemon on the old transport and codec (virtual + cantools)")


if __name__ == "__main__":
    main()
