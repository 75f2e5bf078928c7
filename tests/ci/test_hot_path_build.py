"""The optional mypyc build (setup.py, anklebot_hil/hot_path.py, docs/hot-path.md "The compiled build"):
what the build compiles, how the running build is detected (and a stale extension flagged), what
doctor says, the build backend's requirements, and the frozen dataclasses' pickling that the compiled
classes need. The compiled wheel itself is built and compared bit for bit in
tests/acceptance/test_install_wheel.py (slow)."""

from __future__ import annotations

import ast
import copy
import importlib
import importlib.machinery
import os
import pickle
import sys
from pathlib import Path

import pytest

from anklebot_hil import hot_path
from anklebot_hil.app import doctor
from anklebot_hil.core.model import active_model
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.trajectory import GAIT, SINE
from anklebot_hil.device.profile import load_profile
from anklebot_hil.device.units import Units
from firmware_sim.patient import PatientParams
from firmware_sim.plant import true_parameters

REPO = Path(__file__).resolve().parents[2]
_ALL = hot_path.COMPILED_MODULES


def _setup_py_modules() -> list[str]:
    """setup.py's ``_compiled_modules()``, run without running ``setup()``."""
    tree = ast.parse((REPO / "setup.py").read_text())
    fn = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "_compiled_modules")
    ns: dict = {"ast": ast, "Path": Path, "__file__": str(REPO / "setup.py")}
    exec(compile(ast.Module([fn], []), "setup.py", "exec"), ns)  # noqa: S102
    return ns["_compiled_modules"]()


def test_setup_py_compiles_exactly_the_listed_modules_and_each_exists() -> None:
    paths = _setup_py_modules()
    assert paths == [m.replace(".", "/") + ".py" for m in hot_path.COMPILED_MODULES]
    for p in paths:
        assert (REPO / p).is_file(), p
    for name in hot_path.COMPILED_MODULES:
        importlib.import_module(name)


def test_this_checkout_runs_pure_python() -> None:
    b = hot_path.hot_path_build()
    assert b.kind == "python" and b.compiled == () and b.stale == () and b.unexpected == ()
    assert hot_path.build_kind() == "python"  # what a session summary reports


def _fake_package(root: Path, name: str) -> Path:
    """``name/mod.py`` beside an (empty) extension file: find_spec picks the extension, never loads it."""
    pkg = root / name
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "mod.py").write_text("X = 1\n")
    ext = pkg / f"mod{importlib.machinery.EXTENSION_SUFFIXES[0]}"
    ext.write_bytes(b"")
    return pkg


@pytest.mark.parametrize("where", ["checkout", "site-packages"])
def test_compiled_and_stale_modules_are_detected(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, where: str
) -> None:
    root = tmp_path / ("lib/python3.11/site-packages" if where == "site-packages" else "src")
    name = f"fakepkg_{where.replace('-', '_')}"
    pkg = _fake_package(root, name)
    monkeypatch.syspath_prepend(str(root))
    monkeypatch.setattr(hot_path, "COMPILED_MODULES", (f"{name}.mod", "anklebot_hil.loop.daemon"))
    b = hot_path.hot_path_build()
    assert b.compiled == (f"{name}.mod",) and b.kind == "mixed" and b.stale == ()
    # the source edited after the build: a checkout would import the old extension
    t = os.path.getmtime(pkg / f"mod{importlib.machinery.EXTENSION_SUFFIXES[0]}")
    os.utime(pkg / "mod.py", (t + 10, t + 10))
    b = hot_path.hot_path_build()
    assert b.stale == ((f"{name}.mod",) if where == "checkout" else ())
    monkeypatch.setattr(hot_path, "COMPILED_MODULES", (f"{name}.mod",))
    assert hot_path.hot_path_build().kind == "mypyc"
    sys.modules.pop(name, None)


def test_an_extension_the_list_does_not_name_is_flagged_by_doctor(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A wheel built where an earlier build left another module's extension in build/ (it happened:
    an experiment's compiled bus shipped in a later wheel) runs that extension, not the source."""
    name = "fakepkg_unexpected"
    pkg = _fake_package(tmp_path, name)
    (pkg / "sub").mkdir()
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / f"bus{importlib.machinery.EXTENSION_SUFFIXES[0]}").write_bytes(b"")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(hot_path, "COMPILED_MODULES", (f"{name}.mod",))
    b = hot_path.hot_path_build()
    assert b.kind == "mypyc" and b.unexpected == (f"{name}.sub.bus",)
    c = doctor.check_hot_path()
    assert c.status == "warn" and f"{name}.sub.bus" in c.detail and "build/" in c.fix, c
    sys.modules.pop(name, None)


