"""A log that cannot be written (file-size limit = disk full for the writer): the loop goes on,
the logger stops cleanly with what it has, the file is recoverable, the summary says so (issue #16)."""

from __future__ import annotations

import json
import multiprocessing as mp
import resource
import subprocess
import sys
from pathlib import Path

from anklebot_hil.io.mcap_recover import read_session_info, recover

CLI = str(Path(sys.executable).with_name("anklebot-hil"))
LIMIT_BYTES = 300_000  # ~0.3 s of a 2 kHz session


def _session_with_limit(out: str, q: mp.Queue) -> None:
    """Child: a 2 s lockstep session logged by McapLogger, under RLIMIT_FSIZE (writes fail EFBIG)."""
    from anklebot_hil.app.session import run_emulated
    from anklebot_hil.device.profile import load_profile
    from anklebot_hil.io.mcap_log import McapLogger, build_session_metadata
    from anklebot_hil.io.outputs import Outputs

    prof = load_profile()
    outputs = Outputs(device_id="dfull")  # in-process ring; the logger below reads it
    md = build_session_metadata(prof, user=1, experiment=1, device_id="dfull", config={"test": "disk full"})
    logger = McapLogger(outputs.ring, out, "dfull", md, poll_period_s=0.005).start()
    resource.setrlimit(resource.RLIMIT_FSIZE, (LIMIT_BYTES, resource.RLIM_INFINITY))
    res = run_emulated(prof, duration_s=2.0, outputs=outputs)
    logger.close()
    resource.setrlimit(resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
    q.put({"cycles": res.summary["cycles"], "path": str(logger.path), **logger.stats()})


def test_file_size_limit_stops_the_log_not_the_loop(tmp_path: Path) -> None:
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_session_with_limit, args=(str(tmp_path), q))
    p.start()
    p.join(600)
    stats = q.get(timeout=5)
    assert p.exitcode == 0
    assert stats["cycles"] == 4000  # the loop ran to the end
    assert stats["write_failed"] and stats["write_failed"].startswith("EFBIG"), stats
    assert stats["rows_not_logged"] > 0  # counted, not silently lost
    path = Path(stats["path"])
    assert path.stat().st_size <= LIMIT_BYTES
    info = read_session_info(path)
    assert not info.complete and info.error is not None  # unfinished: what was flushed is there
    rep = recover(path, tmp_path / "recovered.mcap")
    n = rep.rows
    assert 0 < n < 4000
    assert n + stats["rows_not_logged"] + stats["dropped"] >= 4000  # every row on disk or counted
    got = read_session_info(tmp_path / "recovered.mcap")
    assert got.complete and [m["cycle"] for m in got.topics["/state"]] == list(range(n))


def _service_like_session(out: str, q: mp.Queue) -> None:
    """Child: a lockstep session whose I/O process (the real log path) runs under RLIMIT_FSIZE."""
    from anklebot_hil.app.session import run_emulated
    from anklebot_hil.core.record import COL
    from anklebot_hil.device.profile import load_profile
    from anklebot_hil.io.mcap_log import build_session_metadata
    from anklebot_hil.io.outputs import Outputs
    from anklebot_hil.safety.flags import LOG_WRITE_FAILED, STOP_MASK

    prof = load_profile()
    md = build_session_metadata(prof, user=1, experiment=1, device_id="dfull2", config={"test": "disk full"})
    outputs = Outputs(device_id="dfull2", log_dir=Path(out), metadata=md)
    assert outputs.io is not None  # the file-size limit on the I/O child only (shm stays unlimited here)
    resource.prlimit(outputs.io.proc.pid, resource.RLIMIT_FSIZE, (LIMIT_BYTES, resource.RLIM_INFINITY))
    res = run_emulated(prof, duration_s=DURATION_S, outputs=outputs)
    status = res.extras["daemon"].status()
    closed = outputs.close()
    flags = res.records[:, COL["flags"]].astype("int64")
    on = (flags & LOG_WRITE_FAILED) != 0
    first = int(on.argmax()) if on.any() else -1
    q.put(
        {
            "cycles": res.summary["cycles"],
            "first": first,
            "on_after_first": bool(on[first:].all()) if first >= 0 else False,
            "stop_flags": int((flags & STOP_MASK).any()),
            "flags_seen": res.summary["safety"]["flags_seen"],
            "status_log": status["log"],
            "error": closed.get("error"),
            "mcap": closed.get("mcap"),
        }
    )


