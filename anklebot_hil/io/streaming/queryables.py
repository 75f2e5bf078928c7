"""Zenoh queryables served from their own threads: ``status`` and ``cmd/<verb>``.

Each queryable uses Zenoh's FIFO handler and a dedicated Python thread that ``recv()``s queries, so
a command waiting for the loop (up to the inbox timeout) never blocks Zenoh's network threads or the
``status`` queryable. Undeclaring the queryable closes its channel, which ends the thread.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import orjson
import zenoh

from anklebot_hil.io.ports import CommandSink
from anklebot_hil.io.streaming.keys import Keys

log = logging.getLogger(__name__)
_JSON = zenoh.Encoding.APPLICATION_JSON
_OPTS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def _default(obj: Any) -> Any:
    if hasattr(obj, "model_dump"):
        return obj.model_dump(mode="json")
    return str(obj)


def dumps(obj: Any) -> bytes:
    """orjson with numpy, enums, pydantic models; anything else as ``str``."""
    return orjson.dumps(obj, default=_default, option=_OPTS)


class QueryServer:
    """One queryable + one thread calling ``handler(query) -> bytes`` and replying with JSON."""

    def __init__(
        self, session: zenoh.Session, key_expr: str, handler: Callable[[zenoh.Query], bytes], name: str
    ):
        self.key_expr = key_expr
        self._handler = handler
        self._queryable = session.declare_queryable(key_expr)
        self.served = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        handler = self._queryable.handler
        while True:
            try:
                query = handler.recv()
            except zenoh.ZError:
                return  # channel closed: undeclared
            try:
                payload = self._handler(query)
                query.reply(query.key_expr, payload, encoding=_JSON)
                self.served += 1
            except Exception as exc:
                self.errors += 1
                log.exception("query on %s failed", self.key_expr)
                with contextlib.suppress(zenoh.ZError):
                    query.reply_err(
                        dumps({"ok": False, "error": f"{type(exc).__name__}: {exc}"}), encoding=_JSON
                    )
            finally:
                query.drop()

    def close(self, timeout_s: float = 2.0) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._queryable.undeclare()
        self._thread.join(timeout_s)


def _payload_bytes(query: zenoh.Query) -> bytes:
    p = query.payload
    return p.to_bytes() if p is not None else b""


def command_handler(keys: Keys, inbox: CommandSink) -> Callable[[zenoh.Query], bytes]:
    """``anklebot/<id>/cmd/<verb>`` -> :meth:`CommandInbox.submit` (validation in this thread)."""

    def handle(query: zenoh.Query) -> bytes:
        verb = keys.verb_of(str(query.key_expr))
        return dumps(inbox.submit(verb, _payload_bytes(query)))

    return handle


def status_handler(
    keys: Keys, status: Callable[[], dict] | None, streaming: Callable[[], dict]
) -> Callable[[zenoh.Query], bytes]:
    """``anklebot/<id>/status`` -> daemon ``status()`` snapshot + streaming counters."""

    def handle(query: zenoh.Query) -> bytes:
        out: dict[str, Any] = dict(status()) if status is not None else {}
        out["device_id"] = keys.device_id
        out["time_unix_s"] = time.time()
        out["streaming"] = streaming()
        return dumps(out)

    return handle
