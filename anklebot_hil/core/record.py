"""The per-cycle record and the preallocated ring that hands it off the hot loop.

The loop writes one row of float64 per cycle into a preallocated ring (no allocation); in the
service the ring is in shared memory (``io.shm.SharedRecordRing``) and the I/O process's MCAP logger
and Zenoh publisher read it, each with its own read cursor. A reader
that falls more than ``capacity`` rows behind loses rows: they are counted, never silent.
"""

from __future__ import annotations

import hashlib
import threading

import numpy as np

#: The columns that are not observer estimates, before the paper's estimates (units in the names).
HEAD_FIELDS: tuple[str, ...] = (
    "cycle",
    "t_s",  # controller time since start (simulated in lockstep, monotonic in realtime)
    "experiment",
    "user",
    "mode",  # profile.Mode
    "theta_ref_rad",
    "dtheta_ref_rad_s",
    "theta_rad",  # from the encoder
    "dtheta_rad_s",  # differentiated + low-passed
    "tau_r_nm",  # robot torque measured from the motor current
    "tau_cmd_nm",  # commanded torque after supervisor and saturation
    "tau_ff_nm",  # friction + gravity feed-forward part of the command
    "tau_lc_nm",  # load-cell interaction torque (reference for interaction estimators)
    "motor_enabled",
    "kv_nm_per_rad",
    "bv_nms_per_rad",
)
#: The columns between the paper's estimates and the other observers' ones.
MIDDLE_FIELDS: tuple[str, ...] = (
    "true_theta_rad",  # emulator ground truth (NaN on a real robot)
    "true_dtheta_rad_s",
    "true_tau_int_nm",
    "true_tau_a_nm",
    "flags",  # safety flag bitmask (integer-valued)
    "severity",  # 0 ok, 1 warn, 2 limit, 3 stop
    "seq_enc",
    "seq_cur",
    "seq_lc",
    "seq_cmd",
    "lateness_s",
    "compute_s",
    # the device's last emergency (CANopen EMCY: error code and node id; 0 = none since the device's
    # error reset), for the /safety event log; always 0 on the dbc hardware
    "emcy_code",
    "emcy_node",
)


def layout(paper: tuple[str, ...] | list[str], others: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """A record layout: on-the-wire / on-disk column order, with the paper's estimate columns in the
    middle and the other observers' after ``compute_s`` (the observer catalog's
    :meth:`~anklebot_hil.observers.catalog.Catalog.record_fields`)."""
    return (*HEAD_FIELDS, *paper, *MIDDLE_FIELDS, *others)


#: The default observer catalog's layout (``observers.catalog.DEFAULT.record_fields()``, which a
#: test holds equal), in force until a catalog is put in force (:func:`adopt_fields`).
BASE_FIELDS: tuple[str, ...] = layout(
    (
        "est_gmo_int_nm",
        "est_kf_int_nm",
        "est_kfm_int_nm",
        "est_gmo_act_nm",
        "est_kf_act_nm",
        "est_kfm_act_nm",
    ),
    ("est_sakf_int_nm", "est_sakf_act_nm"),
)
#: The layout in force in this process.
_fields: list[tuple[str, ...]] = [BASE_FIELDS]
#: Column name -> index in the layout in force. Updated in place by :func:`adopt_fields`, so that a
#: module's ``from record import COL`` sees it; the non-estimate columns never move.
COL: dict[str, int] = {name: i for i, name in enumerate(BASE_FIELDS)}


def record_fields() -> tuple[str, ...]:
    """All columns in force, in record order."""
    return _fields[0]


def n_fields() -> int:
    """Width of a record row."""
    return len(_fields[0])


def estimate_fields() -> tuple[str, ...]:
    """The ``est_*`` columns in record order (the observer catalog's instances)."""
    return tuple(f for f in record_fields() if f.startswith("est_"))


def adopt_fields(fields: tuple[str, ...] | list[str]) -> None:
    """Put the layout ``fields`` in force (the observer catalog's, or the I/O child's parent's).

    Build rings and loggers afterwards. Refused if a non-estimate column would move (modules index
    those once) or a column repeats."""
    fields = tuple(fields)
    if len(set(fields)) != len(fields):
        raise ValueError(f"record layout repeats a column: {fields}")
    moved = [
        f for f in BASE_FIELDS if not f.startswith("est_") and (f not in fields or fields.index(f) != COL[f])
    ]
    if moved:
        raise ValueError(f"record layout moves the columns {', '.join(moved)} (estimates only may change)")
    _fields[0] = fields
    COL.clear()
    COL.update({name: i for i, name in enumerate(fields)})


def records_digest(records: np.ndarray) -> str:
    """sha256 (hex) of a session's records with the wall-clock ``compute_s`` column zeroed: equal for
    two runs whose every other value is bit-identical (pure vs compiled build, replay, determinism)."""
    r = np.array(records, dtype=np.float64, order="C")  # a copy: the caller's array is not touched
    r[:, COL["compute_s"]] = 0.0
    return hashlib.sha256(r.tobytes()).hexdigest()


def __getattr__(name: str) -> object:
    """``RECORD_FIELDS``, ``N_FIELDS``, ``ESTIMATE_FIELDS``: the layout at the time of the lookup."""
    if name == "RECORD_FIELDS":
        return record_fields()
    if name == "N_FIELDS":
        return n_fields()
    if name == "ESTIMATE_FIELDS":
        return estimate_fields()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class RecordRing:
    """Single-producer, multi-consumer ring of records (rows of float64)."""

    def __init__(self, capacity: int = 1 << 15) -> None:
        self.capacity = capacity
        # every page written here, before any loop runs: np.zeros leaves them unmapped, and the loop's
        # first write into each 2 MiB (a transparent huge page: 7 282 rows) faulted it in, a ~3 ms stall
        # and up to 7 late cycles in realtime (docs/hot-path.md, "The pieces")
        self.buf = np.empty((capacity, n_fields()), dtype=np.float64)
        self.buf.fill(0.0)
        self.head = 0  # rows written so far (monotonic)
        self._lock = threading.Lock()

    def slot(self) -> np.ndarray:
        """The row to fill for the next record (a view; fill it, then call :meth:`commit`)."""
        return self.buf[self.head % self.capacity]

    def commit(self) -> None:
        self.head += 1

    def reader(self) -> RingReader:
        return RingReader(self)


class RingReader:
    """One consumer's cursor; :meth:`read` copies out what is new (off the hot loop)."""

    def __init__(self, ring: RecordRing) -> None:
        self.ring = ring
        self.tail = ring.head
        self.dropped = 0

    def read(self, max_rows: int | None = None) -> np.ndarray:
        ring = self.ring
        head = ring.head
        behind = head - self.tail
        if behind > ring.capacity - 1:
            lost = behind - (ring.capacity - 1)
            self.dropped += lost
            self.tail += lost
            behind = head - self.tail
        if max_rows is not None:
            behind = min(behind, max_rows)
        if behind <= 0:
            return ring.buf[:0].copy()
        start = self.tail % ring.capacity
        end = start + behind
        if end <= ring.capacity:
            out = ring.buf[start:end].copy()
        else:
            out = np.concatenate((ring.buf[start:], ring.buf[: end - ring.capacity]))
        self.tail += behind
        return out
