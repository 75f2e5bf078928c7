"""The emulator's sim channel across processes: ground truth and the patient's display in shared memory.

The realtime demo's emulator process (:mod:`anklebot_hil.app.emulator_process`) and the daemon need
what no real robot sends: the plant's ground truth for the records (never read for control) and the
reference the simulated patient sees. In one process the daemon calls the firmware object (the
:class:`~anklebot_hil.loop.ports.SimLink` protocol). Across processes they crossed as SIM_TRUTH_A/B
and SIM_DISPLAY frames on a second shared-memory CAN link; those frames were about a quarter of the
realtime cycle (``benchmarks/cycle_phases.py``, docs/hot-path.md "The pieces"). Here they are values in
one small named block instead. A lab's emulator on SocketCAN (``python -m firmware_sim`` and the
service's ``[sim_bus]``) keeps the frames: this is a transport between two processes of one host.

Block layout (little-endian, 128 bytes)::

    [0:8)     truth sequence   int64  even: stable; odd: the firmware is writing
    [8:40)    theta, dtheta, tau_int, tau_a   float64   (the plant state after the last tick)
    [64:72)   display sequence int64  (own cache line)
    [72:88)   theta_ref float64, mode int64

Each half has one writer (truth: the firmware; display: the daemon) and is guarded by a sequence
lock: the writer makes the sequence odd, writes the values, makes it even again; a reader keeps a
copy only when it read the same even sequence before and after. Each index store is one aligned
8-byte store through a ``memoryview`` cast; like :mod:`~anklebot_hil.device.shm_bus`, this relies on
x86-64's in-order stores (TSO) and would need barriers on a weakly ordered CPU. A reader never
waits on a writer that stopped mid-write: after :data:`READ_TRIES` it keeps the last good copy.

Ownership: :func:`create_sim_link` makes the block (the daemon's side, which unlinks it on
:meth:`ShmSimLink.close`) and returns a picklable :class:`ShmSimLinkSpec`; the emulator process
calls :func:`attach_sim_link`.
"""

from __future__ import annotations

import contextlib
import secrets
import struct
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Any

NAME_PREFIX = "anklebot-sim-"
BLOCK_BYTES = 128
READ_TRIES = 1000  # a torn read is retried; a writer that died mid-write is given up on after this

_TRUTH = struct.Struct("<4d")
_DISPLAY = struct.Struct("<dq")
_TRUTH_SEQ, _DISPLAY_SEQ = 0, 8  # int64 indices into the block's cast view (bytes 0 and 64)
_TRUTH_OFF, _DISPLAY_OFF = 8, 72
NAN = float("nan")


@dataclass(frozen=True)
class ShmSimLinkSpec:
    """What the emulator process needs to attach (picklable): the block's name."""

    name: str


