"""One lockstep fault-injection test per fault class (emulator + daemon on virtual buses, simulated time).

Each test injects one fault at a known cycle and checks: the flag is raised, the detection latency in
cycles (see ``faultlib``), the stop-level reaction in the detecting cycle (record ``tau_cmd_nm`` and the
MOTOR_CMD actually on the bus), that the daemon keeps cycling, the event on ``/safety`` in the MCAP log
and on the safety stream, and recovery after ``reset_faults()`` once the cause is gone.

The measured latencies are collected in ``TABLE``; the last test checks them against
the README's fault table (``ANKLEBOT_WRITE_FAULT_TABLE=1`` rewrites the table from this run).
"""

from __future__ import annotations

import errno
import math
import os
import threading
import time

import can
import orjson
import pytest
import zenoh
from helpers.faultlib import EXTRA_TABLE_PATHS, PROFILE, TABLE_PATH, TS, Measured, Rig, onset_cycle

from anklebot_hil.core.experiments import Experiment, Segment
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.record import COL
from anklebot_hil.core.trajectory import SineComponent
from anklebot_hil.io.streaming import Keys, Publisher, client_config, load_config
from anklebot_hil.io.streaming.session import free_loopback_port
from anklebot_hil.loop.daemon import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED
from anklebot_hil.safety import MASK, MASK_NAMES, STOP_MASK, SafetyConfig, Severity, Supervisor, mask_of
from anklebot_hil.safety.flags import BY_NAME

T0 = 0.5  # fault onset (s) in every emulator test
K0 = onset_cycle(T0)
MISS = SafetyConfig().missing_after_cycles  # *_MISSING: no new frame for more than this
TABLE: dict[str, Measured] = {}
_THRESH = Supervisor(PROFILE, TS).thresholds


def reaction(flag: str) -> str:
    return BY_NAME[flag].reaction.format(**_THRESH)


def severity(flag: str) -> str:
    return BY_NAME[flag].severity.name.lower()


def measure(
    rig: Rig,
    fault: str,
    injection: str,
    flag: str,
    k_onset: int,
    *,
    k_cond: int | None = None,
    max_latency: int = 2,
    note: str = "",
    on_wire: bool = True,
) -> int:
    """Check the flag's raise against the onset; returns the detecting cycle (and records the table row)."""
    k = rig.first_cycle_with(flag)
    assert k is not None, f"{flag} never raised"
    assert k >= k_onset, f"{flag} raised at {k} before the fault onset {k_onset}"
    k_cond = k_onset if k_cond is None else k_cond
    lat, lat_cond = k - k_onset, k - k_cond
    assert 0 <= lat_cond <= 2, (flag, lat_cond)
    assert lat <= max_latency, (flag, lat)
    if BY_NAME[flag].severity == Severity.STOP:
        rig.assert_stopped_in(k, on_wire=on_wire)
    TABLE[f"{fault}|{flag}"] = Measured(
        fault, injection, flag, severity(flag), reaction(flag), lat, lat_cond, note
    )
    return k


def check_reported(rig: Rig, flag: str, k: int) -> None:
    """After close(): the raise is in the MCAP /safety log and on the safety stream (same cycle)."""
    m = rig.logged_safety(flag, k)
    assert m is not None, f"{flag}@{k} not in the /safety log"
    assert m["t_s"] == pytest.approx(rig.row(k)[COL["t_s"]])
    s = rig.streamed_safety(flag, k)
    assert s is not None, f"{flag}@{k} not on the safety stream"
    if BY_NAME[flag].severity == Severity.STOP:  # ("latched" is the state at publish time, not at cycle k)
        assert m["severity_name"] == "stop" and s["severity"] == 3


def finish(rig: Rig, checks: list[tuple[str, int]]) -> None:
    assert rig.daemon.cycle_no == rig.k and not rig.exceptions  # kept cycling, nothing malformed sent
    rig.close()
    for flag, k in checks:
        check_reported(rig, flag, k)


# ------------------------------------------------------------------------------------- frame faults
def test_drop_encoder_frames(tmp_path):
    rig = Rig(tmp_path, [f"drop:encoder@{T0}+0.05"])
    rig.step(K0 + 150)
    inj = f"`drop:encoder@{T0}+0.05`"
    k_st = measure(rig, "drop frames", inj, "ENC_STALE", K0, note="second cycle without a new ENCODER")
    k_mi = measure(
        rig,
        "drop frames",
        inj,
        "ENC_MISSING",
        K0,
        k_cond=K0 + MISS,
        max_latency=MISS + 2,
        note=f"stale > {MISS} cycles",
    )
    k_gap = measure(rig, "drop frames", inj, "ENC_GAP", K0 + 100, note="seq jump when frames resume")
    assert rig.daemon.counters.lost["encoder"] == 100
    rig.recover("ENC_MISSING")
    finish(rig, [("ENC_STALE", k_st), ("ENC_MISSING", k_mi), ("ENC_GAP", k_gap)])


