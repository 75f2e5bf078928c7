"""Whole-file writes that never leave a truncated file behind (disk full, I/O error, a crash).

:func:`write_atomic` writes a temporary file in the target's directory, ``fsync``\\ s it, renames it over
the target (``os.replace``, atomic on POSIX) and ``fsync``\\ s the directory. If anything fails the
temporary file is removed and the previous file is left exactly as it was.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from pathlib import Path


def os_error_text(exc: OSError) -> str:
    """``"ENOSPC: No space left on device"``: the errno's name and its text (one line)."""
    name = errno.errorcode.get(exc.errno or 0, type(exc).__name__)
    return f"{name}: {exc.strerror or exc}"


def write_atomic(path: Path | str, data: bytes, mode: int = 0o644) -> None:
    """Replace ``path`` by a file holding ``data`` (permissions ``mode``), all or nothing.

    Raises the ``OSError`` of the failing step; ``path`` is then untouched and no temporary file is left.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")  # mode 0600
    try:
        try:
            os.fchmod(fd, mode)
            view = memoryview(data)
            while view:  # os.write may write less than asked
                view = view[os.write(fd, view) :]
            os.fsync(fd)  # the data is on disk before the name points at it
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # the rename itself durable; not every filesystem allows this
        dir_fd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
