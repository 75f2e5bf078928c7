"""Signal handling that cannot deadlock: handlers only store the signal number in a plain attribute.

A Python signal handler runs in the main thread *between two bytecodes*, possibly while that thread
holds a lock (inside ``threading.Event.wait``, ``multiprocessing.Event.wait``, a ``Queue.put``).
Calling anything that takes the same lock from the handler deadlocks the thread against itself
(issue #16: ``multiprocessing.Event.set`` from SIGTERM in the I/O process). So:

- the daemon, the demo and ``python -m firmware_sim`` install :func:`install_stop_handlers`: SIGTERM
  and SIGINT set :class:`StopFlag` (an attribute write, no lock); their loops poll it once a cycle and
  then ramp the torque to zero and shut down in order (a repeated signal changes nothing);
- the I/O child ignores SIGTERM/SIGINT (:func:`ignore_stop_signals`): a signal to the whole process
  group reaches it too, but its parent stops it in order (flush, index, close) after the loop has
  finished. The parent starts it with both signals blocked (:func:`stop_signals_blocked`), so a signal
  that arrives while the child is still importing cannot kill it before it has set SIG_IGN.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class StopFlag:
    """Set by a signal handler (or any thread): the first signal number wins. No lock is involved."""

    __slots__ = ("signum",)

    def __init__(self) -> None:
        self.signum: int | None = None

    def is_set(self) -> bool:
        return self.signum is not None

    def set(self, signum: int = 0) -> None:
        if self.signum is None:
            self.signum = signum

    @property
    def name(self) -> str | None:
        """``"SIGTERM"``, ``"SIGINT"``, ``"stop"`` (set by code, not a signal) or None."""
        if self.signum is None:
            return None
        return signal.Signals(self.signum).name if self.signum else "stop"


def install_stop_handlers(flag: StopFlag) -> Callable[[], None]:
    """SIGTERM/SIGINT -> ``flag.set(signum)``. Returns a function that restores the old handlers,
    unless a signal already stopped the run: then both stay ignored (the process is on its way out,
    and a repeated Ctrl-C or a group SIGTERM must not kill it while it exits).

    Outside the main thread (signals cannot be handled there) nothing is installed.
    """
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def on_signal(signum: int, _frame: object) -> None:
        flag.set(signum)  # a plain attribute write: safe whatever the main thread was doing

    old = {sig: signal.signal(sig, on_signal) for sig in STOP_SIGNALS}

    def restore() -> None:
        for sig, handler in old.items():
            signal.signal(sig, signal.SIG_IGN if flag.signum else handler)

    return restore


def ignore_stop_signals() -> None:
    """In the I/O child: SIGTERM/SIGINT (from the group, a terminal or systemd) are ignored; the
    parent stops the child in order. Then unblock them (see :func:`stop_signals_blocked`)."""
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


@contextlib.contextmanager
def stop_signals_blocked() -> Iterator[None]:
    """Block SIGTERM/SIGINT while a child is spawned: the mask is inherited through fork and exec, so
    the child cannot be killed by them before :func:`ignore_stop_signals`. A signal sent to this
    process meanwhile stays pending and is handled when the block ends (nothing is lost)."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
