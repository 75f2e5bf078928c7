"""What the daemon answers and records about a command: the reply, its outcome, the JSON schemas.

Replies are JSON objects ``{"ok": bool, "verb": str, "error": reason?, "result": {...}?}``; each
received command ends in one outcome of :data:`OUTCOMES`. The schemas (request payloads, replies,
MCAP ``/command_audit`` records) are published with the streaming schemas (io/streaming/schema.py).
"""

from __future__ import annotations

from typing import Any

from anklebot_hil.commands.parsing import VERBS, observer_algorithm
from anklebot_hil.observers import bank

OUTCOMES = ("applied", "refused", "rejected", "expired")


def reply(verb: str, ok: bool, *, error: str | None = None, result: Any = None) -> dict:
    out: dict[str, Any] = {"ok": ok, "verb": verb}
    if error is not None:
        out["error"] = error
    if result is not None:
        out["result"] = result
    return out


def outcome_of(rep: dict) -> str:
    """``applied`` / ``refused`` / ``rejected`` / ``expired`` of a loop reply."""
    if rep.get("ok"):
        return "applied"
    err = str(rep.get("error", ""))
    if err.startswith(("expired", "timeout")):
        return "expired"
    if err.startswith("busy"):
        return "rejected"
    return "refused"


def request_schema() -> dict:
    """JSON Schema (2020-12) of command request payloads, one ``$defs`` entry per verb."""
    defs: dict[str, Any] = {}
    for verb, model in VERBS.items():
        s = model.model_json_schema()
        s.pop("title", None)
        s["additionalProperties"] = False
        for prop in s.get("properties", {}).values():
            prop.pop("title", None)
        defs[verb] = s
    # bounds of set_observer_param.value depend on (observer, param): one if/then per pair
    rules = []
    defs["set_observer_param"]["properties"]["observer"]["enum"] = list(bank.names())
    for algo, table in bank.param_bounds().items():
        obs = [o for o in bank.names() if observer_algorithm(o) == algo]
        rules.append(
            {
                "if": {"properties": {"observer": {"enum": obs}}, "required": ["observer"]},
                "then": {"properties": {"param": {"enum": sorted(table)}}},
            }
        )
        for param, (lo, hi) in table.items():
            rules.append(
                {
                    "if": {
                        "properties": {"observer": {"enum": obs}, "param": {"const": param}},
                        "required": ["observer", "param"],
                    },
                    "then": {"properties": {"value": {"minimum": lo, "maximum": hi}}},
                }
            )
    defs["set_observer_param"]["allOf"] = rules
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": "https://anklebot-hil/schemas/command_request.json",
        "title": "anklebot-hil command request payload (query payload of anklebot/<id>/cmd/<verb>)",
        "description": "Validate with {'$ref': '#/$defs/<verb>'}; an empty payload means {}.",
        "$defs": defs,
    }


def reply_schema() -> dict:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": "https://anklebot-hil/schemas/command_reply.json",
        "title": "anklebot-hil command reply",
        "type": "object",
        "required": ["ok", "verb"],
        "additionalProperties": False,
        "properties": {
            "ok": {"type": "boolean"},
            "verb": {"type": "string"},
            "error": {"type": "string", "description": "why the command was rejected/refused"},
            "result": {
                "type": "object",
                "properties": {"args": {"type": "object"}, "message": {"type": "string"}},
                "required": ["args", "message"],
            },
        },
        "if": {"properties": {"ok": {"const": False}}},
        "then": {"required": ["error"]},
        "else": {"required": ["result"]},
    }


def audit_schema() -> dict:
    """JSON Schema of one MCAP ``/command_audit`` message (a :class:`CommandGate` audit record)."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "anklebot-hil MCAP /command_audit (every command the daemon's gate saw, any outcome)",
        "type": "object",
        "required": ["t_unix_s", "latency_s", "identity", "verb", "args", "outcome", "reply"],
        "additionalProperties": False,
        "properties": {
            "t_unix_s": {"type": "number", "description": "when the reply went out (wall clock)"},
            "latency_s": {"type": "number", "description": "hand-over by Zenoh -> reply"},
            "identity": {
                "type": "object",
                "required": ["user", "zid", "verified", "claimed"],
                "properties": {
                    "user": {
                        "type": ["string", "null"],
                        "description": "usrpwd user / cert CN the ACL admitted the command's key from",
                    },
                    "zid": {"type": ["string", "null"], "description": "sender's Zenoh id (attachment)"},
                    "verified": {
                        "type": "boolean",
                        "description": "user authenticated and zid a peer connected to the daemon",
                    },
                    "claimed": {"type": ["string", "null"], "description": "user the command's key names"},
                },
            },
            "verb": {"type": "string"},
            "args": {"type": "object"},
            "outcome": {"enum": list(OUTCOMES)},
            "reply": {"type": "object"},
        },
    }