def test_delay_load_cell_frames(tmp_path):
    rig = Rig(tmp_path, [f"delay:load_cell@{T0}+0.05,ms=8"])
    rig.step(K0 + 150)
    inj = f"`delay:load_cell@{T0}+0.05,ms=8`"
    k_st = measure(rig, "delay frames", inj, "LC_STALE", K0)
    k_mi = measure(
        rig,
        "delay frames",
        inj,
        "LC_MISSING",
        K0,
        k_cond=K0 + MISS,
        max_latency=MISS + 2,
        note=f"16-cycle delay > {MISS}",
    )
    k_gap = measure(rig, "delay frames", inj, "LC_GAP", K0 + 100, note="late frames arrive out of order")
    rig.recover("LC_MISSING")
    finish(rig, [("LC_STALE", k_st), ("LC_MISSING", k_mi), ("LC_GAP", k_gap)])


def test_duplicate_frames_are_counted_not_flagged(tmp_path):
    """Duplicates (same seq) are idempotent: counted in FrameCounters.duplicates, no flag, no reaction."""
    rig = Rig(tmp_path, [f"duplicate:current@{T0}+0.05"])
    rig.step(K0 + 150)
    assert rig.daemon.counters.duplicates["current"] == 100
    assert not (rig.flags() & ~MASK["TORQUE_RATE"]).any()
    for k in (K0, K0 + 50, K0 + 149):
        rig.assert_running_in(k)
    TABLE["duplicate frames|-"] = Measured(
        "duplicate frames",
        f"`duplicate:current@{T0}+0.05`",
        "- (none)",
        "-",
        "counted in `FrameCounters.duplicates`; value unchanged",
        None,
        None,
        "no flag exists for duplicates",
    )
    finish(rig, [])


def test_wrong_dlc_is_malformed(tmp_path):
    rig = Rig(tmp_path, [f"dlc:encoder@{T0}+0.01"])
    rig.step(K0 + 60)
    inj = f"`dlc:encoder@{T0}+0.01`"
    k_mf = measure(rig, "wrong DLC", inj, "MALFORMED_FRAME", K0)
    k_mi = measure(rig, "wrong DLC", inj, "ENC_MISSING", K0, k_cond=K0 + MISS, max_latency=MISS + 2)
    assert rig.daemon.counters.malformed == 20 and rig.daemon.supervisor.malformed_total == 20
    rig.recover("ENC_MISSING")
    finish(rig, [("MALFORMED_FRAME", k_mf), ("ENC_MISSING", k_mi)])


def test_unknown_id_is_malformed_warning(tmp_path):
    rig = Rig(tmp_path, [f"unknown@{T0}+0.01,id=0x555"])
    rig.step(K0 + 60)
    k_mf = measure(rig, "unknown ID", f"`unknown@{T0}+0.01,id=0x555`", "MALFORMED_FRAME", K0)
    assert rig.daemon.counters.unknown == 20
    assert not (rig.flags() & STOP_MASK).any()
    rig.assert_running_in(K0)
    assert rig.first_cycle_with("MALFORMED_FRAME", K0 + 20) is None  # self-clearing
    finish(rig, [("MALFORMED_FRAME", k_mf)])


def test_bus_silence(tmp_path):
    rig = Rig(tmp_path, [f"silence@{T0}+0.1"])
    rig.step(K0 + 250)
    inj = f"`silence@{T0}+0.1`"
    ks = [
        ("ENC_STALE", measure(rig, "bus silence", inj, "ENC_STALE", K0)),
        (
            "CUR_MISSING",
            measure(rig, "bus silence", inj, "CUR_MISSING", K0, k_cond=K0 + MISS, max_latency=MISS + 2),
        ),
        (
            "ENC_MISSING",
            measure(rig, "bus silence", inj, "ENC_MISSING", K0, k_cond=K0 + MISS, max_latency=MISS + 2),
        ),
        (
            "LC_MISSING",
            measure(rig, "bus silence", inj, "LC_MISSING", K0, k_cond=K0 + MISS, max_latency=MISS + 2),
        ),
    ]
    last_status = max(k for k in range(K0) if rig.sensor("FW_STATUS", k))
    k_cond = last_status + rig.daemon.supervisor.config.fw_status_timeout_cycles + 1
    ks.append(
        (
            "FW_STATUS_LOST",
            measure(
                rig,
                "bus silence",
                inj,
                "FW_STATUS_LOST",
                K0,
                k_cond=k_cond,
                max_latency=k_cond - K0,
                note=f"timeout 100 cycles after the last FW_STATUS (cycle {last_status})",
            ),
        )
    )
    rig.recover("FW_STATUS_LOST")
    finish(rig, ks)


