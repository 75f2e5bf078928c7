"""systemd integration: sd_notify (READY/STATUS/WATCHDOG/STOPPING) and journal log levels.

The sd_notify protocol is one ``AF_UNIX``/``SOCK_DGRAM`` datagram of ``KEY=VALUE`` lines sent to
``$NOTIFY_SOCKET`` (a path, or an abstract name written with a leading ``@``). That is a dozen lines,
so it is implemented here instead of depending on the ``sdnotify`` package, which also swallows all
errors and has no notion of ``$WATCHDOG_USEC`` or of a health-gated watchdog. Outside systemd
(``$NOTIFY_SOCKET`` unset) every call is a no-op, so the daemon runs the same by hand.

Watchdog rule: ``WATCHDOG=1`` is sent every ``WatchdogSec/2`` only while ``health()`` says the loop
is healthy. A stalled loop therefore stops the pings and systemd restarts the service
(``Restart=on-failure``); it is never kept alive by a thread that merely exists.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping

log = logging.getLogger(__name__)

Health = Callable[[], tuple[bool, str]]


def _notify_address(value: str | None) -> str | bytes | None:
    """``$NOTIFY_SOCKET`` -> address for ``sendto`` (``@name`` is the abstract socket ``\\0name``)."""
    if not value:
        return None
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    if value.startswith("/"):
        return value
    # systemd >= 253 also knows vsock:CID:PORT (VMs); not used on the lab PC.
    log.warning("NOTIFY_SOCKET=%r is not a unix socket address; sd_notify disabled", value)
    return None


def watchdog_interval_s(env: Mapping[str, str] | None = None) -> float | None:
    """Half of ``$WATCHDOG_USEC`` in seconds, or None when systemd runs no watchdog for this process."""
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None  # the watchdog belongs to another process (e.g. we are a child of the service)
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 2e6 if value > 0 else None


class LoopHealth:
    """Health callable for :class:`ServiceNotifier`: the loop's cycle counter must keep advancing.

    ``cycles()`` returns the loop's cycle counter (an int the loop increments; reading it is a plain
    attribute read, no lock). Unhealthy when it has not changed for more than ``max_age_s``, or when
    ``fatal()`` returns a reason. Pass as ``fatal`` only conditions that a process restart can cure
    (bus lost, firmware handshake lost, a fault that froze the loop). Patient-safety latches that an
    operator must acknowledge must NOT be reported here: a restart would silently clear them.
    """

    def __init__(
        self,
        cycles: Callable[[], int],
        max_age_s: float = 0.2,
        fatal: Callable[[], str | None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._cycles = cycles
        self._max_age = max_age_s
        self._fatal = fatal
        self._clock = clock
        self._last_value: int | None = None
        self._last_change = clock()

    def __call__(self) -> tuple[bool, str]:
        now = self._clock()
        value = self._cycles()
        if value != self._last_value:
            self._last_value = value
            self._last_change = now
        if self._fatal is not None:
            reason = self._fatal()
            if reason:
                return False, f"fatal: {reason}"
        age = now - self._last_change
        if age > self._max_age:
            return False, f"loop stalled: cycle {value} unchanged for {age * 1e3:.0f} ms"
        return True, f"loop ok (cycle {value})"


class ServiceNotifier:
    """sd_notify client with a health-gated watchdog thread.

    ``ServiceNotifier(health)``; ``start()`` starts the watchdog thread (only if systemd set
    ``$WATCHDOG_USEC``); ``ready(status)`` once bus, firmware handshake and Zenoh are up;
    ``status(text)`` whenever mode or health changes; ``stopping()`` on shutdown; ``stop()`` ends
    the thread. All methods are safe to call from any thread and are no-ops outside systemd.
    """

    def __init__(
        self,
        health: Health | None = None,
        *,
        env: Mapping[str, str] | None = None,
        check_period_s: float = 0.05,
    ) -> None:
        env = os.environ if env is None else env
        self._addr = _notify_address(env.get("NOTIFY_SOCKET"))
        self._interval = watchdog_interval_s(env) if self._addr is not None else None
        self._health = health
        self._check_period = check_period_s
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_health: tuple[bool, str] | None = None
        self.pings = 0  #: WATCHDOG=1 datagrams sent
        self.withheld = 0  #: watchdog periods in which the ping was withheld (unhealthy)

    @property
    def enabled(self) -> bool:
        """True when running under systemd with a notify socket."""
        return self._addr is not None

    @property
    def watchdog_interval_s(self) -> float | None:
        """Ping period (WatchdogSec/2), or None when no watchdog is configured."""
        return self._interval

    def notify(self, message: str) -> bool:
        """Send one raw sd_notify datagram (``KEY=VALUE`` lines); False if not sent."""
        if self._addr is None:
            return False
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.sendto(message.encode(), self._addr)
                return True
            except OSError as exc:  # never let systemd plumbing take the loop down
                log.warning("sd_notify(%r) failed: %s", message.split("\n", 1)[0], exc)
                return False

    def ready(self, status: str = "") -> bool:
        """READY=1 (with STATUS=): call only when the bus, the handshake and Zenoh are up."""
        msg = "READY=1" + (f"\nSTATUS={_one_line(status)}" if status else "")
        return self.notify(msg)

    def status(self, text: str) -> bool:
        """STATUS=text, shown by ``systemctl status`` (mode, loop health)."""
        return self.notify(f"STATUS={_one_line(text)}")

    def stopping(self, status: str = "stopping") -> bool:
        """STOPPING=1: shutdown has begun (motor disabled, logs being flushed)."""
        return self.notify(f"STOPPING=1\nSTATUS={_one_line(status)}")

    def extend_timeout(self, seconds: float) -> bool:
        """EXTEND_TIMEOUT_USEC=: ask for more start-up/stop time (e.g. waiting for the firmware)."""
        return self.notify(f"EXTEND_TIMEOUT_USEC={int(seconds * 1e6)}")

    def start(self) -> None:
        """Start the watchdog thread (no-op without ``$WATCHDOG_USEC`` or without a health callable)."""
        if self._interval is None or self._health is None or self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sd-watchdog", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the watchdog thread and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None

    def _check(self) -> tuple[bool, str]:
        assert self._health is not None
        try:
            ok, msg = self._health()
        except Exception as exc:  # a broken health check must not look healthy
            ok, msg = False, f"health check raised {type(exc).__name__}: {exc}"
        if self._last_health is None or ok != self._last_health[0]:
            (log.info if ok else log.error)("watchdog: %s", msg)
            if not ok:
                self.status(f"UNHEALTHY: {msg}")
        self._last_health = (ok, msg)
        return ok, msg

    def _run(self) -> None:
        assert self._interval is not None
        next_ping = time.monotonic()
        # Health is sampled every check_period_s; a ping needs every sample since the last ping to be
        # healthy, so a stall shorter than the ping period is still noticed.
        healthy_since_ping = True
        while not self._stop.is_set():
            ok, _ = self._check()
            healthy_since_ping = healthy_since_ping and ok
            now = time.monotonic()
            if now >= next_ping:
                if healthy_since_ping and ok:
                    if self.notify("WATCHDOG=1"):
                        self.pings += 1
                else:
                    self.withheld += 1
                healthy_since_ping = True
                next_ping = now + self._interval
            self._stop.wait(min(self._check_period, max(0.0, next_ping - time.monotonic())) or 0.001)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


# --- journald log levels -----------------------------------------------------------------------

_SYSLOG_LEVEL = {
    logging.CRITICAL: 2,
    logging.ERROR: 3,
    logging.WARNING: 4,
    logging.INFO: 6,
    logging.DEBUG: 7,
}


def syslog_priority(levelno: int) -> int:
    """Python logging level -> syslog priority (2 crit .. 7 debug)."""
    for level in (logging.CRITICAL, logging.ERROR, logging.WARNING, logging.INFO):
        if levelno >= level:
            return _SYSLOG_LEVEL[level]
    return 7


class JournalFormatter(logging.Formatter):
    """Prefixes every line with ``<N>`` so journald (``SyslogLevelPrefix=yes``) stores the level.

    journald adds its own timestamp, so the default format has none. Multi-line records
    (tracebacks) get the prefix on every line, otherwise the continuation lines would be ``info``.
    """

    def __init__(self, fmt: str = "%(name)s: %(message)s") -> None:
        super().__init__(fmt)

    def format(self, record: logging.LogRecord) -> str:
        prefix = f"<{syslog_priority(record.levelno)}>"
        return "\n".join(prefix + line for line in super().format(record).splitlines() or [""])


def stderr_is_journal(env: Mapping[str, str] | None = None) -> bool:
    """True when stderr is connected to journald (systemd sets ``$JOURNAL_STREAM=dev:inode``)."""
    env = os.environ if env is None else env
    value = env.get("JOURNAL_STREAM", "")
    try:
        dev, ino = (int(x) for x in value.split(":"))
        st = os.fstat(sys.stderr.fileno())
    except (ValueError, OSError, AttributeError):
        return False
    return st.st_dev == dev and st.st_ino == ino


def configure_logging(level: int = logging.INFO) -> logging.Handler:
    """Root logging to stderr: ``<N>``-prefixed under journald, timestamped otherwise."""
    handler = logging.StreamHandler(sys.stderr)
    if stderr_is_journal():
        handler.setFormatter(JournalFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    root.setLevel(level)
    return handler
