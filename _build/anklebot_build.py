"""PEP 517 build backend: setuptools' own, plus mypy (mypyc) when ``ANKLEBOT_HIL_MYPYC=1`` asks for the
compiled hot path (``setup.py``, docs/hot-path.md "Compiled hot path"). Without the variable the build
and the wheel are exactly setuptools' pure-Python ones."""

from __future__ import annotations

import os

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
