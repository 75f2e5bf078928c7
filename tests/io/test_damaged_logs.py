"""Damaged and foreign session logs: ``analyze``, ``replay`` and ``recover`` name the file and what is
wrong, use what is readable (and say how much), exit 2 when nothing usable remains; never a traceback.

The corpus is made here from a short real lockstep session (the ~29 cases of issue #16).
"""

from __future__ import annotations

import random
from pathlib import Path

import pytest
from typer.testing import CliRunner

from anklebot_hil.app.cli import app
from anklebot_hil.app.demo import run_demo
from anklebot_hil.device.profile import load_profile
from anklebot_hil.io.mcap_damage import MCAP_MAGIC, LogError
from anklebot_hil.io.mcap_recover import load_records, read_session_info, usable_note


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("session")
    run_demo(load_profile(), duration_s=0.5, output=out, quiet=True)
    (path,) = out.glob("*.mcap")
    return path


def flipped(data: bytes, n: int, seed: int, lo: int = 0, hi: int | None = None) -> bytes:
    b = bytearray(data)
    rng = random.Random(seed)
    for _ in range(n):
        i = rng.randrange(lo, hi if hi is not None else len(b))
        b[i] ^= 0xFF
    return bytes(b)


def corpus(good: bytes) -> dict[str, bytes]:
    n = len(good)
    mid = n // 2
    cases = {
        "empty": b"",
        "text": b"hello, this is a text file\n" * 20,
        "json": b'{"not": "mcap"}\n',
        "png": b"\x89PNG\r\n\x1a\n" + b"\0" * 100,
        "magic_only": MCAP_MAGIC,
        "magic_half": MCAP_MAGIC[:4],
        "magic_garbage": MCAP_MAGIC + b"\x07" * 500,
        "flipped_header": flipped(good, 4, 1, 0, 8),
        "zeros_same_size": b"\0" * n,
        "flip10": flipped(good, 10, 10),
        "flip1000": flipped(good, 1000, 1000),
        "flip16_mid": flipped(good, 16, 16, mid - 8, mid + 8),
        "zeroed_middle": good[:mid] + b"\0" * 4096 + good[mid + 4096 :],
        "footer_cut": good[:-30],
        "short_by_100": good[:-100],
        "half": good[:mid],
        "tail_only": good[mid:],
        "doubled": good + good,
        "appended_garbage": good + b"garbage" * 50,
        "inserted_bytes": good[:mid] + b"\x01\x02\x03" + good[mid:],
    }
    for cut in (1, 8, 100, 1000, 5000, 9000, 20_000, 100_000):
        cases[f"cut{cut}"] = good[: min(cut, n - 1)]
    for seed in (2, 3):
        cases[f"flip3_s{seed}"] = flipped(good, 3, seed, 8, n - 8)
    return cases


def test_damaged_corpus(session: Path, tmp_path: Path) -> None:
    good = session.read_bytes()
    n_good = len(load_records(session))
    assert n_good == 1000 and usable_note(session, n_good) is None
    cases = corpus(good)
    assert len(cases) >= 29
    runner = CliRunner()
    outcome: dict[str, tuple[int, int, int]] = {}
    for name, data in cases.items():
        f = tmp_path / f"{name}.mcap"
        f.write_bytes(data)
        codes = []
        for cmd in (["recover", str(f), "-o", str(tmp_path / f"{name}.rec.mcap")], ["replay", str(f)]):
            res = runner.invoke(app, cmd)
            label = f"{name}: {' '.join(cmd[:1])}"
            assert res.exception is None or isinstance(res.exception, SystemExit), (label, res.exception)
            assert "Traceback" not in res.output, (label, res.output)
            assert res.exit_code in (0, 2), (label, res.exit_code, res.output)
            if res.exit_code == 2:  # one line naming the command and the file
                first = res.output.strip().splitlines()[0]
                assert first.startswith(f"{cmd[0]}: {f}") or first.startswith(f"{cmd[0]}: "), (label, first)
                assert str(f) in res.output, (label, res.output)
            codes.append(res.exit_code)
        res = runner.invoke(app, ["analyze", str(f), "-o", str(tmp_path / "rep")])
        assert res.exception is None or isinstance(res.exception, SystemExit), (name, res.exception)
        assert res.exit_code == 2 and str(f) in res.output, (name, res.output)  # 0.5 s: no full segment
        outcome[name] = (codes[0], codes[1], res.exit_code)
    # foreign or empty files: said plainly, nothing usable
    for name, words in (
        ("empty", "empty file"),
        ("text", "not an MCAP file"),
        ("json", "not an MCAP file"),
        ("png", "not an MCAP file"),
        ("magic_half", "not an MCAP file"),
        ("zeros_same_size", "not an MCAP file"),
    ):
        with pytest.raises(LogError, match=words):
            read_session_info(tmp_path / f"{name}.mcap")
        assert outcome[name] == (2, 2, 2), name
    # cut files keep what was flushed before the cut; the note says where and how much is used
    for name in ("half", "cut100000", "short_by_100", "footer_cut"):
        f = tmp_path / f"{name}.mcap"
        n = len(load_records(f))
        note = usable_note(f, n)
        assert 0 < n <= n_good and note is not None and f"using the {n} readable cycles" in note, (name, note)
        assert outcome[name][0] == 0, name  # recover rewrote what was readable
        rec = read_session_info(tmp_path / f"{name}.rec.mcap")
        assert rec.complete and len(rec.topics["/state"]) == n
    assert "truncated or damaged after byte" in (usable_note(tmp_path / "half.mcap", 1) or "")
    # nothing readable at all: exit 2 from all three
    for name in ("magic_only", "cut1", "cut8", "cut100", "flipped_header"):
        assert outcome[name] == (2, 2, 2), (name, outcome[name])


def test_damaged_ids_in_records_are_repaired_not_a_traceback(session: Path) -> None:
    """A flipped byte can leave one record's user/experiment/mode NaN or out of range (seen: replay's
    ``int(nan)`` traceback); replay keeps the previous record's ids, says how many, and replays."""
    import numpy as np

    from anklebot_hil.core.record import COL
    from anklebot_hil.evaluation.replay import ReplayError, repair_session_ids

    rec = load_records(session)
    bad = rec.copy()
    bad[10, COL["user"]] = np.nan
    bad[20, COL["mode"]] = 77.0
    bad[30, COL["experiment"]] = 1.5
    fixed, n = repair_session_ids(bad)
    assert n == 3
    assert np.array_equal(fixed[:, COL["user"]], rec[:, COL["user"]])
    assert np.array_equal(fixed[:, COL["mode"]], rec[:, COL["mode"]])
    assert np.array_equal(fixed[:, COL["experiment"]], rec[:, COL["experiment"]])
    assert repair_session_ids(rec)[1] == 0 and repair_session_ids(rec)[0] is rec
    none = rec.copy()
    none[:, COL["user"]] = -1.0
    with pytest.raises(ReplayError, match="user"):
        repair_session_ids(none)
