"""Bus-load tests: worst-case frame lengths, the DBC schedule, and the 80 % refusal."""

from __future__ import annotations

import pytest

from anklebot_hil.device.busload import (
    DEFAULT_LIMIT,
    BusLoadError,
    ScheduleEntry,
    bus_load,
    check_bus_load,
    classic_frame_bits,
    default_schedule,
    fd_frame_bits,
    fd_payload_size,
    max_rate_hz,
    schedule_from_dbc,
)
from anklebot_hil.device.profile import load_profile


def test_classic_worst_case_bits():
    # Davis et al. 2007: 55 bits (0 bytes) .. 135 bits (8 bytes) for 11-bit IDs, incl. 3-bit IFS
    assert [classic_frame_bits(n) for n in range(9)] == [55, 65, 75, 85, 95, 105, 115, 125, 135]
    assert classic_frame_bits(8, extended=True) == 160
    with pytest.raises(ValueError):
        classic_frame_bits(9)


def test_fd_worst_case_bits():
    assert fd_payload_size(9) == 12 and fd_payload_size(64) == 64
    nom, dat = fd_frame_bits(8)
    assert nom == 17 + 4 + 13
    assert dat == 5 + 64 + (21 - 4) + 4 + 17 + 6
    nom64, dat64 = fd_frame_bits(64)
    assert nom64 == nom
    assert dat64 == 5 + 512 + ((22 + 512 - 1) // 4 - 4) + 4 + 21 + 7
    # FD without a faster data phase is longer than classic for the same payload
    assert sum(fd_frame_bits(8)) > classic_frame_bits(8)


def test_schedule_comes_from_dbc():
    ctrl = {e.name: e for e in schedule_from_dbc(bus="control")}
    assert {n for n, e in ctrl.items() if e.per_cycle} == {
        "MOTOR_CMD",
        "ENCODER",
        "MOTOR_CURRENT",
        "LOAD_CELL",
    }
    assert ctrl["FW_STATUS"].period_s == pytest.approx(0.01)
    assert ctrl["DAEMON_HEARTBEAT"].period_s == pytest.approx(0.1)
    assert ctrl["FW_HEARTBEAT"].period_s == pytest.approx(0.1)
    sim = {e.name for e in default_schedule("sim")}
    assert sim == {"SIM_TRUTH_A", "SIM_TRUTH_B", "SIM_DISPLAY"}


@pytest.mark.parametrize(("rate", "expected"), [(2000, 0.793), (1000, 0.403), (500, 0.208), (200, 0.091)])
def test_classic_1mbit_figures(rate, expected):
    load = bus_load(rate, 1_000_000)
    assert load.fraction == pytest.approx(expected, abs=5e-4)
    assert load.bits_per_s == pytest.approx(load.fraction * 1_000_000)
    assert sum(f.fraction for f in load.frames) == pytest.approx(load.fraction)


def test_2khz_classic_below_profile_limit():
    prof = load_profile()
    load = check_bus_load(2000, prof.can.bitrate, prof.can.fd, limit=prof.can.max_bus_load)
    assert load.fraction < 0.80 == DEFAULT_LIMIT
    # the sim channel is its own bus and also fits
    assert check_bus_load(2000, bus="sim").fraction < 0.80


def test_heavy_schedules_are_refused():
    # sim frames on the control bus
    with pytest.raises(BusLoadError, match="exceeds the limit of 80 %"):
        check_bus_load(2000, schedule=default_schedule("control") + default_schedule("sim"))
    # 8-byte sensor frames
    heavy = [ScheduleEntry(f"F{i}", 0x200 + i, 8, True) for i in range(4)]
    with pytest.raises(BusLoadError):
        check_bus_load(2000, schedule=heavy)
    # too fast a control rate for the default schedule
    with pytest.raises(BusLoadError, match="max control rate"):
        check_bus_load(4000)


def test_max_rate_and_fd():
    top = max_rate_hz()
    assert 2000 < top < 2200
    assert bus_load(top).fraction == pytest.approx(DEFAULT_LIMIT)
    fd = bus_load(2000, 1_000_000, fd=True, data_bitrate=5_000_000)
    assert fd.fraction < bus_load(2000).fraction
    assert all(f.data_bits > 0 for f in fd.frames)
