"""The import contracts in pyproject.toml ([tool.importlinter], docs/architecture.md "Layers") hold, and
``lint-imports`` does fail on an import that breaks them (checked on a copy of the packages)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
#: ``python -S``: no .pth files, so the editable install's finder does not shadow a copy on PYTHONPATH
PYTHON_S = [sys.executable, "-S"]
LINT_IMPORTS = "import sys, importlinter.cli as c; sys.exit(c.lint_imports_command())"


def _env(cwd: Path) -> dict[str, str]:
    """PYTHONPATH: the packages under ``cwd`` first, then the venv's site-packages (for import-linter)."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(cwd), sysconfig.get_paths()["purelib"]])}


def _lint_imports(cwd: Path) -> subprocess.CompletedProcess[str]:
    """``lint-imports`` on the packages under ``cwd`` (no cache: a copy must be read anew)."""
    return subprocess.run(
        [*PYTHON_S, "-c", LINT_IMPORTS, "--no-cache", "--no-logo", str(cwd / "pyproject.toml")],
        cwd=cwd,
        env=_env(cwd),
        capture_output=True,
        text=True,
        timeout=300,
    )


def _status(out: str, contract: str) -> str:
    """``KEPT`` or ``BROKEN`` for the contract named ``contract`` in the report's summary."""
    line = next(
        ln for ln in out.splitlines() if ln.startswith(contract + " ") and ("KEPT" in ln or "BROKEN" in ln)
    )
    return "BROKEN" if "BROKEN" in line else "KEPT"


def test_contracts_hold_on_the_package() -> None:
    res = _lint_imports(ROOT)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Contracts: 5 kept, 0 broken." in res.stdout


def test_an_upward_import_and_a_file_cycle_are_caught(tmp_path: Path) -> None:
    for pkg in ("anklebot_hil", "firmware_sim"):
        shutil.copytree(ROOT / pkg, tmp_path / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    # core reaching up into app (breaks the layers and "core imports nothing outside core")
    (tmp_path / "anklebot_hil/core/bad_up.py").write_text("from anklebot_hil.app import cli_values\n")
    # two io files importing each other (a file-level cycle)
    (tmp_path / "anklebot_hil/io/cyc_a.py").write_text("from anklebot_hil.io import cyc_b\n")
    (tmp_path / "anklebot_hil/io/cyc_b.py").write_text("from anklebot_hil.io import cyc_a\n")
    # a type-only import is not a runtime edge: evaluation -> app under TYPE_CHECKING stays allowed
    (tmp_path / "anklebot_hil/evaluation/typed_only.py").write_text(
        "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from anklebot_hil.app import study\n"
    )
    probe = subprocess.run(
        [*PYTHON_S, "-c", "import anklebot_hil; print(anklebot_hil.__file__)"],
        cwd=tmp_path,
        env=_env(tmp_path),
        capture_output=True,
        text=True,
        check=True,
    )
    assert probe.stdout.strip().startswith(str(tmp_path)), probe.stdout  # the copy is what is checked

    res = _lint_imports(tmp_path)
    assert res.returncode == 1, res.stdout + res.stderr
    out = res.stdout
    assert _status(out, "anklebot_hil layers only point down") == "BROKEN"
    assert _status(out, "core imports nothing outside core") == "BROKEN"
    assert _status(out, "no import cycle between sibling modules or packages") == "BROKEN"
    assert _status(out, "evaluation never imports app") == "KEPT"
    assert "anklebot_hil.core.bad_up -> anklebot_hil.app.cli_values" in out
    assert "No cycles are allowed in anklebot_hil.io." in out


def test_core_imports_only_core_with_no_listed_exception() -> None:
    """The import graph itself (not the contracts, which could list exceptions): every module of
    ``anklebot_hil.core`` imports, of the package, only ``anklebot_hil.core`` (type-only imports aside)."""
    import grimp

    graph = grimp.build_graph("anklebot_hil", exclude_type_checking_imports=True)
    core = sorted(graph.find_descendants("anklebot_hil.core"))
    assert {
        "anklebot_hil.core.model",
        "anklebot_hil.core.controller",
        "anklebot_hil.core.experiments",
    } <= set(core)
    outside = sorted(
        f"{m} -> {dep}"
        for m in core
        for dep in graph.find_modules_directly_imported_by(m)
        if dep.startswith("anklebot_hil.") and not dep.startswith("anklebot_hil.core.")
    )
    assert outside == []


def test_the_emulator_leaves_device_core_and_process_only_for_its_seed_parser() -> None:
    """firmware_sim imports, of anklebot_hil, only device, core and process (the stop signals); the one
    listed exception is its command line's ``--seed`` parser (docs/architecture.md "Layers")."""
    import grimp

    graph = grimp.build_graph("anklebot_hil", "firmware_sim", exclude_type_checking_imports=True)
    allowed = ("anklebot_hil.device", "anklebot_hil.core", "anklebot_hil.process")
    outside = sorted(
        f"{m} -> {dep}"
        for m in graph.find_descendants("firmware_sim") | {"firmware_sim"}
        for dep in graph.find_modules_directly_imported_by(m)
        if dep.startswith("anklebot_hil") and not dep.startswith(allowed)
    )
    assert outside == ["firmware_sim.__main__ -> anklebot_hil.app.cli_values"]
