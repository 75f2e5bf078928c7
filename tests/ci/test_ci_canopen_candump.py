"""The SocketCAN CI step's independent decoder of the CANopen run's candump (.ci/canopen_candump.py): a
lockstep daemon + emulator session's frames, written as ``candump -L`` lines, are every one accounted for
and match the daemon's counters; a foreign frame, a short TPDO or a miscounted frame fails the check."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import can
import pytest

from anklebot_hil.device.inproc_bus import inproc_pair
from anklebot_hil.device.profile import load_profile
from anklebot_hil.loop.clock import LockstepClock
from anklebot_hil.loop.daemon import Daemon
from firmware_sim.canopen_devices import CanopenEmulator

REPO = Path(__file__).resolve().parents[2]
PROFILE = REPO / "device_profiles" / "anklebot_canopen.toml"
RATE = 100.0
CYCLES = 300


def _decoder() -> ModuleType:
    spec = importlib.util.spec_from_file_location("canopen_candump", REPO / ".ci" / "canopen_candump.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _tap(bus: can.BusABC, frames: list[tuple[int, bytes]]) -> None:
    """Record every frame ``bus`` sends, as candump sees the wire."""
    send = bus.send

    def tapped(msg: can.Message, timeout: float | None = None) -> None:
        send(msg, timeout)
        frames.append((msg.arbitration_id, bytes(msg.data)))

    bus.send = tapped  # type: ignore[method-assign]


@pytest.fixture(scope="module")
def session() -> tuple[list[tuple[int, bytes]], dict[str, int], int]:
    """``(frames, daemon frame counters, SYNCs sent)`` of CYCLES lockstep cycles at RATE."""
    prof = load_profile(PROFILE)
    d_bus, f_bus = inproc_pair("ci-canopen-candump")
    frames: list[tuple[int, bytes]] = []
    _tap(d_bus, frames)
    _tap(f_bus, frames)
    emu = CanopenEmulator(prof, prof.can.canopen, 1, f_bus, seed=0, rate_hz=RATE)
    daemon = Daemon(prof, d_bus, rate_hz=RATE, sim_link=emu, duration_s=30.0)
    daemon.hw.configure_lockstep(emu.poll)
    clock = LockstepClock(daemon.ts)
    for _ in range(CYCLES):
        emu.poll()
        daemon.cycle(*clock.wait_next())
    emu.poll()  # the devices answer the last SYNC
    counters = daemon.counters.as_dict()
    syncs = daemon.hw.syncs
    d_bus.shutdown()
    f_bus.shutdown()
    return frames, counters, syncs


def _write(tmp: Path, frames: list[tuple[int, bytes]], counters: dict[str, int]) -> tuple[Path, Path]:
    log, summary = tmp / "candump.log", tmp / "summary.json"
    log.write_text(
        "".join(
            f"({1e9 + i * 1e-3:.6f}) vcan0 {c:03X}#{d.hex().upper()}\n" for i, (c, d) in enumerate(frames)
        )
    )
    summary.write_text("daemon log line before the JSON\n" + json.dumps({"frames": counters}))
    return log, summary


def test_every_frame_of_a_session_is_accounted_for(session, tmp_path, capsys) -> None:
    frames, counters, syncs = session
    log, summary = _write(tmp_path, frames, counters)
    assert _decoder().check(log, PROFILE, summary) == []
    out = capsys.readouterr().out
    # one RPDO and one SYNC per cycle (+ the start-up's), each answered by both nodes' TPDO
    assert syncs == CYCLES + 1
    assert f"drive_rpdo {syncs}, drive_tpdo {syncs}" in out and f"force_tpdo {syncs}" in out
    assert f"sync {syncs};" in out
    assert "bootup 4" in out and "nmt 2" in out  # power-on + after NMT reset communication; NMT start
    assert f"daemon sent {counters['sent']} (candump: {counters['sent']} from the master)" in out
    assert f"; {len(frames)} frames" in out


def test_a_foreign_frame_a_short_tpdo_and_a_miscount_fail(session, tmp_path) -> None:
    frames, counters, _ = session
    drive_tpdo = next(i for i, (c, _) in enumerate(frames) if c == 0x181)
    broken = list(frames)
    broken[drive_tpdo] = (0x181, frames[drive_tpdo][1][:-1])  # one byte short of the EDS mapping
    broken.append((0x123, b"\x01"))  # no CANopen object of either node
    log, summary = _write(tmp_path, broken, {**counters, "sent": counters["sent"] + 1})
    bad = _decoder().check(log, PROFILE, summary)
    assert any(b.startswith("drive_tpdo 0x181: 7 bytes, the EDS mapping has 8") for b in bad), bad
    assert any(b.startswith("frame 0x123#01 is none of") for b in bad), bad
    assert any(
        f"counted {counters['sent'] + 1} frames sent, the bus carried {counters['sent']}" in b for b in bad
    )
