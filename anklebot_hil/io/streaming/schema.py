"""JSON Schemas (draft 2020-12) of every streamed / logged message, generated from the field lists.

The checked-in files in ``anklebot_hil/schemas/`` are the output of :func:`build_schemas`
(regenerate with ``python -m anklebot_hil.io.streaming.schema``; a test checks they are current).
"""

from __future__ import annotations

import json
from functools import cache
from importlib.resources import files
from pathlib import Path
from typing import Any

import jsonschema

from anklebot_hil.commands.replies import reply_schema, request_schema
from anklebot_hil.device.resources import SCHEMA_DIR
from anklebot_hil.io.streaming.fields import (
    INT_FIELDS,
    PREVIEW_TOPIC,
    SEVERITY_NAMES,
    estimates_batch_fields,
    mcap_row_topics,
    preview_fields,
    state_batch_fields,
)

DRAFT = "https://json-schema.org/draft/2020-12/schema"

_UNITS = (
    ("_nms_per_rad", "N m s/rad"),
    ("_nm_per_rad", "N m/rad"),
    ("_rad_s", "rad/s"),
    ("_rad", "rad"),
    ("_nm", "N m"),
    ("_s", "s"),
)


def unit_of(field: str) -> str:
    for suffix, unit in _UNITS:
        if field.endswith(suffix):
            return unit
    return "1"


def _scalar(field: str) -> dict:
    t = "integer" if field in INT_FIELDS else "number"
    return {"type": [t, "null"], "description": f"{field} [{unit_of(field)}]; null = NaN / not available"}


def _column(field: str) -> dict:
    return {"type": "array", "items": _scalar(field), "description": f"{field} per cycle [{unit_of(field)}]"}


def _batch(name: str, fields: tuple[str, ...], doc: str) -> dict:
    props: dict[str, Any] = {
        "device_id": {"type": "string"},
        "batch_seq": {"type": "integer", "minimum": 0, "description": "+1 per message on this key"},
        "seq_first": {"type": "integer", "minimum": 0, "description": "cycle number of row 0"},
        "count": {"type": "integer", "minimum": 1, "description": "rows; cycle of row i = seq_first + i"},
        "dropped_total": {"type": "integer", "minimum": 0, "description": "rows the publisher lost so far"},
    }
    props.update({f: _column(f) for f in fields})
    return {
        "$schema": DRAFT,
        "$id": f"https://anklebot-hil/schemas/{name}.json",
        "title": f"anklebot-hil {name}",
        "description": doc,
        "type": "object",
        "required": list(props),
        "properties": props,
        "additionalProperties": False,
    }


def _safety() -> dict:
    return {
        "$schema": DRAFT,
        "$id": "https://anklebot-hil/schemas/safety.json",
        "title": "anklebot-hil safety flags",
        "description": "Published on every change of flags/severity and at 10 Hz (reason 'periodic').",
        "type": "object",
        "required": [
            "device_id",
            "seq",
            "reason",
            "cycle",
            "t_s",
            "flags",
            "active",
            "severity",
            "severity_name",
            "latched",
        ],
        "additionalProperties": False,
        "properties": {
            "device_id": {"type": "string"},
            "seq": {"type": "integer", "minimum": 0, "description": "+1 per safety message"},
            "reason": {"enum": ["change", "periodic"]},
            "cycle": {"type": "integer", "minimum": 0},
            "t_s": {"type": "number", "description": "controller time [s]"},
            "flags": {"type": "integer", "minimum": 0, "description": "safety flag bitmask"},
            "active": {"type": "array", "items": {"type": "string"}, "description": "names of set flags"},
            "severity": {"type": "integer", "minimum": 0},
            "severity_name": {"type": "string", "description": "/".join(SEVERITY_NAMES)},
            "latched": {
                "type": ["boolean", "null"],
                "description": "fault latched until reset_faults; null = unknown",
            },
            "emcy": {
                "type": "object",
                "description": "the device's last emergency (CANopen EMCY), present while one stands",
                "required": ["code", "code_hex", "node"],
                "additionalProperties": False,
                "properties": {
                    "code": {"type": "integer", "minimum": 1, "maximum": 65535, "description": "error code"},
                    "code_hex": {"type": "string", "description": "error code, 0xHHHH (CiA 301 table)"},
                    "node": {"type": "integer", "minimum": 0, "maximum": 127, "description": "node id"},
                },
            },
        },
    }


