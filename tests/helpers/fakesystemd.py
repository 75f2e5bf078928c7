"""A unix datagram socket standing in for systemd's notify socket (shared by the deploy tests)."""

from __future__ import annotations

import os
import shutil
import socket
import tempfile
import threading
import time


class FakeSystemd:
    """Collects (monotonic time, message) for every datagram sent to ``address``."""

    def __init__(self, abstract: bool = False) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._dir = None
        if abstract:
            name = f"anklebot-test-{os.getpid()}-{id(self)}"
            self.sock.bind("\0" + name)
            self.address = "@" + name
        else:
            self._dir = tempfile.mkdtemp(prefix="sdn-", dir="/tmp")  # short: sun_path is 108 bytes
            self.address = os.path.join(self._dir, "notify")
            self.sock.bind(self.address)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._rx, daemon=True)
        self._t.start()

    def _rx(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            self.messages.append((time.monotonic(), data.decode()))

    def env(self, watchdog_usec: int | None = None) -> dict[str, str]:
        env = {"NOTIFY_SOCKET": self.address}
        if watchdog_usec is not None:
            env["WATCHDOG_USEC"] = str(watchdog_usec)
            env["WATCHDOG_PID"] = str(os.getpid())
        return env

    def pings(self) -> list[float]:
        return [t for t, m in self.messages if m == "WATCHDOG=1"]

    def wait_for(self, line: str, timeout: float) -> float:
        """Monotonic time at which a datagram containing the line ``line`` arrived."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for t, m in list(self.messages):
                if line in m.split("\n"):
                    return t
            time.sleep(0.02)
        raise AssertionError(f"no {line!r} within {timeout} s; got {[m for _, m in self.messages]}")

    def index(self, line: str) -> int:
        for i, (_, m) in enumerate(self.messages):
            if line in m.split("\n"):
                return i
        raise AssertionError(f"no {line!r} in {[m for _, m in self.messages]}")

    def close(self) -> None:
        self._stop.set()
        self._t.join(1)
        self.sock.close()
        if self._dir:
            shutil.rmtree(self._dir, ignore_errors=True)
