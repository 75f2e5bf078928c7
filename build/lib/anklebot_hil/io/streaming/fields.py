"""How the per-cycle record (``record.RECORD_FIELDS``) is split into messages.

Shared by the Zenoh publisher (column batches) and the MCAP logger (one message per cycle and
channel). Fields appended to ``RECORD_FIELDS`` later land in ``/state`` automatically.
"""

from __future__ import annotations

import numpy as np

from anklebot_hil.core.record import COL, ESTIMATE_FIELDS, RECORD_FIELDS

#: Integer-valued columns (sent as JSON integers when finite).
INT_FIELDS: frozenset[str] = frozenset(
    {"cycle", "experiment", "user", "mode", "motor_enabled", "flags", "severity"}
    | {f for f in RECORD_FIELDS if f.startswith("seq_")}
)

SEVERITY_NAMES: tuple[str, ...] = ("ok", "warn", "limit", "stop")

# -- Zenoh batches (column-oriented; cycle of row i = seq_first + i) -----------------------------------
REFERENCE_FIELDS: tuple[str, ...] = ("tau_lc_nm", "true_tau_int_nm", "true_tau_a_nm")
STATE_BATCH_FIELDS: tuple[str, ...] = tuple(
    f for f in RECORD_FIELDS if f != "cycle" and not f.startswith("est_")
)
ESTIMATES_BATCH_FIELDS: tuple[str, ...] = ("t_s", *ESTIMATE_FIELDS, *REFERENCE_FIELDS)

# -- MCAP channels (one message per cycle; each starts with cycle, t_s) ---------------------------------
_KEY = ("cycle", "t_s")
MCAP_ROW_TOPICS: dict[str, tuple[str, ...]] = {
    "/estimates": (*_KEY, *ESTIMATE_FIELDS),
    "/commands": (*_KEY, "tau_cmd_nm", "tau_ff_nm"),
    "/timing": (*_KEY, *(f for f in RECORD_FIELDS if f.startswith("seq_")), "lateness_s", "compute_s"),
    "/truth": (*_KEY, *(f for f in RECORD_FIELDS if f.startswith("true_"))),
}
_assigned = {f for fields in MCAP_ROW_TOPICS.values() for f in fields}
MCAP_ROW_TOPICS = {
    "/state": (*_KEY, *(f for f in RECORD_FIELDS if f not in _assigned)),
    **MCAP_ROW_TOPICS,
}
del _assigned
TRUTH_FIELDS: tuple[str, ...] = MCAP_ROW_TOPICS["/truth"][2:]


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