# ------------------------------------------------------------------------------------- sensor values
def test_stuck_encoder_jump(tmp_path):
    rig = Rig(tmp_path, [f"stuck:encoder@{T0}+0.05,value=0.3"])
    rig.step(K0 + 200)
    inj = f"`stuck:encoder@{T0}+0.05,value=0.3`"
    k_v = measure(rig, "stuck sensor", inj, "VELOCITY", K0, note="the jump to the stuck value")
    k_o = measure(rig, "stuck sensor", inj, "OVERSPEED", K0, note="50 Hz velocity filter")
    rig.step(200)
    rig.recover("OVERSPEED")
    finish(rig, [("VELOCITY", k_v), ("OVERSPEED", k_o)])


FROZEN = {  # sensor -> (flag, record column that must stay bit-identical, experiment, onset s)
    "encoder": ("ENC_FROZEN", "theta_rad", 2, 2.0),  # mid-stride in the gait protocol: the joint is driven
    "current": ("CUR_FROZEN", "tau_r_nm", 1, T0),
    "load_cell": ("LC_FROZEN", "tau_lc_nm", 1, T0),
}


@pytest.mark.parametrize("sensor", list(FROZEN))
def test_frozen_sensor_with_live_sequence(tmp_path, sensor):
    """A value frozen while its frame counter keeps running (no gap, no stale frame): stop-level, latched,
    within the documented bound (safety/plausibility.py); reset refused while frozen, recovery after."""
    flag, col, exp, t0 = FROZEN[sensor]
    k0 = onset_cycle(t0)
    spec = f"freeze:{sensor}@{t0:g}+0.3"
    rig = Rig(tmp_path, [spec], experiment=exp)
    rig.step(k0 + 300)
    seq = {"encoder": "seq_enc", "current": "seq_cur", "load_cell": "seq_lc"}[sensor]
    seqs = [rig.row(k)[COL[seq]] for k in range(k0, k0 + 300)]
    assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:], strict=False))  # live counter
    gap_stale = mask_of(*(f"{p}_{w}" for p in ("ENC", "CUR", "LC") for w in ("GAP", "STALE", "MISSING")))
    assert not (rig.flags()[k0 : k0 + 300] & gap_stale).any()
    k_det = rig.first_cycle_with(flag)
    assert k_det is not None, f"{flag} never raised"
    frozen = {rig.row(k)[COL[col]] for k in range(k0, k_det + 1)}
    assert len(frozen) == 1, frozen  # the daemon saw one value from the onset to the detection
    cfg = rig.daemon.supervisor.config
    inj = f"`{spec}`" + (f" (experiment {exp})" if exp != 1 else "")
    if sensor == "encoder":
        # onset of the evidence: the first frozen frame from which |tau_r + tau_lc| stayed beyond the bound
        # until detection; the count bound then holds frozen_encoder_frames frames later
        bound = rig.daemon.supervisor.frozen.torque_bound_nm
        k_ev = k_det
        while (
            k_ev > k0 + 1
            and abs(rig.row(k_ev - 1)[COL["tau_r_nm"]] + rig.row(k_ev - 1)[COL["tau_lc_nm"]]) > bound
        ):
            k_ev -= 1
        n = cfg.frozen_encoder_frames
        true_move = abs(rig.row(k_det)[COL["true_theta_rad"]] - frozen.pop())
        assert true_move > 2 * math.pi / 65536  # the joint really left the frozen count
        note = (
            f"{n} repeated counts with |tau_r + tau_lc| > {bound:.2f} N m; true angle off by "
            f"{true_move:.3f} rad at detection (torque-balance rule; a joint creeping within the "
            "friction band: the motor-encoder cross-check, 0.0102 rad)"
        )
        k = measure(
            rig, "frozen sensor, live seq", inj, flag, k0, k_cond=k_ev + n - 1, max_latency=100, note=note
        )
    else:
        n = cfg.frozen_identical_frames
        k = measure(
            rig,
            "frozen sensor, live seq",
            inj,
            flag,
            k0,
            k_cond=k0 + n - 2,
            max_latency=n,
            note=f"{n} bit-identical frames (the first is the last healthy one before the onset)",
        )
    # latched: still stopped while frozen, and a reset is refused while the value stays frozen
    for kk in range(k, k0 + 300):
        rig.assert_stopped_in(kk)
    ok, why = rig.daemon.reset_faults()
    if (
        sensor == "load_cell"
    ):  # (current: the drive is off now; encoder: no torque evidence with the motor off)
        assert not ok and flag in why
    rig.step(k0 + 620 - rig.k)  # the freeze ends at k0 + 600
    rig.recover(flag)
    finish(rig, [(flag, k)])


