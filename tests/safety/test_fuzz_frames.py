"""Property tests (hypothesis): fuzzed frames on the control bus never break the daemon.

Frames (protocol IDs and random 11/29-bit IDs, DLC 0-8 and CAN FD lengths, random bytes, extended /
remote / error / FD flags) are sent by a third node on the daemon's virtual bus (the emulator receives
them too) between lockstep cycles. Invariants: no exception escapes ``cycle()``; every frame the protocol
rejects (or whose ID the daemon has no handler for) is counted as malformed and raises MALFORMED_FRAME in
that cycle; the commanded torque (record and MOTOR_CMD on the wire) never exceeds the actuator limit.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import can
import pytest
from helpers.faultlib import PROFILE, PROTO, Rig
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from anklebot_hil.core.record import COL
from anklebot_hil.device.protocol import MalformedFrame
from anklebot_hil.safety import MASK

PROTO_IDS = sorted(PROTO.names)
FD_LENGTHS = (12, 16, 20, 24, 32, 48, 64)
TAU_LIM = PROFILE.actuator.torque_limit_nm


@st.composite
def frames(draw) -> can.Message:  # noqa: ANN001
    kind = draw(st.sampled_from(["proto_exact", "proto_any", "std", "ext", "remote", "error", "fd"]))
    if kind == "proto_exact":  # a protocol ID with its own length: decodes unless out of range
        fid = draw(st.sampled_from(PROTO_IDS))
        data = draw(
            st.binary(min_size=PROTO.lengths[PROTO.names[fid]], max_size=PROTO.lengths[PROTO.names[fid]])
        )
    else:
        fid = draw(st.sampled_from(PROTO_IDS) | st.integers(0, 0x7FF))
        data = draw(st.binary(min_size=0, max_size=8))
    ext = kind == "ext" or (kind != "error" and draw(st.booleans()) and draw(st.booleans()))
    if ext:
        fid = draw(st.sampled_from(PROTO_IDS) | st.integers(0, 0x1FFFFFFF))
    if kind == "fd":
        data = draw(
            st.binary(min_size=0, max_size=64)
            | st.sampled_from(FD_LENGTHS).flatmap(lambda n: st.binary(min_size=n, max_size=n))
        )
    return can.Message(
        arbitration_id=fid,
        data=b"" if kind == "remote" and draw(st.booleans()) else data,
        dlc=draw(st.integers(0, 8)) if kind == "remote" else None,
        is_extended_id=ext,
        is_remote_frame=kind == "remote",
        is_error_frame=kind == "error",
        is_fd=kind == "fd",
        check=False,
    )


CONTROL_HANDLERS = {
    PROTO.id.ENCODER,
    PROTO.id.MOTOR_CURRENT,
    PROTO.id.LOAD_CELL,
    PROTO.id.FW_STATUS,
    PROTO.id.FW_HEARTBEAT,
}


def expected_malformed(m: can.Message) -> bool:
    """Oracle: what the daemon must count as malformed (error frames are counted separately)."""
    if m.is_error_frame:
        return False
    if m.arbitration_id not in CONTROL_HANDLERS:
        return True
    try:
        PROTO.decode(m)
    except MalformedFrame:
        return True
    return False


@pytest.fixture(scope="module")
def rig():
    r = Rig(Path(tempfile.mkdtemp(prefix="anklebot-fuzz-")), [])
    r.step(200)
    r.fuzz_bus = can.Bus(interface="virtual", channel=r.channel)
    yield r
    r.fuzz_bus.shutdown()
    r.close()


@settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(batches=st.lists(st.lists(frames(), max_size=12), min_size=1, max_size=6))
def test_fuzzed_frames_never_break_the_daemon(rig, batches):
    d = rig.daemon
    for batch in batches:
        before = d.counters.malformed
        want = sum(expected_malformed(m) for m in batch)
        for m in batch:
            rig.fuzz_bus.send(m)
        rig.discard_sniffed()
        k = rig.k
        rig.step(1)  # the firmware drains them too; then the daemon's cycle k
        assert d.counters.malformed - before == want
        r = rig.row(k)
        assert bool(int(r[COL["flags"]]) & MASK["MALFORMED_FRAME"]) == (want > 0)
        assert abs(r[COL["tau_cmd_nm"]]) <= TAU_LIM
        assert abs(rig.cmds[k]["torque_setpoint_nm"]) <= TAU_LIM
    assert not rig.exceptions
    # a few clean cycles and a reset, so the torque path (not only the stop path) keeps being exercised
    rig.step(5)
    d.reset_faults()
    rig.step(5)
    assert all(abs(rig.cmds[k]["torque_setpoint_nm"]) <= TAU_LIM for k in range(rig.k - 10, rig.k))
    assert d.cycle_no == rig.k


def test_extended_frame_aliasing_a_sensor_id_is_malformed(rig):
    """Regression: the daemon used to decode by (id, data), so a 29-bit frame with ENCODER's ID was used."""
    d = rig.daemon
    data = PROTO.packer("ENCODER")(30000, 7)
    before = d.counters.malformed
    rig.fuzz_bus.send(can.Message(arbitration_id=PROTO.id.ENCODER, data=data, is_extended_id=True))
    rig.discard_sniffed()
    rig.step(1)
    assert d.counters.malformed == before + 1
    assert abs(rig.row(rig.k - 1)[COL["theta_rad"]]) < 1.0  # 30000 counts (~2.9 rad) were not taken
