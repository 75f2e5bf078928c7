"""The loop's rate and period have one owner (``core/loop_rate.py``): no function or config field of the
package writes its own default rate or period, and the observers take the period they are given."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest

from anklebot_hil.core.loop_rate import DEFAULT_RATE_HZ, LoopRate

ROOT = Path(__file__).resolve().parents[2]
#: parameter / field names that carry the loop's rate (Hz) or period (s)
RATE_NAMES = {"rate_hz", "rate", "fs", "fs_hz", "ts"}


def _literal_defaults(path: Path) -> list[str]:
    """``file:line name = value`` for every rate/period parameter or pydantic field with a numeric default."""
    out: list[str] = []
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        pairs: list[tuple[str, ast.expr]] = []
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            a = node.args
            pos = a.posonlyargs + a.args
            pairs += [(p.arg, d) for p, d in zip(pos[len(pos) - len(a.defaults) :], a.defaults, strict=True)]
            pairs += [(p.arg, d) for p, d in zip(a.kwonlyargs, a.kw_defaults, strict=True) if d is not None]
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.value is not None:
            value = node.value
            if isinstance(value, ast.Call):  # Field(default=...)
                value = next((k.value for k in value.keywords if k.arg == "default"), value)
            pairs.append((node.target.id, value))
        for name, default in pairs:
            if (
                name in RATE_NAMES
                and isinstance(default, ast.Constant)
                and isinstance(default.value, float | int)
            ):
                out.append(f"{path.relative_to(ROOT)}:{default.lineno} {name} = {default.value!r}")
    return out


def test_no_function_or_config_field_writes_its_own_loop_rate() -> None:
    files = sorted((ROOT / "anklebot_hil").rglob("*.py")) + sorted((ROOT / "firmware_sim").rglob("*.py"))
    assert len(files) > 100
    assert [hit for f in files for hit in _literal_defaults(f)] == []


def test_the_default_rate_and_its_period() -> None:
    assert DEFAULT_RATE_HZ == 2000.0
    assert LoopRate().rate_hz == 2000.0
    assert LoopRate().period_s == 5e-4  # bit-identical to the literal the loop used
    assert LoopRate(1000.0).period_s == 1e-3
    assert LoopRate(500.0).period_s == 2e-3


@pytest.mark.parametrize("bad", [0.0, -2000.0, math.inf, math.nan])
def test_a_rate_that_has_no_period_is_refused(bad: float) -> None:
    with pytest.raises(ValueError, match=r"^loop rate: must be a positive finite number of Hz, got "):
        LoopRate(bad)