DURATION_S = 8.0  # long enough for the I/O child's first 0.5 s (wall) chunk flush on a fast host


def test_log_write_failure_raises_a_warn_flag_in_records_status_and_close(tmp_path: Path) -> None:
    """The I/O process's logger hits EFBIG: LOG_WRITE_FAILED (warn) from then on, in every record and
    in ``status``; the loop runs to the end with no stop; close() names the file and the recovery."""
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_service_like_session, args=(str(tmp_path), q))
    p.start()
    p.join(600)
    r = q.get(timeout=5)
    assert p.exitcode == 0
    assert r["cycles"] == int(DURATION_S * 2000)  # the loop ran to the end
    assert r["first"] >= 0 and r["on_after_first"], r  # raised once the write failed, never cleared
    assert "LOG_WRITE_FAILED" in r["flags_seen"] and r["stop_flags"] == 0, r  # a warning, not a stop
    assert r["status_log"] == {"write_failed": True}
    assert r["error"] and "stopped early (EFBIG" in r["error"] and "anklebot-hil recover" in r["error"], r
    print(f"LOG_WRITE_FAILED from cycle {r['first']} of {r['cycles']}")


# --- the end-of-session summary on a full disk (issue #36, point 7) ---------------------------------
SUMMARY_LIMIT = 2_000  # bytes: a 0.2 s demo's summary.json is 3.6 kB


def _demo_under_limit(out: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    """The real console script, its files limited to SUMMARY_LIMIT bytes (writes fail with EFBIG, as
    on a full disk; pipes are not limited, so --json still reaches stdout)."""

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (SUMMARY_LIMIT, resource.RLIM_INFINITY))

    cmd = [CLI, "demo", "--no-log", "--duration", "0.2", "-o", str(out), *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, preexec_fn=limit)


def test_summary_on_a_full_disk_is_log_write_failed_exit_5_and_the_old_file_intact(tmp_path: Path) -> None:
    old = b'{"previous": "session", "cycles": 400}\n'
    (tmp_path / "summary.json").write_bytes(old)
    res = _demo_under_limit(tmp_path, "--json")
    assert res.returncode == 5, res.stderr  # the documented "could not be written" code
    assert "Traceback" not in res.stderr
    summary = json.loads(res.stdout)  # --json prints the summary although the file could not be written
    assert summary["cycles"] == 400
    assert summary["error"].startswith(f"LOG_WRITE_FAILED: summary {tmp_path / 'summary.json'} not written")
    assert summary["summary_write_failed"] == "EFBIG: File too large"
    assert "summary" not in summary["outputs"]
    assert (tmp_path / "summary.json").read_bytes() == old  # never truncated, never half-written
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]  # no temporary file left

    res = _demo_under_limit(tmp_path)  # the human-readable run says it on stderr
    assert res.returncode == 5 and "Traceback" not in res.stderr
    assert "LOG_WRITE_FAILED: summary" in res.stderr and "EFBIG" in res.stderr, res.stderr
    assert (tmp_path / "summary.json").read_bytes() == old


def test_write_atomic_leaves_the_old_file_on_enospc(tmp_path: Path, monkeypatch) -> None:
    """ENOSPC in the middle of the data: the error is raised, the old file and directory unchanged."""
    import errno
    import os

    from anklebot_hil.io import atomic

    path = tmp_path / "summary.json"
    path.write_bytes(b"old")
    real_write = os.write

    def full(fd: int, data) -> int:
        if len(data) > 4:
            real_write(fd, bytes(data[:4]))  # a partial write, then the disk is full
            return 4
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(atomic.os, "write", full)
    try:
        atomic.write_atomic(path, b"new content, longer than the old")
    except OSError as exc:
        assert atomic.os_error_text(exc) == "ENOSPC: No space left on device"
    else:
        raise AssertionError("ENOSPC not raised")
    monkeypatch.undo()
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["summary.json"]
    atomic.write_atomic(path, b"new")
    assert path.read_bytes() == b"new" and path.stat().st_mode & 0o777 == 0o644