def test_noise_burst_on_load_cell(tmp_path):
    rig = Rig(tmp_path, [f"noise:load_cell@{T0}+0.05,sigma=60"])
    rig.step(K0 + 150)
    lim = _THRESH["lc_overload"]
    k_vis = next(k for k in range(K0, K0 + 100) if abs(rig.sensor("LOAD_CELL", k)[0]["force_n"]) > lim)
    k_o = measure(
        rig,
        "noise burst",
        f"`noise:load_cell@{T0}+0.05,sigma=60`",
        "LC_OVERLOAD",
        k_vis,
        note=f"onset = first frame with |F| > {lim:g} N",
    )
    rig.recover("LC_OVERLOAD")
    finish(rig, [("LC_OVERLOAD", k_o)])


def test_out_of_range_current_is_malformed(tmp_path):
    rig = Rig(tmp_path, [f"range:current@{T0}+0.01"])
    rig.step(K0 + 60)
    inj = f"`range:current@{T0}+0.01`"
    k_mf = measure(rig, "out-of-range value", inj, "MALFORMED_FRAME", K0, note="DBC range check (RANGE)")
    k_mi = measure(rig, "out-of-range value", inj, "CUR_MISSING", K0, k_cond=K0 + MISS, max_latency=MISS + 2)
    rig.recover("CUR_MISSING")
    finish(rig, [("MALFORMED_FRAME", k_mf), ("CUR_MISSING", k_mi)])


def test_out_of_range_encoder_is_beyond_hard_range(tmp_path):
    rig = Rig(tmp_path, [f"range:encoder@{T0}+0.01"])
    rig.step(K0 + 60)
    k_h = measure(
        rig,
        "out-of-range value",
        f"`range:encoder@{T0}+0.01`",
        "ANGLE_HARD",
        K0,
        note="+32767 counts (~ +pi rad) is valid on the wire",
    )
    rig.step(300)
    rig.recover("ANGLE_HARD")
    finish(rig, [("ANGLE_HARD", k_h)])


def test_load_cell_saturation_and_overload(tmp_path):
    """Saturation (at the cell's range, what a healthy cell reports when overloaded) is a limit: torque
    capped to the cell's rating. A reading beyond ``overload_fraction`` x range is a sensor fault: stop."""
    sat_v = _THRESH["lc_range"] + 1.0  # >= range, below the overload threshold
    ovl_v = _THRESH["lc_overload"] + 5.0
    assert sat_v < _THRESH["lc_overload"]
    sat, ovl = (
        f"stuck:load_cell@{T0}+0.02,value={sat_v:g}",
        f"stuck:load_cell@{T0 + 0.2}+0.02,value={ovl_v:g}",
    )
    rig = Rig(tmp_path, [sat, ovl])
    rig.step(K0 + 100)
    k_s = measure(
        rig, "load-cell saturation", f"`{sat}`", "LC_SATURATED", K0, note="saturation bit on the wire"
    )
    assert rig.first_cycle_with("LC_OVERLOAD", 0) is None
    for k in range(K0, K0 + 40):
        r = rig.row(k)
        assert r[COL["motor_enabled"]] == 1.0 and abs(r[COL["tau_cmd_nm"]]) <= _THRESH["lc_tau"] + 1e-9
    assert rig.first_cycle_with("LC_SATURATED", K0 + 40) is None  # self-clearing
    rig.assert_running_in(K0 + 99)
    k1 = onset_cycle(T0 + 0.2)
    rig.step(k1 + 100 - rig.k)
    k_o = measure(
        rig, "load-cell overload", f"`{ovl}`", "LC_OVERLOAD", k1, note=f"beyond {_THRESH['lc_overload']:g} N"
    )
    rig.recover("LC_OVERLOAD")
    finish(rig, [("LC_SATURATED", k_s), ("LC_OVERLOAD", k_o)])


