"""Files shipped inside the package (``anklebot_hil/data``, ``anklebot_hil/schemas``), found with
:mod:`importlib.resources` so an installed wheel works as well as a checkout.

In the repository ``anklebot_hil/data/*`` are symlinks to the one editable copy in
``device_profiles/`` and ``config/``; a wheel build copies their contents (real files).
"""

from __future__ import annotations

import atexit
from contextlib import ExitStack
from importlib.resources import as_file, files
from pathlib import Path

_PACKAGE = "anklebot_hil"
_stack = ExitStack()  # holds extracted copies when the package is imported from a zip
atexit.register(_stack.close)


def package_path(*parts: str) -> Path:
    """A filesystem path to ``anklebot_hil/<parts...>`` (extracted to a temp file if zipped)."""
    ref = files(_PACKAGE).joinpath(*parts)
    if isinstance(ref, Path):
        return ref
    return _stack.enter_context(as_file(ref))


def data_path(name: str) -> Path:
    """``anklebot_hil/data/<name>``: the DBC, the default device profile, the default Zenoh config."""
    return package_path("data", name)


DATA_DIR = package_path("data")
DEFAULT_DBC = data_path("anklebot.dbc")
DEFAULT_PROFILE = data_path("anklebot.toml")
DEFAULT_ZENOH_CONFIG = data_path("zenoh-default.json5")
SCHEMA_DIR = package_path("schemas")
