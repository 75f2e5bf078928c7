"""PEP 517 build backend: setuptools' own, plus mypy (mypyc) when ``ANKLEBOT_HIL_MYPYC=1`` asks for the
compiled hot path (``setup.py``, docs/hot-path.md "The compiled build"). Without the variable the build
and the wheel are exactly setuptools' pure-Python ones. Either way, extensions left in ``build/`` by an
earlier build are removed first (:func:`drop_stale_extensions`)."""

from __future__ import annotations

import importlib.machinery
import os
from pathlib import Path

from setuptools import build_meta as _setuptools
from setuptools.build_meta import *  # noqa: F403 - the whole backend interface, unchanged

#: the mypy that compiles the hot path (pinned: the compiled wheel's bit-identity is tested with it)
MYPYC_REQUIREMENT = "mypy==2.4.1"


def compiled() -> bool:
    return os.environ.get("ANKLEBOT_HIL_MYPYC", "") == "1"


def get_requires_for_build_wheel(config_settings: dict | None = None) -> list[str]:
    # not setuptools' own: it runs setup.py, which imports mypyc, which is what this installs
    return ["wheel", MYPYC_REQUIREMENT] if compiled() else ["wheel"]


def get_requires_for_build_editable(config_settings: dict | None = None) -> list[str]:
    # an editable compiled install puts the extensions in the checkout: doctor flags one older than
    # its edited source (anklebot_hil/hot_path.py), which Python would otherwise import instead
    return get_requires_for_build_wheel(config_settings)


def drop_stale_extensions(root: Path | str = ".") -> list[Path]:
    """Delete the extension modules under ``root/build/lib*`` (returns them).

    pip builds a local directory in place, and setuptools packs all of ``build/lib*`` into the wheel:
    an extension left there by an earlier build (another module list, an experiment) would ship in this
    one, and Python would import it instead of the source. Every extension of this package is one mypyc
    builds, so none in there is wanted before a build; ``build_ext`` relinks the ones this build compiles.
    """
    suffixes = tuple(importlib.machinery.EXTENSION_SUFFIXES)
    libs = Path(root, "build").glob("lib*")
    gone = [f for lib in libs for f in lib.rglob("*") if f.name.endswith(suffixes)]
    for f in gone:
        f.unlink()
    return gone


def build_wheel(
    wheel_directory: str, config_settings: dict | None = None, metadata_directory: str | None = None
) -> str:
    drop_stale_extensions()
    return _setuptools.build_wheel(wheel_directory, config_settings, metadata_directory)


def build_editable(
    wheel_directory: str, config_settings: dict | None = None, metadata_directory: str | None = None
) -> str:
    drop_stale_extensions()
    return _setuptools.build_editable(wheel_directory, config_settings, metadata_directory)
