"""The CLI's processes use one BLAS thread (anklebot_hil/app/__init__.py): set before numpy loads."""

from __future__ import annotations

import os
import subprocess
import sys

PROBE = """
import sys
import anklebot_hil.app
assert "numpy" not in sys.modules, "numpy was imported before the thread setting"
import anklebot_hil.app.cli  # what the anklebot-hil entry point imports
from anklebot_hil.observers import bank  # numpy and scipy through the observers (their DAREs)
from threadpoolctl import threadpool_info
print(sorted({(i["user_api"], i["num_threads"]) for i in threadpool_info()}))
"""


def run_probe(**env: str) -> str:
    clean = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    out = subprocess.run(
        [sys.executable, "-c", PROBE], env={**clean, **env}, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_one_blas_thread_by_default() -> None:
    got = run_probe()
    assert "('blas', 1)" in got and "('blas', 2)" not in got, got


def test_a_setting_in_the_environment_wins() -> None:
    assert "('blas', 2)" in run_probe(OPENBLAS_NUM_THREADS="2")
