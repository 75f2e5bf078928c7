"""Fixtures shared across the test packages.

The tests mirror the packages (``tests/<package>/test_*.py``); code shared between test files lives in
``tests/helpers/`` (``from helpers.faultlib import Rig``). pytest's default ``prepend`` import mode puts
this file's directory, ``tests/``, on ``sys.path`` when it loads this conftest, before any test module,
so ``helpers`` imports the same from the repo root (``./dev test``, ``pytest tests``) or anywhere else.
"""

from __future__ import annotations

import pytest

from anklebot_hil.device.profile import Profile, load_profile


@pytest.fixture(scope="module")
def profile() -> Profile:
    """The shipped default profile (anklebot_hil/data/anklebot.toml), loaded once per module."""
    return load_profile()
