"""The engine's failure accounting (issue #40): a task that raises is tried twice, then returned as a
:class:`TaskFailure` naming it, beside the other tasks' results (nothing dropped)."""

from __future__ import annotations

from pathlib import Path

from anklebot_hil.app.engine import Engine, TaskFailure


def test_a_task_failing_twice_is_named_and_the_others_are_kept(tmp_path: Path) -> None:
    tries = tmp_path / "tries.txt"
    # a lambda: pickled by value, so the spawned workers need not import this test module
    flaky = lambda path, x: (open(path, "a").write(f"{x}\n"), 10 // x)[1]  # noqa: E731, SIM115
    with Engine(None, 1) as engine:
        got = engine.run(flaky, [(str(tries), 5), (str(tries), 0), (str(tries), 2)], ["a", "bad", "c"])
    assert got[0] == 2 and got[2] == 5
    assert isinstance(got[1], TaskFailure) and got[1].key == "bad"
    assert got[1].error.startswith("ZeroDivisionError")
    assert sorted(tries.read_text().split()) == ["0", "0", "2", "5"]  # the failing one ran twice