def _status() -> dict:
    num = {"type": ["number", "null"]}
    return {
        "$schema": DRAFT,
        "$id": "https://anklebot-hil/schemas/status.json",
        "title": "anklebot-hil status (reply of anklebot/<id>/status)",
        "description": "The daemon's status() snapshot plus 'streaming' counters. Daemon keys are optional.",
        "type": "object",
        "required": ["device_id", "time_unix_s", "streaming"],
        "properties": {
            "device_id": {"type": "string"},
            "time_unix_s": {"type": "number"},
            "mode": {"type": ["string", "integer", "null"]},
            "experiment": {"type": ["integer", "null"]},
            "user": {"type": ["integer", "string", "null"]},
            "profile": {"type": ["string", "null"]},
            "uptime_s": num,
            "loop": {"type": "object", "description": "loop timing (period, lateness, compute, overruns)"},
            "bus_load": {"type": ["number", "object", "null"]},
            "counters": {"type": "object"},
            "streaming": {
                "type": "object",
                "required": ["uptime_s", "rows", "dropped", "batches", "safety_messages", "put_errors"],
                "properties": {
                    "uptime_s": {"type": "number"},
                    "rows": {"type": "integer", "minimum": 0},
                    "dropped": {"type": "integer", "minimum": 0},
                    "batches": {"type": "object", "additionalProperties": {"type": "integer"}},
                    "safety_messages": {"type": "integer", "minimum": 0},
                    "put_errors": {"type": "integer", "minimum": 0},
                    "commands": {"type": ["object", "null"]},
                },
            },
        },
    }


def _mcap_row(topic: str, fields: tuple[str, ...]) -> dict:
    return {
        "$schema": DRAFT,
        "title": f"anklebot-hil MCAP {topic} (one message per cycle; log_time = t_s in ns)",
        "type": "object",
        "required": list(fields),
        "additionalProperties": False,
        "properties": {f: _scalar(f) for f in fields},
    }


def _mcap_can() -> dict:
    return {
        "$schema": DRAFT,
        "title": "anklebot-hil MCAP raw CAN frame (/can/rx, /can/tx)",
        "type": "object",
        "required": ["t_s", "id", "id_hex", "dlc", "data_hex"],
        "additionalProperties": False,
        "properties": {
            "t_s": {"type": "number", "description": "frame time [s] (controller clock)"},
            "id": {"type": "integer", "minimum": 0},
            "id_hex": {"type": "string"},
            "dlc": {"type": "integer", "minimum": 0, "maximum": 64, "description": "data length [bytes]"},
            "data_hex": {"type": "string"},
        },
    }


def _mcap_operator() -> dict:
    return {
        "$schema": DRAFT,
        "title": "anklebot-hil MCAP /operator (commands applied or refused by the loop)",
        "type": "object",
        "required": ["t_s", "verb", "args", "reply"],
        "additionalProperties": False,
        "properties": {
            "t_s": {"type": ["number", "null"]},
            "verb": {"type": "string"},
            "args": {"type": "object"},
            "reply": {"type": "object"},
        },
    }


def _mcap_command_audit() -> dict:
    from anklebot_hil.commands.replies import audit_schema  # io -> commands only; no cycle

    return audit_schema()


def build_schemas() -> dict[str, dict]:
    """file name -> schema."""
    out = {
        "state_batch.json": _batch(
            "state_batch", state_batch_fields(), "anklebot/<id>/state: column batch of per-cycle state."
        ),
        "estimates_batch.json": _batch(
            "estimates_batch",
            estimates_batch_fields(),
            "anklebot/<id>/estimates: column batch of the observer estimates and their references.",
        ),
        "safety.json": _safety(),
        "status.json": _status(),
        "command_request.json": request_schema(),
        "command_reply.json": reply_schema(),
        "mcap_can.json": _mcap_can(),
        "mcap_operator.json": _mcap_operator(),
        "mcap_command_audit.json": _mcap_command_audit(),
    }
    for topic, fields in mcap_row_topics().items():
        out[f"mcap_{topic.strip('/')}.json"] = _mcap_row(topic, fields)
    preview = _mcap_row(PREVIEW_TOPIC, preview_fields())
    preview["title"] = (
        f"anklebot-hil MCAP {PREVIEW_TOPIC} (every n-th cycle of a columnar log, for Foxglove's plots; "
        "log_time = t_s in ns)"
    )
    out["mcap_preview.json"] = preview
    return out


@cache
def load_schema(name: str) -> dict:
    """A checked-in schema by file name (e.g. ``"state_batch.json"``)."""
    return json.loads(files("anklebot_hil").joinpath("schemas", name).read_text())


@cache
def validator(name: str) -> jsonschema.Draft202012Validator:
    """A cached validator for a checked-in schema (``validator(name).validate(msg)``)."""
    schema = load_schema(name)
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def write_schemas(directory: Path = SCHEMA_DIR) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, schema in build_schemas().items():
        p = directory / name
        p.write_text(json.dumps(schema, indent=2) + "\n")
        paths.append(p)
    return paths


if __name__ == "__main__":
    for p in write_schemas():
        print(p)
