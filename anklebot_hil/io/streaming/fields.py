"""How the per-cycle record (``record.RECORD_FIELDS``) is split into messages.

Shared by the Zenoh publisher (column batches) and the MCAP logger (one message per cycle and
channel). Fields appended to the record later land in ``/state`` automatically, an observer's
``est_*`` columns (appended by the observer bank) in the estimates. The layout-dependent tuples are
functions (the layout at call time); the old constant names still resolve, to the layout at lookup.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from anklebot_hil.core.record import BASE_FIELDS, COL, estimate_fields, record_fields

#: Integer-valued columns (sent as JSON integers when finite).
INT_FIELDS: frozenset[str] = frozenset(
    {"cycle", "experiment", "user", "mode", "motor_enabled", "flags", "severity", "emcy_code", "emcy_node"}
    | {f for f in BASE_FIELDS if f.startswith("seq_")}
)

SEVERITY_NAMES: tuple[str, ...] = ("ok", "warn", "limit", "stop")

# -- Zenoh batches (column-oriented; cycle of row i = seq_first + i) -----------------------------------
REFERENCE_FIELDS: tuple[str, ...] = ("tau_lc_nm", "true_tau_int_nm", "true_tau_a_nm")


def state_batch_fields() -> tuple[str, ...]:
    return tuple(f for f in record_fields() if f != "cycle" and not f.startswith("est_"))


def estimates_batch_fields() -> tuple[str, ...]:
    return ("t_s", *estimate_fields(), *REFERENCE_FIELDS)


# -- MCAP channels (one message per cycle; each starts with cycle, t_s) ---------------------------------
_KEY = ("cycle", "t_s")
TRUTH_FIELDS: tuple[str, ...] = tuple(f for f in BASE_FIELDS if f.startswith("true_"))


def mcap_row_topics() -> dict[str, tuple[str, ...]]:
    """MCAP topic -> the record columns of its messages (``/state`` takes every unassigned one)."""
    fields = record_fields()
    topics: dict[str, tuple[str, ...]] = {
        "/estimates": (*_KEY, *estimate_fields()),
        "/commands": (*_KEY, "tau_cmd_nm", "tau_ff_nm"),
        "/timing": (*_KEY, *(f for f in fields if f.startswith("seq_")), "lateness_s", "compute_s"),
        "/truth": (*_KEY, *TRUTH_FIELDS),
    }
    assigned = {f for fs in topics.values() for f in fs}
    return {"/state": (*_KEY, *(f for f in fields if f not in assigned)), **topics}


#: The low-rate JSON preview of a columnar log, the one per-cycle topic Foxglove decodes there.
PREVIEW_TOPIC = "/preview"


def preview_fields() -> tuple[str, ...]:
    """Fields of a ``/preview`` message: what a plot of the session needs (θ, θ_ref, the load cell,
    the command, every estimate, the true active torque, mode, flags)."""
    return (
        *_KEY, "experiment", "user", "mode", "theta_rad", "theta_ref_rad", "tau_lc_nm", "tau_cmd_nm",
        *estimate_fields(), "true_tau_a_nm", "flags", "severity",
    )  # fmt: skip


def message_builder(fields: tuple[str, ...]) -> Callable[..., dict[str, Any]]:
    """``build(v0, v1, ...) -> {fields[0]: v0, ...}`` (field order kept): one MCAP message per cycle
    and channel. A dict display generated once per channel, with the names as constants, costs a
    quarter of ``dict(zip(fields, values))`` per message (0.7 vs 2.6 µs for /state's 16 fields), and
    the logger builds five messages per cycle."""
    args = [f"v{i}" for i in range(len(fields))]
    items = ", ".join(f"{f!r}: {a}" for f, a in zip(fields, args, strict=True))
    ns: dict[str, Any] = {}
    exec(f"def build({', '.join(args)}):\n    return {{{items}}}\n", ns)  # noqa: S102 - names are repr'd
    build = ns["build"]
    build.__qualname__ = build.__name__ = "build_message"
    return build


def __getattr__(name: str) -> object:
    if name == "STATE_BATCH_FIELDS":
        return state_batch_fields()
    if name == "ESTIMATES_BATCH_FIELDS":
        return estimates_batch_fields()
    if name == "MCAP_ROW_TOPICS":
        return mcap_row_topics()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def columns_json(rows: np.ndarray, fields: tuple[str, ...]) -> list[list]:
    """Columns of ``rows`` as Python lists (ints for finite integer columns, NaN stays float)."""
    out = []
    for f in fields:
        col = rows[:, COL[f]]
        if f in INT_FIELDS and np.isfinite(col).all():
            out.append(col.astype(np.int64).tolist())
        else:
            out.append(col.tolist())
    return out


def flag_names_of(flags: int, names: dict[int, str] | None) -> list[str]:
    """Names of the set bits of a flag word (``bit<k>`` for bits without a name)."""
    out = []
    k = 0
    while flags:
        if flags & 1:
            bit = 1 << k
            out.append(names.get(bit, f"bit{k}") if names else f"bit{k}")
        flags >>= 1
        k += 1
    return out


def severity_name(sev: int) -> str:
    return SEVERITY_NAMES[sev] if 0 <= sev < len(SEVERITY_NAMES) else f"sev{sev}"
