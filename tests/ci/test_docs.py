"""The README is the front door (short, a table of contents, every docs page linked) and the docs stay
inside the repository and free of known stale statements."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
LINK = re.compile(r"\]\(([^)\s]+)\)")


def _pages() -> list[Path]:
    return [README, *DOCS]


def test_readme_is_a_short_front_door_linking_every_page() -> None:
    text = README.read_text()
    assert len(text.splitlines()) <= 300
    assert "## Contents" in text
    assert "./dev demo" in text and "./dev test" in text
    for page in DOCS:
        assert f"(docs/{page.name})" in text, f"README does not link docs/{page.name}"


def test_links_stay_inside_the_repository_and_resolve() -> None:
    for page in _pages():
        for target in LINK.findall(page.read_text()):
            if target.startswith(("http://", "https://", "#", "mailto:")):
                assert not target.startswith("http") or "github.com" not in target, (page.name, target)
                continue
            path = (page.parent / target.split("#", 1)[0]).resolve()
            assert path.is_relative_to(ROOT), f"{page.name}: {target} points outside the repository"
            assert path.exists(), f"{page.name}: {target} does not exist"
        assert "../shared" not in page.read_text(), page.name


def test_no_publisher_thread_claim() -> None:
    """The Zenoh publisher runs in the I/O process, not in a thread of the daemon."""
    claim = re.compile(
        r"(zenoh publisher|publisher and the logger)[^.]{0,40}(in a thread|from their own thread)", re.I
    )
    sources = [
        *_pages(),
        ROOT / "anklebot_hil" / "loop" / "daemon.py",
        ROOT / "anklebot_hil" / "core" / "record.py",
    ]
    for path in sources:
        for line in path.read_text().splitlines():
            if "History" in line:
                continue
            assert not claim.search(line), f"{path.name}: {line.strip()}"
