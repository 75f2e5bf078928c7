"""Zenoh key expressions of one daemon: everything lives under ``anklebot/<device_id>/``."""

from __future__ import annotations

from dataclasses import dataclass

ROOT = "anklebot"
#: the default config's one operator (``io.security.credentials.OPERATOR_USER``)
DEFAULT_OPERATOR = "operator"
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
        """The one queryable serving every ``cmd/<verb>[/<user>]`` (unknown verbs get an error reply)."""
        return f"{self.cmd_prefix}/**"

    def cmd_lane(self, verb: str) -> str:
        """The queryable of one verb, whoever sends it (the stop lane)."""
        return f"{self.cmd_prefix}/{verb}/**"

    def cmd(self, verb: str, user: str = DEFAULT_OPERATOR) -> str:
        """Where ``user`` sends ``verb``: ``.../cmd/<verb>/<user>``. Zenoh's access control admits a
        query on it only from a peer authenticated as ``user`` (docs/security.md)."""
        return f"{self.cmd_prefix}/{verb}/{user}"

    def _cmd_chunks(self, key_expr: str) -> list[str]:
        head = self.cmd_prefix + "/"
        return key_expr[len(head) :].split("/") if key_expr.startswith(head) else [""]

    def verb_of(self, key_expr: str) -> str:
        """The verb of a ``.../cmd/<verb>[/...]`` key ("" if the key is not under ``cmd/``)."""
        return self._cmd_chunks(key_expr)[0]

    def sender_of(self, key_expr: str) -> str | None:
        """The user named by a ``.../cmd/<verb>/<user>`` key (None for ``.../cmd/<verb>``); anything
        else after the verb (more chunks, wildcards) is returned whole, for the gate to refuse."""
        rest = self._cmd_chunks(key_expr)[1:]
        return "/".join(rest) if rest else None
