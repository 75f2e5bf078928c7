"""Acceptance: session logs survive SIGKILL / SIGTERM of a realtime ``anklebot-hil demo``.

Each test runs the real CLI in its own process group (short realtime runs, loopback-only Zenoh on a
free port). The kill time is measured in the loop's own time base: a Zenoh client in this process
follows the ``state`` stream, so ``kill_t_s`` = newest streamed ``t_s`` + time since it arrived.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jsonschema
import zenoh
from mcap.reader import make_reader

from anklebot_hil.io.mcap_columns import RECORDS_TOPIC, decode_rows
from anklebot_hil.io.mcap_log import ROWS_PER_SLICE
from anklebot_hil.io.mcap_recover import read_session_info, recover
from anklebot_hil.io.streaming.session import free_loopback_port, write_loopback_config

CLI = str(Path(sys.executable).with_name("anklebot-hil"))
DEVICE = "anklebot01"
KILL_AT_S = 4.0  # loop time at which the demo is killed
# The logger flushes every 0.5 s (wall): idle, a SIGKILL of the whole group loses < 1 s (docs/results.md);
# on a host loaded by hogs the I/O process lags the loop by more (1.12 s measured): 3 s catches a logger
# that does not flush, without failing CI on a busy machine.
MAX_LOSS_S = 3.0


def client_config(port: int) -> zenoh.Config:
    return zenoh.Config.from_json5(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )


def start_demo(tmp: Path, duration_s: float, *, zenoh_on: bool = True, lockstep: bool = False) -> tuple:
    port = free_loopback_port()
    cmd = [CLI, "demo", "--duration", str(duration_s), "-o", str(tmp / "out"), "--json"]
    if not lockstep:
        cmd.insert(2, "--realtime")
    if zenoh_on:
        cmd += ["--zenoh", "--zenoh-config", str(write_loopback_config(tmp / "zenoh.json5", port))]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True, cwd=tmp
    )
    return proc, port


class LoopTime:
    """Follows ``anklebot/<id>/state`` and knows the demo's current loop time ``t_s``."""

    def __init__(self, port: int, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.session = zenoh.open(client_config(port))
                break
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.05)
        self._lock = threading.Lock()
        self.last: tuple[float, float] | None = None  # (t_s of the newest row, arrival monotonic)
        self.sub = self.session.declare_subscriber(f"anklebot/{DEVICE}/state", self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        msg = json.loads(sample.payload.to_bytes())
        with self._lock:
            self.last = (float(msg["t_s"][-1]), time.monotonic())

    def now(self) -> float | None:
        with self._lock:
            if self.last is None:
                return None
            t, arrived = self.last
        return t + (time.monotonic() - arrived)

    def published(self) -> float:
        """t_s of the newest row published so far (no extrapolation: a lower bound of the loop time)."""
        with self._lock:
            assert self.last is not None, "nothing published yet"
            return self.last[0]

    def wait_until(self, t_s: float, proc: subprocess.Popen, timeout_s: float = 90.0) -> None:
        deadline = time.monotonic() + timeout_s
        while (self.now() or 0.0) < t_s:
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "demo did not reach the kill time"
            time.sleep(0.005)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.sub.undeclare()
            self.session.close()


def children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            with contextlib.suppress(OSError, IndexError):
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
    return out


def shm_names(pid: int) -> set[str]:
    """Shared-memory blocks mapped by ``pid`` (the demo's record ring and CAN log)."""
    names = set()
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/maps").read_text().splitlines():
            if "/dev/shm/" in line:
                names.add(line.split("/dev/shm/", 1)[1].split()[0])
    return names


def wait_gone(pids: list[int], timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while any(Path(f"/proc/{p}").exists() and "Z" not in _state(p) for p in pids):
        assert time.monotonic() < deadline, f"processes {pids} still alive"
        time.sleep(0.05)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"


def the_mcap(tmp: Path) -> Path:
    files = sorted((tmp / "out").glob("*.mcap"))
    assert len(files) == 1, files
    return files[0]


def indexed_rows(reader) -> int:  # noqa: ANN001 - a seeking mcap reader
    """Cycles reachable through the file's index (rows of its ``/records`` blocks)."""
    assert reader.get_summary() is not None and reader.get_summary().chunk_indexes
    return sum(len(decode_rows(m.data)) for _, _, m in reader.iter_messages(topics=[RECORDS_TOPIC]))


def check_schemas_and_cycles(info, expect_cycles: int | None = None) -> int:  # noqa: ANN001
    """Every message validates against its channel's embedded schema; /state cycles are 0..n-1."""
    for topic, msgs in info.topics.items():
        assert topic in info.schemas, f"{topic}: no jsonschema"
        v = jsonschema.Draft202012Validator(info.schemas[topic])
        for m in msgs:
            err = next(iter(v.iter_errors(m)), None)
            assert err is None, f"{topic}: {err.json_path}: {err.message}"
    cycles = [m["cycle"] for m in info.topics["/state"]]
    assert cycles == list(range(len(cycles))), "state cycles not contiguous from 0"
    for topic in ("/estimates", "/commands", "/timing", "/truth"):
        other = [m["cycle"] for m in info.topics[topic]]
        assert other == list(range(len(other))), f"{topic} cycles not contiguous from 0"
        if info.complete:
            assert len(other) == len(cycles), topic
        else:  # a torn last chunk may end inside a slice (rows are written topic by topic per slice)
            assert abs(len(other) - len(cycles)) <= ROWS_PER_SLICE, topic
    if expect_cycles is not None:
        assert len(cycles) == expect_cycles
    return len(cycles)


def test_sigkill_demo_process(tmp_path: Path) -> None:
    """SIGKILL of the demo only: its logger child sees the parent die and finishes the file itself."""
    proc, port = start_demo(tmp_path, 30)
    lt = LoopTime(port)
    try:
        lt.wait_until(KILL_AT_S, proc)
        kids = children(proc.pid)
        kill_t = lt.now()
        published_t = lt.published()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        wait_gone(kids)  # the logger finishes and exits on its own
    finally:
        lt.close()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    info = read_session_info(the_mcap(tmp_path))
    n = check_schemas_and_cycles(info)
    last_t = info.topics["/state"][-1]["t_s"]
    print(f"SIGKILL demo: kill at t={kill_t:.3f} s, last logged t={last_t:.3f} s, complete={info.complete}")
    assert info.complete, f"logger did not finish the file: {info.error}"  # what happens: finished cleanly
    with open(the_mcap(tmp_path), "rb") as fh:
        assert indexed_rows(make_reader(fh)) == n
    # every row in shared memory was written: at least each row published before the kill (both come
    # from the same ring; causal, not a wall-clock bound, so it holds on a loaded host)
    assert last_t >= published_t, (last_t, published_t)


def test_sigkill_process_group(tmp_path: Path) -> None:
    """SIGKILL of demo + logger + resource tracker: a torn file that loses at most ~1 s, recoverable."""
    proc, port = start_demo(tmp_path, 30)
    lt = LoopTime(port)
    leaked: set[str] = set()
    try:
        lt.wait_until(KILL_AT_S, proc)
        leaked = shm_names(proc.pid)
        kill_t = lt.now()
        published_t = lt.published()  # loss is measured against this: no extrapolation under load
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        lt.close()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        time.sleep(0.2)
        for name in leaked:  # the resource tracker died too: unlink the demo's own blocks only
            with contextlib.suppress(FileNotFoundError):
                os.unlink(f"/dev/shm/{name}")
    path = the_mcap(tmp_path)
    info = read_session_info(path)
    assert not info.complete  # nobody was left to finish it
    n = check_schemas_and_cycles(info)
    last_t = info.topics["/state"][-1]["t_s"]
    print(
        f"SIGKILL group: kill at t~{kill_t:.3f} s (published {published_t:.3f} s), "
        f"last logged t={last_t:.3f} s"
    )
    assert published_t - last_t <= MAX_LOSS_S  # the logger flushes every 0.5 s
    rep = recover(path, tmp_path / "recovered.mcap")
    assert rep.rows == n and not rep.complete
    with open(tmp_path / "recovered.mcap", "rb") as fh:
        assert indexed_rows(make_reader(fh)) == n
    assert "session" in info.metadata


def test_sigterm_finishes_indexed_file(tmp_path: Path) -> None:
    """SIGTERM: the demo stops early, closes its outputs, the file is complete and indexed."""
    proc, port = start_demo(tmp_path, 30)
    lt = LoopTime(port)
    try:
        lt.wait_until(3.0, proc)
        kids = children(proc.pid)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
        wait_gone(kids)
    finally:
        lt.close()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, err.decode()[-2000:]
    summary_json = json.loads(out)
    assert summary_json["interrupted"] == "SIGTERM"
    path = the_mcap(tmp_path)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        n_indexed = indexed_rows(reader)
    info = read_session_info(path)
    assert info.complete
    n = check_schemas_and_cycles(info)
    assert n_indexed == n == summary_json["mcap_stats"]["rows"]
    assert info.topics["/state"][-1]["t_s"] >= 2.9  # cycles < 2000/s on a loaded host (skipped deadlines)
    assert summary_json["mcap_stats"]["dropped"] == 0


def test_lockstep_demo_log_valid(tmp_path: Path) -> None:
    """A lockstep demo: every MCAP message validates and /state count == cycles of the summary."""
    proc, _ = start_demo(tmp_path, 3, zenoh_on=False, lockstep=True)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err.decode()[-2000:]
    # nothing left for the interpreter's teardown: e.g. a shared-memory block still mapped under a
    # view ("Exception ignored in: <function SharedMemory.__del__ ...> BufferError")
    assert b"Exception ignored" not in err and b"Traceback" not in err, err.decode()[-2000:]
    summary = json.loads(out)
    info = read_session_info(the_mcap(tmp_path))
    assert info.complete
    check_schemas_and_cycles(info, expect_cycles=summary["cycles"])
    assert summary["cycles"] == 6000
