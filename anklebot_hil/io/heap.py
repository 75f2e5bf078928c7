"""Keep a long-running writer process's heap from creeping: a fixed glibc mmap threshold.

glibc raises its mmap threshold each time a large block (> 128 KiB) that came from ``mmap`` is
freed, so later blocks of that size come from the heap instead. The MCAP logger builds and frees a
512 KiB chunk, its compressed copy and their ``BytesIO`` buffers every ~150 ms; from the heap they
fragment it, and the I/O process's RSS rose ~3 MB per 10 simulated minutes with no Python object
behind it (measured with ``benchmarks/mcap_writer_memory.py``: flat with the threshold fixed, or
with ``malloc_trim``). Fixing the threshold (``mallopt(M_MMAP_THRESHOLD, ...)``, which also turns the
dynamic adjustment off) gives such blocks back to the kernel on free. Called once in the I/O process,
not in the daemon's loop process (whose allocations are small and reused).
"""

from __future__ import annotations

import ctypes
import functools
from collections.abc import Callable

from anklebot_hil.loop.rt import libc

M_MMAP_THRESHOLD = -3  # glibc <malloc.h>
DEFAULT_THRESHOLD = 128 * 1024  # glibc's own starting value


@functools.cache
def _glibc(name: str, *argtypes: type) -> Callable[..., int] | None:
    """glibc's ``name`` with its argument types set (looked up once), or None where it is absent."""
    try:
        fn = getattr(libc(), name)
    except (OSError, AttributeError):  # musl, macOS: no mallopt / malloc_trim; nothing to do
        return None
    fn.argtypes = list(argtypes)
    fn.restype = ctypes.c_int
    return fn


def fix_mmap_threshold(nbytes: int = DEFAULT_THRESHOLD) -> bool:
    """Set glibc's mmap threshold to ``nbytes`` (no dynamic adjustment). False where it cannot (not glibc)."""
    mallopt = _glibc("mallopt", ctypes.c_int, ctypes.c_int)
    return mallopt is not None and mallopt(M_MMAP_THRESHOLD, nbytes) == 1


def trim_heap() -> bool:
    """Give free heap pages back to the kernel (glibc ``malloc_trim(0)``, all arenas). False where absent.

    The I/O process calls it every :data:`TRIM_PERIOD_S`: its logger and publisher threads allocate
    row copies and JSON of varying sizes in their own arenas, which fragment slowly; without it the
    process's RSS rose ~1.8 MB per 10 simulated minutes with the threshold fixed (docs/memory.md).
    """
    malloc_trim = _glibc("malloc_trim", ctypes.c_size_t)
    if malloc_trim is None:
        return False
    malloc_trim(0)
    return True


TRIM_PERIOD_S = 10.0
