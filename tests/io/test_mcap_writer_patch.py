"""The mcap writer patch's guard: the installed mcap is the pinned one, laid out as the patch expects.

At run time a writer of another layout only costs speed and RAM (a warning); this test is what turns
a changed layout into a failure, in CI, before a release ships the slower path unnoticed.
"""

from __future__ import annotations

import io
import tomllib
from importlib.metadata import version
from pathlib import Path

from mcap.writer import CompressionType, Writer
from packaging.requirements import Requirement

from anklebot_hil.io.mcap_writer_patch import (
    PackedChunkIndexes,
    fast_add_message,
    pack_chunk_indexes,
    writer_layout_problems,
)

PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"


def _mcap_requirement() -> Requirement:
    deps = tomllib.loads(PYPROJECT.read_text())["project"]["dependencies"]
    return next(r for r in map(Requirement, deps) if r.name == "mcap")


def test_mcap_is_pinned_to_a_bounded_range_that_holds_the_installed_version() -> None:
    req = _mcap_requirement()
    assert any(s.operator in ("<", "<=", "==", "~=") for s in req.specifier), str(req)
    assert version("mcap") in req.specifier, (version("mcap"), str(req))


def test_the_installed_writer_has_the_layout_the_patch_reads() -> None:
    w = Writer(io.BytesIO(), chunk_size=4096, compression=CompressionType.NONE)
    assert writer_layout_problems(w) == []
    packed = pack_chunk_indexes(w)
    assert isinstance(packed, PackedChunkIndexes)
    w.start(profile="", library="test")
    assert writer_layout_problems(w) == []
    add = fast_add_message(w)
    assert getattr(add, "__self__", None) is not w  # the patched add, not the writer's own method
    w.finish()


def test_a_writer_laid_out_otherwise_is_named_and_left_alone() -> None:
    class Other:
        def add_message(self, *a: object) -> None: ...

    other = Other()
    problems = writer_layout_problems(other)  # type: ignore[arg-type]
    assert "Writer.__statistics" in problems and "Writer.__chunk_indices" in problems
    assert fast_add_message(other) == other.add_message  # type: ignore[arg-type]
    assert pack_chunk_indexes(other) is None  # type: ignore[arg-type]
