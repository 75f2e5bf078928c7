"""``python -m firmware_sim`` command line (typer), on a python-can virtual bus."""

from __future__ import annotations

import json
import uuid

from typer.testing import CliRunner

from firmware_sim.__main__ import app


def test_cli_runs_for_duration_and_reports_counters() -> None:
    ch = f"cli-{uuid.uuid4().hex}"
    args = ["--interface", "virtual", "--channel", ch]
    args += ["--sim-interface", "virtual", "--sim-channel", ch + "s"]
    args += ["--user", "2", "--rate", "1000", "--seed", "3", "--duration", "0.1", "--spin-us", "0"]
    args += ["--fault", "drop:encoder@0+1", "--fault", "estop@0.02+0.01"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    stats = json.loads(res.output.strip().splitlines()[-1])
    assert stats["faults"] == ["drop:encoder@0+1", "estop@0.02+0.01"]
    assert stats["ticks"] > 0 and stats["counters"]["fault_drop_tx_ENCODER"] == stats["ticks"]


def test_cli_rejects_bad_fault_spec() -> None:
    res = CliRunner().invoke(app, ["--interface", "virtual", "--channel", "x", "--fault", "drop:nope@1"])
    assert res.exit_code == 2
    assert "bad --fault" in res.output


def test_cli_rejects_a_negative_seed_in_one_line() -> None:
    res = CliRunner().invoke(app, ["--interface", "virtual", "--channel", "x", "--seed", "-1"])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert res.output.strip() == "command line: --seed: -1: must be an integer >= 0 (a numpy seed)"
