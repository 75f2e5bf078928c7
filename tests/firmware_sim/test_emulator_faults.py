"""Fault plan: spec parsing, round trip, activity windows and indexing."""

from __future__ import annotations

import math

import pytest

from firmware_sim.faults import Fault, FaultPlan, FaultSpecError


def test_parse_examples_and_round_trip() -> None:
    f = Fault.parse("drop:encoder@2.0+0.5")
    assert (f.kind, f.target, f.start_s, f.duration_s, f.params["p"]) == ("drop", "encoder", 2.0, 0.5, 1.0)
    assert f.active(2.0) and f.active(2.4999) and not f.active(2.5) and not f.active(1.99)
    g = Fault.parse(" noise:load_cell@3+1, sigma=2.5 ")
    assert g.params["sigma"] == 2.5 and g.spec() == "noise:load_cell@3+1,sigma=2.5"
    assert Fault.parse(g.spec()) == g
    u = Fault.parse("unknown@1+0.1,id=0x123,dlc=3")
    assert u.params["id"] == 0x123 and u.params["dlc"] == 3
    assert math.isinf(Fault.parse("silence@4").duration_s)
    assert Fault.parse("reboot@4").duration_s == 0.2
    assert Fault("stuck", 1.0, 2.0, "encoder", value=0.3).spec() == "stuck:encoder@1+2,value=0.3"


@pytest.mark.parametrize(
    "spec",
    [
        "drop:enc@1+1",
        "explode:encoder@1",
        "drop:encoder",
        "drop:encoder@x+1",
        "drop:encoder@1+1,q=3",
        "drop:encoder@1+1,p=2",
        "estop:encoder@1",
        "noise:encoder@1+1,sigma",
        "drop:encoder@-1+1",
    ],
)
def test_bad_specs_are_rejected_with_the_spec_named(spec: str) -> None:
    with pytest.raises(FaultSpecError) as exc:
        Fault.parse(spec)
    assert spec.split(",")[0].split("@")[0] in str(exc.value) or "@" not in spec


def test_plan_active_sets_change_only_at_boundaries() -> None:
    plan = FaultPlan.parse("drop:sensors@1+1,p=0.5; estop@1.5+0.2;delay:load_cell@0+3,ms=2", seed=1)
    assert len(plan) == 3
    a0 = plan.at(0.1)
    assert a0.delay_tx == {"LOAD_CELL": 0.002} and not a0.drop_tx and not a0.estop
    assert plan.at(0.9) is a0  # cached between boundaries
    a1 = plan.at(1.6)
    assert a1.estop and a1.drop_tx == {"ENCODER": 0.5, "MOTOR_CURRENT": 0.5, "LOAD_CELL": 0.5}
    assert not plan.at(5.0)
    assert FaultPlan.parse(["drop:cmd@0+1", "fwfault:overtemp@0"]).at(0.5).drop_rx == {"MOTOR_CMD": 1.0}
    assert FaultPlan.parse("fwfault:overtemp@0").at(0.5).fw_bits == ("overtemp",)


def test_plan_random_stream_is_seeded() -> None:
    a, b, c = FaultPlan(seed=3), FaultPlan(seed=3), FaultPlan(seed=4)
    xa = [a.uniform() for _ in range(2000)]
    assert xa == [b.uniform() for _ in range(2000)] != [c.uniform() for _ in range(2000)]
    assert all(0.0 <= x < 1.0 for x in xa)
