"""The optional compiled hot path: ``ANKLEBOT_HIL_MYPYC=1 pip install .`` compiles the modules below with
mypyc (the same source, no second implementation); without the variable this is setuptools' plain
pure-Python build. Everything else about the package is in pyproject.toml.

The modules (``anklebot_hil.hot_path.COMPILED_MODULES``) are the loop's per-cycle code that mypyc
compiles unchanged; the records stay bit-identical to the pure-Python build's
(tests/acceptance/test_install_wheel.py builds the compiled wheel and compares a session's record
hash). ``-ffp-contract=off``: no fused multiply-add even if CFLAGS target a CPU with FMA, so every
float is rounded where Python rounds it.
"""

from __future__ import annotations

import ast
import os
from pathlib import Path

from setuptools import setup


def _compiled_modules() -> list[str]:
    """anklebot_hil.hot_path.COMPILED_MODULES as paths, read without importing the package (numpy...)."""
    tree = ast.parse((Path(__file__).parent / "anklebot_hil" / "hot_path.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.AnnAssign) and getattr(node.target, "id", "") == "COMPILED_MODULES":
            return [m.replace(".", "/") + ".py" for m in ast.literal_eval(node.value)]
    raise RuntimeError("anklebot_hil/hot_path.py defines no COMPILED_MODULES")


ext_modules: list = []
if os.environ.get("ANKLEBOT_HIL_MYPYC", "") == "1":
    from mypyc.build import mypycify

    config = str(Path(__file__).parent / "_build" / "mypyc.ini")
    ext_modules = mypycify(["--config-file", config, *_compiled_modules()], opt_level="3")
    for ext in ext_modules:
        ext.extra_compile_args = [*ext.extra_compile_args, "-ffp-contract=off"]

setup(ext_modules=ext_modules)
