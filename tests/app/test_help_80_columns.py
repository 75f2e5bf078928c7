"""Every command's ``--help`` is readable at 80 columns: nothing cut, no ``<list[str]>`` (issue #39)."""

from __future__ import annotations

import re

import pytest
import typer.main
from typer.testing import CliRunner

from anklebot_hil.app.cli import app


def _commands(cmd: object, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every leaf command's path (a group has ``commands``)."""
    if hasattr(cmd, "commands"):
        return [p for name, sub in sorted(cmd.commands.items()) for p in _commands(sub, (*path, name))]
    return [path]


COMMANDS = _commands(typer.main.get_command(app))


def test_every_command_is_covered():
    assert {"demo", "run", "study", "analyze", "replay", "export"} <= {c[0] for c in COMMANDS}
    assert ("identify", "all") in COMMANDS


@pytest.mark.parametrize("path", COMMANDS, ids=[" ".join(c) for c in COMMANDS])
def test_help_at_80_columns(path: tuple[str, ...]):
    res = CliRunner(env={"COLUMNS": "80", "TERMINAL_WIDTH": "80"}).invoke(
        app, [*path, "--help"], terminal_width=80
    )
    assert res.exit_code == 0, res.output
    text = res.output
    assert max(len(line) for line in text.splitlines()) <= 80
    assert "…" not in text  # nothing cut (a default, an option name, a description)
    assert not re.search(r"<(list\[|int|float|str|bool)", text), text  # metavars (N, S, FILE), not types
    for default in re.findall(r"\[default: ([^\]]*)\]", text, flags=re.S):
        assert len(" ".join(default.split())) < 30, default  # short: the profile by name, not its path
    own_default = ("(default: the one in the log)", "(default: the config's)")  # replay, doctor
    if "--profile" in text and not any(d in " ".join(text.split()) for d in own_default):
        assert "[default: (packaged anklebot)]" in " ".join(text.split())
