"""No private attribute read across a class or package boundary in anklebot_hil/ and firmware_sim/.

Parsed, not grepped: every ``obj._name`` (and ``getattr``/``setattr``/``hasattr(obj, "_name")``) where
``obj`` is not ``self`` or ``cls`` fails this test, unless it is allow-listed below with its reason.
Name-mangled mcap internals (``_Writer__*``) are allowed in the one patch module only
(io/mcap_writer_patch.py; mcap pinned, layout checked by tests/io/test_mcap_writer_patch.py).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("anklebot_hil", "firmware_sim")
PATCH_MODULE = "anklebot_hil/io/mcap_writer_patch.py"

#: (file, expression) -> why it is justified.
ALLOWED: dict[tuple[str, str], str] = {
    (PATCH_MODULE, "builder.record_writer._buffer"): "mcap's chunk buffer: the one patch module",
    (PATCH_MODULE, "getattr(getattr(builder, 'record_writer', None), '_buffer', None)"): (
        "the layout check of the one patch module"
    ),
}


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _is_self(node: ast.expr) -> bool:
    return isinstance(node, ast.Name) and node.id in ("self", "cls")


def private_reads(source: str) -> list[tuple[int, str, str]]:
    """``(line, expression, attribute)`` of every private attribute reached on another object."""
    out: list[tuple[int, str, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Attribute) and _private(node.attr) and not _is_self(node.value):
            out.append((node.lineno, ast.unparse(node), node.attr))
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id in ("getattr", "setattr", "hasattr", "delattr")
            and len(node.args) >= 2
            and isinstance(node.args[1], ast.Constant)
            and isinstance(node.args[1].value, str)
            and _private(node.args[1].value)
            and not _is_self(node.args[0])
        ):
            out.append((node.lineno, ast.unparse(node), node.args[1].value))
    return out


def violations() -> list[str]:
    bad = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            for line, expr, attr in private_reads(path.read_text()):
                if rel == PATCH_MODULE and attr.startswith("_Writer__"):
                    continue
                if (rel, expr) not in ALLOWED:
                    bad.append(f"{rel}:{line}: {expr}")
    return bad


def test_no_private_attribute_is_read_across_a_class_or_package_boundary() -> None:
    assert violations() == []


def test_the_check_finds_what_issue_38_named() -> None:
    found = {
        attr
        for _, _, attr in private_reads(
            "site._server\nbus = self._filters\nself.bus._filters\nobs._check_params(p)\nd._mode\n"
            "pat._kr\nw._Writer__statistics\ngetattr(conv, '_conversion', conv)\nself._mine\ncls._ok\n"
        )
    }
    assert found == {
        "_server",
        "_filters",
        "_check_params",
        "_mode",
        "_kr",
        "_Writer__statistics",
        "_conversion",
    }


def test_every_allow_list_entry_is_still_needed() -> None:
    present = {
        (path.relative_to(ROOT).as_posix(), expr)
        for pkg in PACKAGES
        for path in (ROOT / pkg).rglob("*.py")
        for _, expr, _ in private_reads(path.read_text())
    }
    assert sorted(set(ALLOWED) - present) == []
