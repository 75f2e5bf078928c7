"""Run a process kind, signal it at a chosen moment, check how it ended (tests + benchmarks/signal_sweep.py).

Kinds: ``demo`` (``anklebot-hil demo --realtime``), ``run`` (``anklebot-hil run --config`` with the
emulated firmware in a thread of the same process, as python-can's ``virtual`` bus is in-process
only) and ``firmware`` (``python -m firmware_sim``). Modes: ``group-term`` (SIGTERM to the process
group: systemd's KillMode=control-group, ``timeout``, job control), ``group-int`` (Ctrl-C in a
terminal) and ``pid-term`` (SIGTERM to the main PID: KillMode=mixed). Moments: ``startup`` (the I/O
child is starting / the firmware is being set up), ``mid`` (the loop runs, log chunks are flushed),
``shutdown`` (a second signal while the first one's shutdown is in progress).
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PROFILE = REPO / "device_profiles" / "anklebot.toml"
CLI = str(Path(sys.executable).with_name("anklebot-hil"))
KINDS = ("demo", "run", "firmware")
MODES = ("group-term", "group-int", "pid-term")
MOMENTS = ("startup", "mid", "shutdown")
EXIT_BOUND_S = float(
    os.environ.get("SIGNAL_EXIT_BOUND_S", "30")
)  # a deadlock never exits; a machine at load 17 needs ~12 s

RUN_HARNESS = textwrap.dedent(
    '''
    """Emulated firmware in a thread + the real ``anklebot-hil run --config`` on one virtual bus."""
    import sys
    import threading


    def main(cfg_path, channel, profile):
        import can

        from anklebot_hil.app.cli import app
        from anklebot_hil.device.profile import load_profile
        from firmware_sim.firmware import Firmware

        stop = threading.Event()

        def firmware():
            bus = can.Bus(interface="virtual", channel=channel)
            sim = can.Bus(interface="virtual", channel=channel + "-sim")
            fw = Firmware(load_profile(profile), 1, bus, sim, rate_hz=1000.0)
            try:
                fw.run_realtime(stop)
            finally:
                bus.shutdown()
                sim.shutdown()

        th = threading.Thread(target=firmware, name="firmware", daemon=True)
        th.start()
        code = 1
        try:
            app(["run", "--config", cfg_path], prog_name="anklebot-hil")
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else 1
        stop.set()
        th.join(5)
        return code


    if __name__ == "__main__":  # the I/O process is spawned: guard the main module
        sys.exit(main(*sys.argv[1:4]))
    '''
)


@dataclass
class Outcome:
    kind: str
    mode: str
    moment: str
    delay_s: float
    rc: int | None = None
    exit_s: float = float("nan")  # signal -> every process gone
    problems: list[str] = field(default_factory=list)
    stdout: str = ""
    stderr: str = ""

    @property
    def ok(self) -> bool:
        return not self.problems

    def line(self) -> str:
        tail = "; ".join(self.problems) if self.problems else "ok"
        return (
            f"{self.kind:8s} {self.mode:10s} {self.moment:8s} +{self.delay_s:4.2f}s rc={self.rc} "
            f"exit {self.exit_s:5.2f}s: {tail}"
        )


def descendants(pid: int) -> set[int]:
    """All live descendants of ``pid`` (the I/O child, the resource tracker, ...)."""
    parent_of: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                parent_of[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
    out: set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {c for c, p in parent_of.items() if p in frontier} - out
        out |= frontier
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _command(kind: str, tmp: Path) -> tuple[list[str], Path | None]:
    out = tmp / "out"
    if kind == "demo":
        return [CLI, "demo", "--realtime", "--duration", "30", "-o", str(out), "--json"], out
    if kind == "run":
        channel = f"sig-{os.getpid()}-{random.randrange(1 << 30)}"
        cfg = tmp / "daemon.toml"
        cfg.write_text(
            textwrap.dedent(
                f"""
                device_id = "sigtest"
                profile = "{PROFILE}"
                [bus]
                interface = "virtual"
                channel = "{channel}"
                [sim_bus]
                enabled = true
                interface = "virtual"
                channel = "{channel}-sim"
                [loop]
                rate_hz = 1000.0
                clock = "realtime"
                realtime_scheduling = false
                [experiment]
                duration_s = 60
                [zenoh]
                enabled = false
                [log]
                enabled = true
                dir = "{out}"
                """
            )
        )
        harness = tmp / "run_harness.py"
        harness.write_text(RUN_HARNESS)
        return [sys.executable, str(harness), str(cfg), channel, str(PROFILE)], out
    channel = f"sigfw-{os.getpid()}-{random.randrange(1 << 30)}"
    cmd = [sys.executable, "-m", "firmware_sim", "--interface", "virtual", "--channel", channel]
    return cmd + ["--rate", "1000"], None


def _wait(pred, proc: subprocess.Popen, timeout_s: float) -> bool:  # noqa: ANN001
    deadline = time.monotonic() + timeout_s
    while not pred():
        if proc.poll() is not None or time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def _mcap_size(out: Path | None) -> int:
    files = sorted(out.glob("*.mcap")) if out is not None and out.exists() else []
    return files[0].stat().st_size if files else -1


def _send(proc: subprocess.Popen, mode: str) -> None:
    if mode == "group-term":
        os.killpg(proc.pid, signal.SIGTERM)
    elif mode == "group-int":
        os.killpg(proc.pid, signal.SIGINT)
    else:
        proc.send_signal(signal.SIGTERM)


def run_case(kind: str, mode: str, moment: str, tmp: Path, rng: random.Random) -> Outcome:
    """Start ``kind``, signal it at ``moment`` (+ a random delay), wait for every process, check."""
    tmp.mkdir(parents=True, exist_ok=True)
    cmd, out = _command(kind, tmp)
    err_path = tmp / "stderr.txt"
    with open(err_path, "wb") as err_fh:
        proc = subprocess.Popen(
            cmd,
            cwd=tmp,
            stdout=subprocess.PIPE,
            stderr=err_fh,
            start_new_session=True,
            env=os.environ | {"PYTHONUNBUFFERED": "1"},
        )
    res = Outcome(kind, mode, moment, 0.0)
    seen: set[int] = set()
    try:
        if kind == "firmware":
            started = _wait(lambda: "firmware_sim:" in err_path.read_text(), proc, 60)
            res.delay_s = rng.uniform(0.0, 0.3) if moment == "startup" else rng.uniform(0.5, 2.0)
        elif moment == "startup":  # the I/O child exists (it is importing / opening the log)
            started = _wait(lambda: bool(descendants(proc.pid)), proc, 60)
            res.delay_s = rng.uniform(0.0, 0.5)
        else:  # the loop runs: log chunks are being flushed (the file grows past its header)
            started = _wait(lambda: _mcap_size(out) > 0, proc, 90)
            size0 = _mcap_size(out)
            started = started and _wait(lambda: _mcap_size(out) > size0 + 50_000, proc, 90)
            res.delay_s = rng.uniform(0.0, 1.0)
        if not started:
            res.problems.append("did not reach the moment")
            return res
        time.sleep(res.delay_s)
        seen |= descendants(proc.pid)
        t0 = time.monotonic()
        _send(proc, mode)
        if moment == "shutdown":  # a second signal while the first shutdown is under way
            time.sleep(rng.uniform(0.05, 0.6))
            seen |= descendants(proc.pid)
            if proc.poll() is None:
                _send(proc, mode)
        try:
            stdout, _ = proc.communicate(timeout=EXIT_BOUND_S)
        except subprocess.TimeoutExpired:
            res.problems.append(f"main process alive {EXIT_BOUND_S:g} s after the signal")
            stdout = b""
        deadline = t0 + EXIT_BOUND_S
        while any(_alive(p) for p in seen) and time.monotonic() < deadline:
            time.sleep(0.01)
        all_gone = not any(_alive(p) for p in seen)
        res.exit_s = time.monotonic() - t0
        if not all_gone:
            res.problems.append(f"children {sorted(p for p in seen if _alive(p))} still alive")
        res.rc = proc.returncode
        res.stdout = stdout.decode(errors="replace")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
        res.stderr = err_path.read_text(errors="replace")[-3000:]
    if res.rc != 0:
        res.problems.append(f"exit code {res.rc} (expected 0)")
    if out is not None and not res.problems:
        res.problems += check_log(out, res)
    return res


def check_log(out: Path, res: Outcome) -> list[str]:
    """The MCAP is finished and indexed, complete up to its last cycle, and the motor ramped to zero."""
    from mcap.reader import make_reader

    from anklebot_hil.io.mcap_columns import RECORDS_TOPIC, decode_rows
    from anklebot_hil.io.mcap_recover import read_session_info

    files = sorted(out.glob("*.mcap"))
    if not files and "before the firmware handshake" in res.stderr:
        return []  # stopped while its I/O process was still starting: nothing logged, nothing commanded
    if len(files) != 1:
        return [f"expected one MCAP file, found {len(files)}"]
    info = read_session_info(files[0])
    if not info.complete:
        return [f"MCAP not finished: {info.error}"]
    problems = []
    with open(files[0], "rb") as fh:
        summary = make_reader(fh).get_summary()
    if summary is None or summary.statistics is None:
        return ["MCAP has no summary/index"]
    state = info.topics.get("/state", [])
    cycles = [m["cycle"] for m in state]
    if cycles != list(range(len(cycles))):
        problems.append("/state cycles not contiguous")
    with open(files[0], "rb") as fh:  # every cycle reachable through the index (/records blocks)
        indexed = sum(
            len(decode_rows(m.data)) for _, _, m in make_reader(fh).iter_messages(topics=[RECORDS_TOPIC])
        )
    if indexed != len(cycles):
        problems.append(f"/records: {indexed} cycles indexed vs {len(cycles)} read")
    if res.kind == "demo" and res.stdout.strip():
        rows = json.loads(res.stdout).get("mcap_stats", {}).get("rows")
        if rows != len(cycles):
            problems.append(f"summary says {rows} rows, file has {len(cycles)}")
    if not state:  # stopped before the loop ran (e.g. during the handshake): nothing was commanded
        return problems
    cmds = info.topics.get("/commands", [])
    if state[-1]["motor_enabled"] or (cmds and cmds[-1]["tau_cmd_nm"] != 0.0):
        problems.append(
            f"motor not ramped off: last motor_enabled={state[-1]['motor_enabled']}, "
            f"tau_cmd={cmds[-1]['tau_cmd_nm'] if cmds else None}"
        )
    return problems
