"""Push 10^6 fuzzed frames through protocol.decode + the daemon's frame handling + the supervisor.

Not a unit test (it takes minutes): ``.venv/bin/python benchmarks/fuzz_million.py [--frames N] [--seed S]``.
The daemon runs its real ``cycle()`` (drain, decode, handlers, freshness, observers, controller, supervisor,
MOTOR_CMD encode) on a scripted bus that hands it ``--per-cycle`` fuzzed frames per cycle; sends are
checked and discarded. Prints frames, malformed (daemon count and an independent oracle), exceptions
(must be 0), the largest commanded torque and the time.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anklebot_hil.device.profile import load_profile  # noqa: E402
from anklebot_hil.device.protocol import MalformedFrame, Protocol  # noqa: E402
from anklebot_hil.loop.daemon import Daemon  # noqa: E402

FD_LENGTHS = (12, 16, 20, 24, 32, 48, 64)


class ScriptedBus(can.BusABC):
    """recv() returns the frames queued for this cycle, then None; send() checks and drops."""

    def __init__(self, proto: Protocol) -> None:
        super().__init__(channel="fuzz")
        self.queue: list[can.Message] = []
        self.i = 0
        self.proto = proto
        self.max_tau = 0.0
        self.sent = 0

    def _recv_internal(self, timeout):  # noqa: ANN001, ANN202
        if self.i < len(self.queue):
            m = self.queue[self.i]
            self.i += 1
            return m, False
        return None, False

    def recv(self, timeout=None):  # noqa: ANN001, ANN201 - skip python-can's filter loop: hot path
        if self.i < len(self.queue):
            m = self.queue[self.i]
            self.i += 1
            return m
        return None

    def send(self, msg, timeout=None):  # noqa: ANN001, ANN201
        self.sent += 1
        if msg.arbitration_id == self.proto.id.MOTOR_CMD:
            tau = self.proto.decode(msg)[1]["torque_setpoint_nm"]
            self.max_tau = max(self.max_tau, abs(tau))


def make_frames(rng: np.random.Generator, n: int, proto: Protocol) -> list[can.Message]:
    ids = np.array(sorted(proto.names))
    lengths = {fid: proto.lengths[name] for fid, name in proto.names.items()}
    kinds = rng.choice(7, size=n, p=[0.35, 0.15, 0.2, 0.1, 0.08, 0.04, 0.08])
    out = []
    for kind in kinds.tolist():
        ext = remote = err = fd = False
        if kind == 0:  # protocol ID, exact length, random bytes
            fid = int(rng.choice(ids))
            data = rng.bytes(lengths[fid])
        elif kind == 1:  # protocol ID, any classic DLC
            fid = int(rng.choice(ids))
            data = rng.bytes(int(rng.integers(0, 9)))
        elif kind == 2:  # random 11-bit ID
            fid = int(rng.integers(0, 0x800))
            data = rng.bytes(int(rng.integers(0, 9)))
        elif kind == 3:  # extended, sometimes aliasing a protocol ID
            fid = int(rng.choice(ids)) if rng.random() < 0.5 else int(rng.integers(0, 1 << 29))
            data = rng.bytes(int(rng.integers(0, 9)))
            ext = True
        elif kind == 4:  # remote
            fid = int(rng.choice(ids))
            data = b"" if rng.random() < 0.5 else rng.bytes(int(rng.integers(0, 9)))
            remote = True
        elif kind == 5:  # error frame
            fid = int(rng.integers(0, 0x200))
            data = rng.bytes(8)
            err = True
        else:  # FD lengths
            fid = int(rng.choice(ids))
            data = rng.bytes(int(rng.choice(FD_LENGTHS)) if rng.random() < 0.7 else int(rng.integers(0, 65)))
            fd = True
        out.append(
            can.Message(
                arbitration_id=fid, data=data, is_extended_id=ext, is_remote_frame=remote, is_error_frame=err,
                is_fd=fd, check=False,
            )
        )  # fmt: skip
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--per-cycle", type=int, default=4)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--reset-every", type=int, default=20, help="cycles between reset_faults() calls")
    a = ap.parse_args()
    proto = Protocol()
    profile = load_profile()
    rng = np.random.default_rng(a.seed)
    bus = ScriptedBus(proto)
    d = Daemon(profile, bus, experiment=1, user=1, duration_s=1e6, protocol=proto)
    handlers = set(d.hw._decoders)  # the dbc hardware's sensor frames
    t_gen = time.perf_counter()
    frames = make_frames(rng, a.frames, proto)
    t_gen = time.perf_counter() - t_gen
    oracle = 0
    for m in frames:  # independent count: no handler for the ID, or protocol.decode rejects it
        if m.is_error_frame:
            continue
        if m.arbitration_id not in handlers:
            oracle += 1
            continue
        try:
            proto.decode(m)
        except MalformedFrame:
            oracle += 1
    exceptions: dict[str, int] = {}
    max_rec_tau = 0.0
    n_cycles = math.ceil(len(frames) / a.per_cycle)
    t0 = time.perf_counter()
    pk = {n: proto.packer(n) for n in ("ENCODER", "MOTOR_CURRENT", "LOAD_CELL", "FW_STATUS")}
    ids = proto.id
    n_valid = 0
    for k in range(n_cycles):
        # a healthy firmware's frames first (so the torque path runs), then this cycle's fuzzed frames
        seq = k & 0xFF
        good = [
            can.Message(arbitration_id=ids.ENCODER, data=pk["ENCODER"](0, seq), is_extended_id=False),
            can.Message(
                arbitration_id=ids.MOTOR_CURRENT,
                data=pk["MOTOR_CURRENT"](0.0, 1, 0, 0, 0, seq),
                is_extended_id=False,
            ),
            can.Message(
                arbitration_id=ids.LOAD_CELL, data=pk["LOAD_CELL"](0.0, 0, seq), is_extended_id=False
            ),
        ]
        if k % 20 == 0:
            status = pk["FW_STATUS"](0, 2, (k // 20) & 0xFF, int(k * d.ts) & 0xFFFF)
            good.append(can.Message(arbitration_id=ids.FW_STATUS, data=status, is_extended_id=False))
        n_valid += len(good)
        bus.queue = good + frames[k * a.per_cycle : (k + 1) * a.per_cycle]
        bus.i = 0
        try:
            d.cycle(k * d.ts)
        except Exception as exc:  # noqa: BLE001 - counted: must stay 0
            exceptions[type(exc).__name__] = exceptions.get(type(exc).__name__, 0) + 1
        max_rec_tau = max(max_rec_tau, abs(d.tau_cmd))
        if k % a.reset_every == a.reset_every - 1:
            d.reset_faults()
    wall = time.perf_counter() - t0
    d.close()
    c = d.counters
    n_err = sum(1 for m in frames if m.is_error_frame)
    print(f"frames            {len(frames)}  ({a.per_cycle} per cycle, {n_cycles} cycles, seed {a.seed})")
    print(f"received          {c.received}  (+ {n_valid} valid firmware frames)")
    print(f"malformed         {c.malformed}  (oracle {oracle}; unknown id {c.unknown})")
    print(
        f"supervisor        malformed_total {d.supervisor.malformed_total}, "
        f"raises {sum(d.supervisor.raise_counts)}"
    )
    print(f"error frames      {n_err}")
    print(f"exceptions        {sum(exceptions.values())} {exceptions or ''}")
    print(
        f"max |tau_cmd|     {max(max_rec_tau, bus.max_tau):.3f} N m "
        f"(limit {profile.actuator.torque_limit_nm})"
    )
    print(f"MOTOR_CMD sent    {bus.sent}")
    print(
        f"time              {wall:.1f} s loop ({wall / n_cycles * 1e6:.0f} us/cycle), "
        f"{t_gen:.1f} s generation"
    )
    ok = (
        not exceptions
        and c.malformed == oracle == d.supervisor.malformed_total
        and c.received == len(frames) + n_valid
    )
    ok = ok and max(max_rec_tau, bus.max_tau) <= profile.actuator.torque_limit_nm
    print("OK" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
