"""Zenoh key expressions of one daemon: everything lives under ``anklebot/<device_id>/``."""

from __future__ import annotations

from dataclasses import dataclass

ROOT = "anklebot"
_FORBIDDEN = set("/*$?#@ ")


def check_device_id(device_id: str) -> str:
    """A device id is one key chunk: non-empty, no ``/ * $ ? # @`` or spaces."""
    if not device_id or any(c in _FORBIDDEN for c in device_id):
        raise ValueError(f"device id {device_id!r} must be a non-empty key chunk without '/*$?#@ '")
    return device_id


@dataclass(frozen=True)
class Keys:
    """All key expressions of one device (``anklebot/<device_id>/...``)."""

    device_id: str

    def __post_init__(self) -> None:
        check_device_id(self.device_id)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.device_id}"

    @property
    def state(self) -> str:
        return f"{self.prefix}/state"

    @property
    def estimates(self) -> str:
        return f"{self.prefix}/estimates"

    @property
    def safety(self) -> str:
        return f"{self.prefix}/safety"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    @property
    def alive(self) -> str:
        return f"{self.prefix}/alive"

    @property
    def cmd_prefix(self) -> str:
        return f"{self.prefix}/cmd"

    @property
    def cmd_any(self) -> str:
        """The one queryable serving every ``cmd/<verb>`` (unknown verbs get an error reply)."""
        return f"{self.cmd_prefix}/*"

    def cmd(self, verb: str) -> str:
        return f"{self.cmd_prefix}/{verb}"

    def verb_of(self, key_expr: str) -> str:
        """The verb of a ``.../cmd/<verb>`` key ("" if the key is not under ``cmd/``)."""
        head = self.cmd_prefix + "/"
        return key_expr[len(head) :] if key_expr.startswith(head) else ""