def test_build_backend_removes_extensions_an_earlier_build_left_in_build_lib(tmp_path: Path) -> None:
    sys.path.insert(0, str(REPO / "_build"))
    try:
        backend = importlib.import_module("anklebot_build")
    finally:
        sys.path.remove(str(REPO / "_build"))
    ext = importlib.machinery.EXTENSION_SUFFIXES[0]
    lib = tmp_path / "build" / "lib.linux-x86_64-cpython-311"
    (lib / "anklebot_hil" / "device").mkdir(parents=True)
    old = [lib / "anklebot_hil" / "device" / f"inproc_bus{ext}", lib / f"24dfd6fdf901a1f350ea__mypyc{ext}"]
    keep = [lib / "anklebot_hil" / "device" / "inproc_bus.py", tmp_path / "build" / "temp.x" / f"a{ext}"]
    keep[1].parent.mkdir(parents=True)
    for f in old + keep:
        f.write_bytes(b"x")
    assert sorted(backend.drop_stale_extensions(tmp_path)) == sorted(old)
    assert [f.exists() for f in old + keep] == [False, False, True, True]
    assert backend.drop_stale_extensions(tmp_path / "no-build-here") == []


@pytest.mark.parametrize(
    ("compiled", "stale", "status", "text"),
    [
        ((), (), "ok", "pure Python"),
        (
            hot_path.COMPILED_MODULES,
            (),
            "ok",
            f"compiled by mypyc ({len(hot_path.COMPILED_MODULES)} modules)",
        ),
        (
            hot_path.COMPILED_MODULES[:2],
            (),
            "warn",
            f"2 of {len(hot_path.COMPILED_MODULES)} modules compiled",
        ),
        (hot_path.COMPILED_MODULES, hot_path.COMPILED_MODULES[:1], "warn", "older than their source"),
    ],
)
def test_doctor_says_which_build_runs(
    monkeypatch: pytest.MonkeyPatch, compiled: tuple, stale: tuple, status: str, text: str
) -> None:
    monkeypatch.setattr(hot_path, "hot_path_build", lambda: hot_path.HotPathBuild(compiled, stale))
    c = doctor.check_hot_path()
    assert c.status == status and text in c.detail, c
    if status == "warn":
        assert "ANKLEBOT_HIL_MYPYC=1 pip install ." in c.fix


def test_build_backend_asks_for_mypy_only_for_the_compiled_build(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.syspath_prepend(str(REPO / "_build"))
    backend = importlib.import_module("anklebot_build")
    monkeypatch.delenv("ANKLEBOT_HIL_MYPYC", raising=False)
    assert backend.get_requires_for_build_wheel() == ["wheel"]
    monkeypatch.setenv("ANKLEBOT_HIL_MYPYC", "1")
    assert backend.get_requires_for_build_wheel() == ["wheel", backend.MYPYC_REQUIREMENT]
    assert backend.get_requires_for_build_editable() == ["wheel", backend.MYPYC_REQUIREMENT]
    assert backend.MYPYC_REQUIREMENT.startswith("mypy==")
    assert callable(backend.build_wheel) and callable(backend.build_sdist)  # setuptools' own


def test_frozen_dataclasses_pickle_and_copy_through_their_constructor() -> None:
    """A compiled frozen dataclass cannot be restored field by field; these are rebuilt by their
    constructor in both builds, equal to the original."""
    prof = load_profile()
    objs = [
        active_model(prof, 1, Mode.RESISTIVE),
        true_parameters(prof, 1, seed=4),
        PatientParams.from_profile(prof),
        SINE[0],
        GAIT[2],
        Units.of(prof),
    ]
    for o in objs:
        assert type(o).__reduce__ is not object.__reduce__, type(o)
        for back in (pickle.loads(pickle.dumps(o)), copy.deepcopy(o), copy.copy(o)):
            assert type(back) is type(o) and back == o and back is not o