def test_joint_beyond_soft_range_then_hard_range(tmp_path):
    """Soft: a cooperating patient pushes past the soft limit (ref 0.5 rad), the robot may only push back.
    Hard: encoder stuck beyond the hard stop."""
    exp = Experiment(
        98,
        "beyond soft range",
        (SineComponent(0.5, 0.0, math.pi / 2),),
        30.0,
        (Segment(0.0, Mode.COOPERATIVE, 15.0, 5.0),),
    )
    rig = Rig(tmp_path, [], experiment=exp, daemon_kwargs={"ramp_s": 1.0})
    soft = _THRESH["soft_max"]
    rig.step(2200)
    k_vis = next(k for k in range(2200) if rig.row(k)[COL["theta_rad"]] > soft)
    enc = rig.sensor("ENCODER", k_vis)[0]["angle_counts"] * 2 * math.pi / 65536
    assert enc > soft  # the encoder frame of that tick
    k_s = measure(
        rig,
        "joint beyond soft range",
        "cooperative patient, reference 0.5 rad",
        "ANGLE_SOFT",
        k_vis,
        note="onset = first ENCODER frame beyond 0.45 rad",
    )
    for k in range(k_s, 2200):
        r = rig.row(k)
        if int(r[COL["flags"]]) & MASK["ANGLE_SOFT"]:
            assert r[COL["tau_cmd_nm"]] <= 0.0 and r[COL["motor_enabled"]] == 1.0  # only toward the centre
    # recovery (limit-level: self-clearing): the reference goes back to 0, the cooperating patient follows
    back = Experiment(
        97, "back", (SineComponent(0.0, 0.0, 0.0),), 30.0, (Segment(0.0, Mode.COOPERATIVE, 15.0, 5.0),)
    )
    assert rig.daemon.start_experiment(back)[0]
    n = rig.cycles_until(lambda: not int(rig.row(rig.k - 1)[COL["flags"]]) & MASK["ANGLE_SOFT"], 1000)
    assert n < 1000
    rig.assert_running_in(rig.k - 1)  # cleared with the restoring torque on
    # hard range: encoder stuck at 0.6 rad (> 0.55)
    rig2 = Rig(tmp_path / "hard", [f"stuck:encoder@{T0}+0.02,value=0.6"])
    rig2.step(K0 + 60)
    k_h = measure(rig2, "joint beyond hard range", f"`stuck:encoder@{T0}+0.02,value=0.6`", "ANGLE_HARD", K0)
    rig2.step(300)
    rig2.recover("ANGLE_HARD")
    finish(rig2, [("ANGLE_HARD", k_h)])
    finish(rig, [("ANGLE_SOFT", k_s)])


# ------------------------------------------------------------------------------------- firmware events
def test_estop_press(tmp_path):
    rig = Rig(tmp_path, [f"estop@{T0}+0.05"])
    rig.step(K0 + 150)
    inj = f"`estop@{T0}+0.05`"
    k_e = measure(rig, "E-stop press", inj, "FW_ESTOP", K0)
    k_f = measure(rig, "E-stop press", inj, "FW_FAULT", K0, note="ESTOP bit in the fault word")
    assert rig.fw.fault_word  # still latched in the firmware until MOTOR_CMD.reset_faults
    rig.recover("FW_FAULT")
    rig.step(2)  # the firmware applies the enabling MOTOR_CMD at its next tick
    assert rig.fw.fault_word == 0 and rig.fw.enabled
    finish(rig, [("FW_ESTOP", k_e), ("FW_FAULT", k_f)])


def test_firmware_reboot(tmp_path):
    rig = Rig(tmp_path, [f"reboot@{T0}+0.1"])
    rig.step(K0 + 300)
    inj = f"`reboot@{T0}+0.1`"
    k_back = K0 + 200  # first tick after the reboot: REBOOT latched, uptime restarted
    assert rig.sensor("FW_STATUS", k_back) and not rig.sensor("FW_STATUS", k_back - 1)
    k_m = measure(
        rig,
        "firmware reboot",
        inj,
        "ENC_MISSING",
        K0,
        k_cond=K0 + MISS,
        max_latency=MISS + 2,
        note="MCU silent",
    )
    k_r = measure(rig, "firmware reboot", inj, "FW_REBOOT", k_back, note="onset = first FW_STATUS after boot")
    rig.recover("FW_REBOOT")
    finish(rig, [("ENC_MISSING", k_m), ("FW_REBOOT", k_r)])


