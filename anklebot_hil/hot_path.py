"""Which build of the loop's hot path is running: pure Python, or compiled by mypyc.

``ANKLEBOT_HIL_MYPYC=1 pip install .`` compiles :data:`COMPILED_MODULES` with mypyc (``setup.py``; the
same source, no second implementation; docs/hot-path.md "The compiled build"). Records are bit-identical
either way (tests/acceptance/test_install_wheel.py). ``anklebot-hil doctor`` and the demo's summary say which
build is in use; a dev checkout with a compiled module older than its source is flagged (the import
system would load the stale extension, not the edited ``.py``).
"""

from __future__ import annotations

import functools
import importlib.machinery
import importlib.util
import os
from dataclasses import dataclass

#: Compiled together by ``setup.py`` (which reads this tuple without importing the package): the
#: per-cycle code that mypyc compiles unchanged with bit-identical records. Not here (each was tried,
#: docs/hot-path.md): the observers (compiled instances cannot be copied or pickled), the codec
#: generator (``device.codec``; its output for the package DBC, ``device.dbc_codecs``, is here), the
#: buses (python-can ``BusABC`` subclasses) and the fault injector.
COMPILED_MODULES: tuple[str, ...] = (
    "firmware_sim.bus_io",
    "firmware_sim.firmware",
    "firmware_sim.noise",
    "firmware_sim.patient",
    "firmware_sim.plant",
    "firmware_sim.realtime",
    "firmware_sim.robot",
    "firmware_sim.sensor_faults",
    "firmware_sim.sensors",
    "anklebot_hil.core.controller",
    "anklebot_hil.core.model",
    "anklebot_hil.core.timing",
    "anklebot_hil.core.trajectory",
    "anklebot_hil.device.dbc_codecs",
    "anklebot_hil.device.dbc_hardware",
    "anklebot_hil.device.frames",
    "anklebot_hil.device.hardware",
    "anklebot_hil.device.protocol",
    "anklebot_hil.device.units",
    "anklebot_hil.io.shm",
    "anklebot_hil.loop.clock",
    "anklebot_hil.loop.daemon",
    "anklebot_hil.loop.driver",
    "anklebot_hil.safety.cycle",
    "anklebot_hil.safety.plausibility",
    "anklebot_hil.safety.supervisor",
)

_EXTENSIONS = tuple(importlib.machinery.EXTENSION_SUFFIXES)


@dataclass(frozen=True)
class HotPathBuild:
    compiled: tuple[str, ...]  # modules that import as mypyc extensions
    stale: tuple[str, ...]  # ... whose extension is older than the .py beside it (a dev checkout)
    #: extensions of modules not in COMPILED_MODULES (e.g. left in build/ by an earlier build and
    #: packed into this wheel): Python imports them instead of the source
    unexpected: tuple[str, ...] = ()

    @property
    def kind(self) -> str:
        """``"mypyc"`` (every module compiled), ``"python"`` (none) or ``"mixed"``."""
        if not self.compiled:
            return "python"
        return "mypyc" if len(self.compiled) == len(COMPILED_MODULES) else "mixed"


def _installed(path: str) -> bool:
    return any(part in ("site-packages", "dist-packages") for part in path.split(os.sep))


def hot_path_build() -> HotPathBuild:
    """What :data:`COMPILED_MODULES` import as (finds each module's spec; imports only its package),
    and any unlisted extension in their packages (a walk of the package tree: doctor's check)."""
    return HotPathBuild(*_compiled_and_stale(), _unexpected_extensions())


@functools.cache
def build_kind() -> str:
    """:attr:`HotPathBuild.kind` of this process, found once (a session summary's ``"hot_path"``): the
    build a process runs does not change, and the summary needs neither the stale check's mtimes nor
    the package walk."""
    return HotPathBuild(*_compiled_and_stale()).kind


def _compiled_and_stale() -> tuple[tuple[str, ...], tuple[str, ...]]:
    compiled: list[str] = []
    stale: list[str] = []
    for name in COMPILED_MODULES:
        spec = importlib.util.find_spec(name)
        origin = spec.origin if spec is not None else None
        if origin is None or not origin.endswith(_EXTENSIONS):
            continue
        compiled.append(name)
        if _installed(origin):
            continue  # a wheel's files all come from one build (their mtimes are the unpacking order's)
        source = os.path.join(os.path.dirname(origin), name.rpartition(".")[2] + ".py")
        if os.path.exists(source) and os.path.getmtime(source) > os.path.getmtime(origin):
            stale.append(name)
    return tuple(compiled), tuple(stale)


def _unexpected_extensions() -> tuple[str, ...]:
    """Extension modules in the packages of :data:`COMPILED_MODULES` that the list does not name."""
    listed = set(COMPILED_MODULES)
    found: list[str] = []
    for package in dict.fromkeys(m.partition(".")[0] for m in COMPILED_MODULES):
        spec = importlib.util.find_spec(package)
        tops = (spec.submodule_search_locations or ()) if spec is not None else ()
        for top in tops:
            for folder, dirs, files in os.walk(top):
                dirs[:] = [d for d in dirs if d != "__pycache__"]
                rel = os.path.relpath(folder, top)
                prefix = package if rel == "." else package + "." + rel.replace(os.sep, ".")
                for f in files:
                    suffix = next((x for x in _EXTENSIONS if f.endswith(x)), None)
                    if suffix is not None and (name := f"{prefix}.{f[: -len(suffix)]}") not in listed:
                        found.append(name)
    return tuple(sorted(found))
