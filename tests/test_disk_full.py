"""A log that cannot be written (file-size limit = disk full for the writer): the loop goes on,
the logger stops cleanly with what it has, the file is recoverable, the summary says so (issue #16)."""

from __future__ import annotations

import multiprocessing as mp
import resource
from pathlib import Path

from anklebot_hil.io.mcap_recover import read_session_info, recover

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
    assert stats["rows_not_logged"] > 0  # the ring kept moving after the log stopped
    path = Path(stats["path"])
    assert path.stat().st_size <= LIMIT_BYTES
    info = read_session_info(path)
    assert not info.complete and info.error is not None  # unfinished: what was flushed is there
    rep = recover(path, tmp_path / "recovered.mcap")
    n = rep.messages["/state"]
    assert 0 < n < 4000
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