def test_firmware_fault_deferred_reset(tmp_path):
    rig = Rig(tmp_path, [f"fwfault:overtemp@{T0}+0.05"])
    rig.step(K0 + 40)
    k_f = measure(
        rig,
        "firmware fault",
        f"`fwfault:overtemp@{T0}+0.05`",
        "FW_FAULT",
        K0,
        note="reset deferred until the firmware clears it",
    )
    ok, why = rig.daemon.reset_faults()  # cause still present in the firmware: accepted, deferred
    assert ok and "firmware-latched" in why
    rig.step(40)
    assert rig.row(rig.k - 1)[COL["motor_enabled"]] == 0.0
    rig.step(K0 + 120 - rig.k)
    rig.recover("FW_FAULT")
    finish(rig, [("FW_FAULT", k_f)])


# ------------------------------------------------------------------------------------- daemon side
def _failing_send(rig: Rig, window: range, exc: Exception) -> None:
    bus = rig.daemon.bus
    real = bus.send

    def send(msg, timeout=None):  # noqa: ANN001, ANN202
        if rig.k in window:
            raise exc
        return real(msg, timeout)

    bus.send = send


@pytest.mark.parametrize("queue_full", [False, True], ids=["CanError", "ENOBUFS"])
def test_daemon_send_failures(tmp_path, queue_full):
    rig = Rig(tmp_path, [])
    n_stop = rig.daemon.supervisor.config.send_fail_stop_cycles
    win = range(K0, K0 + n_stop + 5)
    if queue_full:
        exc = can.CanOperationError("injected: No buffer space available", error_code=errno.ENOBUFS)
        fault, flag, what = "daemon tx queue full", "CAN_TX_QUEUE_FULL", "ENOBUFS"
    else:
        exc = can.CanError("injected: tx failed")
        fault, flag, what = "daemon send failure", "CAN_SEND_FAIL", "`can.CanError`"
    _failing_send(rig, win, exc)
    rig.step(K0 + 60)
    inj = f"daemon `bus.send` raises {what} for {len(win)} cycles"
    k_f = measure(rig, fault, inj, flag, K0, note="the send follows evaluate(): seen next cycle")
    note = f"{n_stop} consecutive failing cycles; the stop reaches the bus after the window"
    if queue_full:
        note = "ENOBUFS counts as a failed send (daemon fix); " + note
    k_l = measure(
        rig,
        fault,
        inj,
        "CAN_TX_LOST",
        K0,
        k_cond=K0 + n_stop - 1,
        max_latency=n_stop,
        note=note,
        on_wire=False,
    )
    assert not any(k in rig.cmds for k in win)  # nothing reached the bus in the window
    # the first MOTOR_CMD that gets through after the window carries the stop
    assert rig.cmds[win.stop]["enable"] == 0 and rig.cmds[win.stop]["torque_setpoint_nm"] == 0.0
    assert not rig.fw.watchdog_tripped  # window < 20 ms firmware watchdog
    rig.recover("CAN_TX_LOST")
    finish(rig, [(flag, k_f), ("CAN_TX_LOST", k_l)])


def test_can_error_frames_and_bus_off(tmp_path):
    rig = Rig(tmp_path, [])

    # Error frames are the local controller's reports (SocketCAN CAN_RAW_ERR_FILTER), not bus traffic the
    # firmware MCU would see: put them into the daemon's receive queue only.
    def err(error_class: int) -> can.Message:
        return can.Message(arbitration_id=error_class, is_error_frame=True, data=bytes(8))

    def before(k: int) -> None:
        if k == K0:
            rig.d_bus.queue.put_nowait(err(0x004))  # CAN_ERR_CRTL
        elif k == K0 + 20:
            rig.d_bus.queue.put_nowait(err(CAN_ERR_BUSOFF))
        elif k == K0 + 40:
            rig.d_bus.queue.put_nowait(err(CAN_ERR_RESTARTED))

    rig.step(K0 + 60, before=before)
    k_e = measure(rig, "CAN error frames", "SocketCAN error frame (CAN_ERR_CRTL)", "CAN_ERROR_FRAME", K0)
    k_b = measure(rig, "CAN bus-off", "SocketCAN error frame CAN_ERR_BUSOFF", "CAN_BUS_OFF", K0 + 20)
    rig.recover("CAN_BUS_OFF")  # after CAN_ERR_RESTARTED
    finish(rig, [("CAN_ERROR_FRAME", k_e), ("CAN_BUS_OFF", k_b)])


