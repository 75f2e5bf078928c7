"""``benchmarks/foxglove_rate.py``'s outside Foxglove client, against the bridge on a real Zenoh stream
(a 2 kHz producer): it receives every 10th cycle, so the rate per topic is exactly 200 Hz of daemon
time; a lower rate on a live demo is the loop's skipped cycles, not the bridge (docs/dashboard.md)."""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest
from helpers.benchmark_import import import_benchmark
from helpers.dashlib import open_stack, serve

from anklebot_hil.app.dashboard.server import Dashboard
from anklebot_hil.io.streaming.session import free_loopback_port


def test_an_outside_client_gets_every_tenth_cycle_at_200_hz_of_daemon_time(tmp_path: Path) -> None:
    pytest.importorskip("foxglove", reason="foxglove-sdk not installed (pip install anklebot-hil[foxglove])")
    from anklebot_hil.app.dashboard.foxglove_bridge import FoxgloveBridge

    bench = import_benchmark("foxglove_rate")
    with open_stack(tmp_path) as stack:
        bridge = FoxgloveBridge("127.0.0.1", free_loopback_port(), every=10)

        async def main() -> dict:
            server = await serve(Dashboard(stack["feed"], bridges=[bridge]))
            try:
                return await bench.measure(f"ws://127.0.0.1:{bridge.port}/", 0.5, 3.0, 10)
            finally:
                await server.close()

        try:
            res = asyncio.run(main())
        finally:
            bridge.close()
    state = res["/state"]
    assert state["messages"] > 50 and state["cycles_fraction"] == 1.0, state
    assert state["per_daemon_s"] == pytest.approx(200.0, rel=1e-9)  # cycles 10 apart, 0.5 ms each
    for topic in ("/estimates", "/commands", "/timing", "/truth"):
        assert abs(res[topic]["messages"] - state["messages"]) <= 2, (topic, res[topic], state)
        assert res[topic]["per_daemon_s"] == pytest.approx(200.0, rel=1e-9), topic