class ShmSimLink:
    """One end of the sim link. The daemon's end is a :class:`~anklebot_hil.loop.ports.SimLink`
    (:meth:`truth_sample`, :meth:`display`); the firmware's end writes the truth
    (:meth:`write_truth`) and reads the display (:meth:`read_display`)."""

    def __init__(self, name: str, create: bool = False) -> None:
        try:
            self.shm = shared_memory.SharedMemory(name=name, create=create, size=BLOCK_BYTES if create else 0)
        except FileNotFoundError:
            raise FileNotFoundError(f"sim link {name!r}: no such shared-memory block") from None
        if self.shm.size < BLOCK_BYTES:
            self.shm.close()
            raise ValueError(f"sim link {name!r}: {self.shm.size} bytes, needs {BLOCK_BYTES}")
        self.name = name
        self._owner = create
        buf = self.shm.buf
        assert buf is not None
        if create:
            buf[:BLOCK_BYTES] = bytes(BLOCK_BYTES)  # every page mapped now (docs/hot-path.md "Rules")
        self._buf = buf
        self._mv = buf[:BLOCK_BYTES]
        self._idx = self._mv.cast("q")
        self._truth: Any = (NAN, NAN, NAN, NAN)  # the daemon end: the last good copy (NaN until a tick)
        self._truth_seen = 0  # ... and its sequence (0: never written)
        self._display_seen = 0  # the firmware end: the display sequence read last
        self.torn_reads = 0  # reads given up on (a writer stopped mid-write)
        self._open = True

    # --------------------------------------------------------------------- the firmware's end
    def write_truth(self, theta: float, dtheta: float, tau_int: float, tau_a: float) -> None:
        """The plant state after this tick."""
        self._write(_TRUTH_SEQ, _TRUTH, _TRUTH_OFF, theta, dtheta, tau_int, tau_a)

    def read_display(self) -> tuple[float, int, int] | None:
        """``(theta_ref, mode, written)`` when the daemon has written since the last call, else None;
        ``written`` counts its writes since then (the latest value is what the patient sees: a display
        written twice between two ticks was superseded, as a frame queue would have applied both in one
        tick)."""
        got = self._read(_DISPLAY_SEQ, _DISPLAY, _DISPLAY_OFF, self._display_seen)
        if got is None:
            return None
        s, (theta_ref, mode) = got
        written = (s - self._display_seen) // 2
        self._display_seen = s
        return theta_ref, mode, written

    # ----------------------------------------------------------------------- the daemon's end
    def truth_sample(self) -> tuple[float, float, float, float]:
        """``(theta, dtheta, tau_int, tau_a)`` of the plant after the emulator's last tick (NaN before
        the first; the last good copy while the firmware is stuck mid-write)."""
        got = self._read(_TRUTH_SEQ, _TRUTH, _TRUTH_OFF, self._truth_seen)
        if got is not None:
            self._truth_seen, self._truth = got
        return self._truth

    def display(self, theta_ref: float, mode: int) -> None:
        """What the simulated patient sees from the next emulator tick on."""
        self._write(_DISPLAY_SEQ, _DISPLAY, _DISPLAY_OFF, theta_ref, mode)

    # ------------------------------------------------------------------------- sequence lock
    def _write(self, at: int, fmt: struct.Struct, off: int, *values: float) -> None:
        """This end's half: sequence odd, the values, sequence even again."""
        idx = self._idx
        s = idx[at]
        idx[at] = s + 1
        fmt.pack_into(self._buf, off, *values)
        idx[at] = s + 2

    def _read(self, at: int, fmt: struct.Struct, off: int, seen: int) -> tuple[int, Any] | None:
        """``(sequence, values)`` of the other end's half when its sequence is no longer ``seen``; None
        when it is, or when every try met a write in progress (counted in ``torn_reads``)."""
        idx = self._idx
        for _ in range(READ_TRIES):
            s = idx[at]
            if s == seen:
                return None
            if s & 1:
                continue
            v = fmt.unpack_from(self._buf, off)
            if idx[at] == s:
                return s, v
        self.torn_reads += 1
        return None

    # ------------------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Release the mapping; the creating side also unlinks the block. Safe to call twice."""
        if not self._open:
            return
        self._open = False
        self._idx.release()
        self._mv.release()
        self._buf = None  # type: ignore[assignment]
        self.shm.close()
        if self._owner:
            with contextlib.suppress(FileNotFoundError):  # already unlinked (by a test, by hand)
                self.shm.unlink()


def create_sim_link() -> tuple[ShmSimLink, ShmSimLinkSpec]:
    """A new block: the daemon's end (owns it) and the spec the emulator process attaches with."""
    name = NAME_PREFIX + secrets.token_hex(6)
    return ShmSimLink(name, create=True), ShmSimLinkSpec(name)


def attach_sim_link(spec: ShmSimLinkSpec) -> ShmSimLink:
    """The emulator process's end of the block ``spec`` names."""
    return ShmSimLink(spec.name)