def test_observer_nan_and_divergence(tmp_path):
    rig = Rig(tmp_path, [])
    obs = rig.daemon.observers[1]  # KF (interaction)
    real = obs.update
    k_div = K0 + 100

    def update(*a):  # noqa: ANN002, ANN202
        v = real(*a)
        k = rig.k
        return math.nan if K0 <= k < K0 + 20 else (1e3 if k_div <= k < k_div + 20 else v)

    obs.update = update
    rig.step(K0 + 200)
    k_n = measure(rig, "observer NaN", "KF estimate returns NaN for 20 cycles", "OBS_NONFINITE", K0)
    k_d = measure(rig, "observer NaN", "KF estimate returns 1e3 N m for 20 cycles", "OBS_DIVERGED", k_div)
    for k in (K0, K0 + 10, k_div):
        rig.assert_running_in(k)  # warn only: the estimates are not in the torque path
    assert rig.first_cycle_with("OBS_NONFINITE", K0 + 20) is None
    assert rig.first_cycle_with("OBS_DIVERGED", k_div + 20) is None
    finish(rig, [("OBS_NONFINITE", k_n), ("OBS_DIVERGED", k_d)])


def test_loop_overrun_streak(tmp_path):
    rig = Rig(tmp_path, [])
    tm = rig.daemon.timing
    n_stop = rig.daemon.supervisor.config.overrun_stop_cycles
    win = range(K0, K0 + n_stop + 2)

    def before(k: int) -> None:
        tm.realtime = k in win  # lockstep has no deadlines: emulate late cycles (1.5 periods each)

    rig.step(K0 + n_stop + 30, before=before, lateness_of=lambda k: 1.5 * TS if k in win else 0.0)
    inj = f"cycle(t, lateness=1.5 Ts) for {len(win)} cycles"
    k_o = measure(
        rig, "loop overrun", inj, "LOOP_OVERRUN", K0, note="the overrun of cycle k is known after it"
    )
    k_s = measure(
        rig, "loop overrun", inj, "OVERRUN_STREAK", K0, k_cond=K0 + n_stop - 1, max_latency=n_stop,
        note=f"streak >= {n_stop}",
    )  # fmt: skip
    rig.recover("OVERRUN_STREAK")
    finish(rig, [("LOOP_OVERRUN", k_o), ("OVERRUN_STREAK", k_s)])


def test_clock_jump_and_backwards(tmp_path):
    rig = Rig(tmp_path, [])
    k_b = K0 + 400
    bound = rig.daemon.supervisor.config.clock_jump_periods
    jump = int(bound) + 5  # periods: the host stalled, the firmware kept ticking

    def t_of(k: int) -> float:
        if k < K0:
            return k * TS
        if k < k_b:
            return (k + jump - 1) * TS
        return (k + jump - 1 - 3) * TS  # at k_b: 2 periods backwards

    ticks = lambda k: jump if k == K0 else 1  # noqa: E731
    rig.step(K0 + 50, t_of=t_of, fw_ticks_of=ticks)
    inj = f"cycle() times jump by {jump} periods"
    k_j = measure(rig, "clock jump", inj, "CLOCK_JUMP", K0, note=f"bound {bound:g} periods")
    wd_ticks = rig.fw.watchdog_ticks  # a stall longer than the firmware watchdog also trips it
    assert rig.fw.counters.get("watchdog_trips_cmd", 0) == (1 if jump > wd_ticks else 0)
    rig.recover("CLOCK_JUMP", t_of=t_of)
    rig.step(k_b + 50 - rig.k, t_of=t_of)
    k_bb = measure(rig, "clock backwards", "cycle() time goes back 2 periods", "CLOCK_BACKWARDS", k_b)
    rig.recover("CLOCK_BACKWARDS", max_cycles=200, t_of=t_of)
    finish(rig, [("CLOCK_JUMP", k_j), ("CLOCK_BACKWARDS", k_bb)])


# ------------------------------------------------------------------------------------- a real Zenoh stream


