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
