"""Zenoh streaming of the per-cycle record: publisher (a thread of the I/O process), queryables, liveliness.

See docs/streaming.md for key expressions, payloads and schemas.
"""

from anklebot_hil.io.streaming.keys import Keys
from anklebot_hil.io.streaming.publisher import Publisher
from anklebot_hil.io.streaming.schema import load_schema
from anklebot_hil.io.streaming.session import DEFAULT_CONFIG_PATH, client_config, load_config

__all__ = ["DEFAULT_CONFIG_PATH", "Keys", "Publisher", "client_config", "load_config", "load_schema"]