def test_estop_on_a_real_zenoh_safety_stream(tmp_path):
    """Representative class on a real Publisher (loopback, multicast scouting off, free tcp port)."""
    port = free_loopback_port()
    got: list[dict] = []
    lock = threading.Lock()
    rig = Rig(
        tmp_path,
        [f"estop@{T0}+0.05"],
        publisher=lambda ring, r: Publisher(
            ring,
            "faultzenoh",
            config=load_config(listen=[f"tcp/127.0.0.1:{port}"]),
            flag_names=MASK_NAMES,
            latched=lambda: bool(r.daemon.supervisor.latched),
        ),
    )
    pub = rig.pub.start()
    sub_sess = zenoh.open(client_config(f"tcp/127.0.0.1:{port}"))

    def cb(sample: zenoh.Sample) -> None:
        with lock:
            got.append(orjson.loads(sample.payload.to_bytes()))

    sub = sub_sess.declare_subscriber(Keys("faultzenoh").safety, cb)
    try:
        deadline = time.monotonic() + 5
        while not pub._pubs["safety"].matching_status.matching:
            assert time.monotonic() < deadline, "subscriber never matched"
            time.sleep(0.01)
        rig.step(K0 + 100)
        k = rig.first_cycle_with("FW_ESTOP")
        assert k == K0
        rig.assert_stopped_in(k)
        deadline = time.monotonic() + 5
        hit = None
        while hit is None and time.monotonic() < deadline:
            with lock:
                hit = next((m for m in got if m["cycle"] == k and "FW_ESTOP" in m["active"]), None)
            time.sleep(0.01)
        assert hit is not None, got[-3:]
        assert hit["severity_name"] == "stop" and hit["latched"] is True and hit["reason"] == "change"
        rig.recover("FW_FAULT")
        time.sleep(0.25)  # at least one periodic (10 Hz) message after recovery
        with lock:
            assert any(m["reason"] == "periodic" for m in got)
            assert got[-1]["severity"] < 3
    finally:
        sub.undeclare()
        sub_sess.close()
        rig.close()  # closes the publisher
    assert rig.logged_safety("FW_ESTOP", k) is not None


# ------------------------------------------------------------------------------------- the README table
HEADER = (
    "| fault class | injection | flag | severity | reaction | detection latency from onset (cycles) "
    "| after the condition's bound (cycles) | notes |\n|---|---|---|---|---|---|---|---|"
)
BEGIN, END = (
    "<!-- fault-table:begin (generated by tests/safety/test_faults_lockstep.py) -->",
    "<!-- fault-table:end -->",
)


def _fmt(v: int | None) -> str:
    return "-" if v is None else str(v)


def render_table(rows: list[Measured]) -> str:
    lines = [HEADER]
    for m in rows:
        flag = m.flag if m.flag.startswith("-") else f"`{m.flag}`"
        cells = (
            m.fault,
            m.injection,
            flag,
            m.severity,
            m.reaction,
            _fmt(m.latency),
            _fmt(m.latency_cond),
            m.note,
        )
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines)


def test_zz_readme_table_matches_measurements():
    if not TABLE:
        pytest.skip("no fault test ran in this session")
    order = list(TABLE.values())
    table = render_table(order)
    text = TABLE_PATH.read_text() if TABLE_PATH.exists() else ""
    if os.environ.get("ANKLEBOT_WRITE_FAULT_TABLE") == "1":
        if BEGIN in text and END in text:
            head, rest = text.split(BEGIN, 1)
            text = head + BEGIN + "\n" + table + "\n" + END + rest.split(END, 1)[1]
        else:
            text = text + f"\n{BEGIN}\n{table}\n{END}\n"
        TABLE_PATH.write_text(text)
    documented = text.split(BEGIN, 1)[1].split(END, 1)[0] if BEGIN in text else ""
    doc_rows = set(documented.strip().splitlines()[2:])
    for extra, classes in EXTRA_TABLE_PATHS.items():  # rows documented on a docs/ page (same generator)
        more = extra.read_text() if extra.exists() else ""
        if os.environ.get("ANKLEBOT_WRITE_FAULT_TABLE") == "1" and BEGIN in more and END in more:
            sub = render_table([m for m in order if m.fault in classes])
            head, rest = more.split(BEGIN, 1)
            more = head + BEGIN + "\n" + sub + "\n" + END + rest.split(END, 1)[1]
            extra.write_text(more)
        if BEGIN in more:
            doc_rows |= set(more.split(BEGIN, 1)[1].split(END, 1)[0].strip().splitlines()[2:])
    for line in table.splitlines()[2:]:
        assert line in doc_rows, (
            f"README.md fault table is out of date (rerun with ANKLEBOT_WRITE_FAULT_TABLE=1):\n{line}"
        )
