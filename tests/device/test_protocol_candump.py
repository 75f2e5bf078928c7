"""candump -L logs with python-can's ``can.io`` (CanutilsLogWriter/Reader): exact format, round trip of
the protocol's frames, and the cantools CLI decoder reading them."""

from __future__ import annotations

import io
import subprocess
import sys

import can

from anklebot_hil.device.protocol import DEFAULT_DBC, Protocol

PROTO = Protocol()


def _line(msg: can.Message) -> str:
    buf = io.StringIO()
    w = can.CanutilsLogWriter(buf, channel="can0")
    w.on_message_received(msg)
    return buf.getvalue().rstrip("\n")


def _msg(t: float, arb_id: int, data: bytes = b"", **kw: bool) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=arb_id, data=data, **{"is_extended_id": False, **kw})


def test_format_line_exact():
    assert _line(_msg(1700000000.123456, 0x110, b"\xaa\xbb\xcc")) == "(1700000000.123456) can0 110#AABBCC R"
    assert _line(_msg(0.0, 0x1ABCDE, b"\x01", is_extended_id=True)) == "(0.000000) can0 001ABCDE#01 R"
    assert _line(_msg(0.0, 0x123, is_remote_frame=True)) == "(0.000000) can0 123#R R"


def test_parse_round_trip(tmp_path):
    lines = [
        "(1700000000.123456) can0 110#AABBCC R",
        "(1700000000.200000) can0 001ABCDE#01 R",
        "(1700000000.300000) vcan0 7E0#0011223344556677 T",
    ]
    path = tmp_path / "in.log"
    path.write_text("\n".join(lines) + "\n")
    msgs = list(can.CanutilsLogReader(path))
    assert [m.arbitration_id for m in msgs] == [0x110, 0x1ABCDE, 0x7E0]
    assert msgs[0].data == bytearray(b"\xaa\xbb\xcc") and msgs[1].is_extended_id
    out = tmp_path / "out.log"
    with can.CanutilsLogWriter(out) as w:
        for m in msgs:
            w.on_message_received(m)
    assert out.read_text().splitlines() == lines


def _log_text() -> tuple[str, list[str]]:
    frames = [
        ("ENCODER", {"angle_counts": -1234, "seq": 5}),
        ("MOTOR_CMD", {"torque_setpoint_nm": -1.5, "enable": 1, "reset_faults": 0, "seq": 6}),
        (
            "MOTOR_CURRENT",
            {
                "current_a": 7.5,
                "enabled": 1,
                "fault": 0,
                "estop": 1,
                "watchdog_tripped": 0,
                "seq": 5,
                "motor_counts": 65535,
            },
        ),
        ("LOAD_CELL", {"force_n": -49.99, "saturated": 0, "seq": 5}),
        ("FW_STATUS", {"fault_word": 3, "state": 3, "counter": 1, "uptime_s": 10}),
        ("DAEMON_HEARTBEAT", {"counter": 9, "state": 2}),
        ("SIM_TRUTH_A", {"theta_rad": 0.123456, "dtheta_rad_s": -2.5, "seq": 5}),
        ("SIM_DISPLAY", {"theta_ref_rad": 0.25, "mode": 2, "seq": 6}),
    ]
    buf = io.StringIO()
    w = can.CanutilsLogWriter(buf, channel="can0")
    for i, (name, sig) in enumerate(frames):
        m = PROTO.encode(name, **sig)
        m.timestamp = 1700000000.0 + i * 0.0005
        w.on_message_received(m)
    w.on_message_received(
        _msg(1700000000.01, PROTO.id.FW_HEARTBEAT, PROTO.pack("FW_HEARTBEAT", counter=1, state=1))
    )
    assert len(buf.getvalue().splitlines()) == len(frames) + 1
    expected = [
        "ENCODER(angle_counts: -1234 counts, seq: 5)",
        "MOTOR_CMD(torque_setpoint_nm: -1.5 N.m, enable: 1, reset_faults: 0, seq: 6)",
        "MOTOR_CURRENT(current_a: 7.5 A, enabled: 1, fault: 0, estop: 1, watchdog_tripped: 0, seq: 5, "
        "motor_counts: 65535 counts)",
        "LOAD_CELL(force_n: -49.99 N, saturated: 0, seq: 5)",
        "FW_STATUS(fault_word: 3, state: fault, counter: 1, uptime_s: 10 s)",
        "DAEMON_HEARTBEAT(counter: 9, state: running)",
        "SIM_TRUTH_A(theta_rad: 0.123456 rad, dtheta_rad_s: -2.5 rad/s, seq: 5)",
        "SIM_DISPLAY(theta_ref_rad: 0.25 rad, mode: cooperative, seq: 6)",
        "FW_HEARTBEAT(counter: 1, state: ready)",
    ]
    return buf.getvalue(), expected


def test_cantools_cli_decodes_log():
    text, expected = _log_text()
    assert text.splitlines()[0] == "(1700000000.000000) can0 110#2EFB05 R"
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", str(DEFAULT_DBC)],
        input=text, capture_output=True, text=True, timeout=60, check=True,
    )  # fmt: skip
    lines = out.stdout.splitlines()
    assert len(lines) == len(expected)
    for line, want in zip(lines, expected, strict=True):
        assert line.endswith(":: " + want), line


def test_python_can_reader_and_file(tmp_path):
    text, _ = _log_text()
    path = tmp_path / "run.log"
    path.write_text(text)
    msgs = list(can.CanutilsLogReader(path))
    assert [PROTO.decode(m)[0] for m in msgs][:2] == ["ENCODER", "MOTOR_CMD"]
    assert msgs[0].timestamp == 1700000000.0
