"""Every counter the daemon keeps ends up in the session log too (issue #13: no silent failures)."""

from __future__ import annotations

from pathlib import Path

import orjson

from anklebot_hil.app.session import run_emulated
from anklebot_hil.device.profile import load_profile
from anklebot_hil.io.mcap_log import build_session_metadata
from anklebot_hil.io.mcap_recover import read_session_info
from anklebot_hil.io.outputs import Outputs


def test_final_status_with_every_counter_is_in_the_mcap(tmp_path: Path) -> None:
    profile = load_profile()
    md = build_session_metadata(profile, user=2, experiment=1, device_id="counters")
    out = Outputs(device_id="counters", log_dir=tmp_path, metadata=md, zenoh=False)
    res = run_emulated(
        profile, experiment=1, user=2, duration_s=1.0, outputs=out, faults=["drop:encoder@0.3+0.01"]
    )
    closed = out.close()
    info = read_session_info(closed["mcap"], topics=set())
    status = orjson.loads(info.metadata["final_status"]["status"])
    daemon = res.extras["daemon"]
    assert status["cycles"] == daemon.cycle_no == 2000
    # the frame counters, including the dropped encoder frames, are the daemon's final ones
    assert status["frames"] == daemon.status()["frames"]
    assert status["frames"]["sent"] > 2000 and status["frames"]["seq_gaps"]["encoder"] > 0
    for key in ("loop_timing", "staging", "safety", "bus_load"):
        assert key in status
