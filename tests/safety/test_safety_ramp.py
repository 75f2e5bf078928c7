"""Shutdown ramp: linear fade to zero over ramp_s, then disabled; works through the supervisor."""

from __future__ import annotations

import pytest

from anklebot_hil.device.profile import load_profile
from anklebot_hil.safety import SafetyConfig, ShutdownRamp, Supervisor, ramp_factor
from anklebot_hil.safety.config import MAX_STOP_CYCLES

TS = 0.0005


def test_ramp_factor() -> None:
    assert ramp_factor(-1.0, 0.5) == 1.0
    assert ramp_factor(0.0, 0.5) == 1.0
    assert ramp_factor(0.25, 0.5) == pytest.approx(0.5)
    assert ramp_factor(0.5, 0.5) == 0.0
    assert ramp_factor(9.0, 0.5) == 0.0
    assert ramp_factor(0.1, 0.0) == 0.0


def test_idle_passes_through_then_fades_linearly_and_disables_at_ramp_s() -> None:
    ramp = ShutdownRamp(TS, 0.5)
    assert ramp.step(4.0) == 4.0 and ramp.motor_enable and not ramp.active
    ramp.start()
    outs = []
    while not ramp.done:
        outs.append(ramp.step(4.0))
        assert len(outs) <= 1000
    assert len(outs) == 1000  # 0.5 s at 2 kHz: the 1000th cycle sends 0 and disables
    assert outs[0] == pytest.approx(4.0 * (1 - 1 / 1000))
    assert outs[499] == pytest.approx(2.0)
    assert outs[-1] == 0.0 and not ramp.motor_enable
    assert all(a >= b for a, b in zip(outs, outs[1:], strict=False))
    assert ramp.step(4.0) == 0.0 and not ramp.motor_enable  # stays done


def test_start_is_idempotent_and_abort_is_immediate() -> None:
    ramp = ShutdownRamp(TS, 0.01)  # 20 cycles
    ramp.start()
    for _ in range(10):
        ramp.step(1.0)
    ramp.start()  # second SIGTERM: does not restart the fade
    assert ramp.step(1.0) == pytest.approx(1.0 - 11 / 20)
    ramp.abort()
    assert ramp.done and ramp.step(1.0) == 0.0 and not ramp.motor_enable


def test_zero_ramp_time_stops_at_once() -> None:
    ramp = ShutdownRamp(TS, 0.0)
    ramp.start()
    assert ramp.step(3.0) == 0.0 and ramp.done and not ramp.motor_enable


def test_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError):
        ShutdownRamp(0.0, 0.5)
    with pytest.raises(ValueError):
        ShutdownRamp(TS, -0.1)


def test_ramp_through_supervisor_and_stop_still_overrides() -> None:
    # constant synthetic sensor values would be frozen sensors (safety/plausibility.py): that check off
    n = MAX_STOP_CYCLES  # the largest allowed: more frames than this test runs
    cfg = SafetyConfig(shutdown_ramp_s=0.01, frozen_identical_frames=n, frozen_encoder_frames=n)
    sup = Supervisor(load_profile(), TS, cfg)
    ramp = ShutdownRamp(TS, cfg.shutdown_ramp_s)
    inp = sup.new_input()
    inp.tau_requested = 3.0
    for _ in range(5):
        d = sup.evaluate(inp)
        inp.tau_previous = d.tau_out
    assert d.tau_out == 3.0
    ramp.start()
    sent = []
    while not ramp.done:
        inp.tau_requested = ramp.step(3.0)
        d = sup.evaluate(inp)
        inp.tau_previous = d.tau_out
        sent.append((d.tau_out, d.motor_enable and ramp.motor_enable))
    assert len(sent) == 20
    assert sent[-1] == (0.0, False)
    assert all(en for _, en in sent[:-1])
    # an E-stop during a ramp still zeroes and disables at once
    ramp2 = ShutdownRamp(TS, 0.01)
    ramp2.start()
    inp.tau_requested = ramp2.step(3.0)
    inp.fw_estop = True
    d = sup.evaluate(inp)
    assert d.tau_out == 0.0 and not d.motor_enable
