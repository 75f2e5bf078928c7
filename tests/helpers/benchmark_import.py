"""Import a script of ``benchmarks/`` (not a package) for the tests of what it concludes."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path
from types import ModuleType

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"


def import_benchmark(name: str) -> ModuleType:
    """``benchmarks/<name>.py`` as a module; ``sys.path`` is left as it was (a script may put the
    checkout first on it, and imports its sibling ``loopunit.py``)."""
    saved = list(sys.path)
    sys.path.insert(0, str(BENCH))
    try:
        return importlib.import_module(name)
    finally:
        sys.path[:] = saved
