"""Zenoh batches -> the Foxglove WebSocket protocol (``foxglove-sdk``), channels named like the MCAP's.

The column batches are split back into one message per cycle on ``/state``, ``/estimates``,
``/commands``, ``/timing`` and ``/truth`` (fields and JSON schemas exactly as
:mod:`anklebot_hil.io.mcap_log` writes them), and the ``safety`` messages go to ``/safety``, so a
Foxglove layout made for a recorded session works live. Every ``every``-th cycle the loop runs is sent
(default 10: 200 Hz per topic while the loop holds 2 kHz, less when a loaded host makes it skip
deadlines; ``--foxglove-every 1`` for all), the decimation the page uses too
(``benchmarks/foxglove_rate.py`` measures it; docs/dashboard.md).
Log time = the cycle's controller time, as in the MCAP.
"""

from __future__ import annotations

import math
from typing import Any

import orjson

from anklebot_hil.io.streaming.fields import TRUTH_FIELDS, mcap_row_topics
from anklebot_hil.io.streaming.schema import build_schemas

#: MCAP topic -> schema file (the same mapping :class:`McapLogger` registers).
TOPIC_SCHEMAS: dict[str, str] = {
    **{t: f"mcap_{t.strip('/')}.json" for t in mcap_row_topics()},
    "/safety": "safety.json",
}


def _at(msg: dict[str, Any], f: str, i: int) -> Any:
    col = msg.get(f)
    return col[i] if isinstance(col, list) and i < len(col) else None


def schema_name(schema_file: str) -> str:
    return f"anklebot_hil.{schema_file.removesuffix('.json')}"


class FoxgloveBridge:
    """Owns a ``foxglove`` WebSocket server and one channel per MCAP topic."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, every: int = 10) -> None:
        import foxglove  # optional dependency: pip install anklebot-hil[foxglove]

        if every < 1:
            raise ValueError("--foxglove-every must be >= 1")
        self.every = every
        self.context = foxglove.Context()
        schemas = build_schemas()
        self.channels: dict[str, Any] = {
            topic: foxglove.Channel(
                topic,
                schema=foxglove.Schema(
                    name=schema_name(sf), encoding="jsonschema", data=orjson.dumps(schemas[sf])
                ),
                message_encoding="json",
                context=self.context,
            )
            for topic, sf in TOPIC_SCHEMAS.items()
        }
        self.server = foxglove.start_server(name="anklebot-hil", host=host, port=port, context=self.context)
        self.port = self.server.port
        self.sent = dict.fromkeys(self.channels, 0)

    def close(self) -> None:
        self.server.stop()

    def feed(self, kind: str, msg: dict[str, Any]) -> None:
        if kind == "safety":
            self._log("/safety", msg, msg.get("t_s"))
            return
        try:
            first, count = int(msg["seq_first"]), int(msg["count"])
        except (KeyError, TypeError, ValueError):
            return
        topics = (
            ("/estimates",)
            if kind == "estimates"
            else tuple(t for t in mcap_row_topics() if t != "/estimates")
        )
        t_col = msg.get("t_s")
        row_topics = mcap_row_topics()
        for i in range((-first) % self.every, count, self.every):
            cycle = first + i
            t = t_col[i] if isinstance(t_col, list) and i < len(t_col) else None
            for topic in topics:
                fields = row_topics[topic]
                if topic == "/truth" and all(_at(msg, f, i) is None for f in TRUTH_FIELDS):
                    continue  # like the MCAP: /truth only on cycles with emulator ground truth
                row = {"cycle": cycle, "t_s": t}
                for f in fields[2:]:
                    row[f] = _at(msg, f, i)
                self._log(topic, row, t)

    def _log(self, topic: str, row: dict[str, Any], t: Any) -> None:
        ns = int(round(t * 1e9)) if isinstance(t, int | float) and math.isfinite(t) and t >= 0 else None
        self.channels[topic].log(orjson.dumps(row), log_time=ns)
        self.sent[topic] += 1
