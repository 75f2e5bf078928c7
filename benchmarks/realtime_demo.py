"""``demo --realtime`` timing: empty loop vs daemon + emulator thread vs daemon + emulator process.

    python benchmarks/realtime_demo.py [--seconds 30] [--rate 2000] [--rt-priority 10] [--log]
        [--repeat N] [--no-thread] [--control] [--control-us 0,50,100]

Runs, one after the other in one process (the same host state, as far as a shared host allows):
  empty       - an empty loop on the daemon's RealtimeClock: what the host does to any Python loop;
  fw-thread   - ``run_emulated(realtime=True, emulator="thread")``: the emulator in a thread beside the
                loop, sharing its GIL, on python-can ``virtual`` (the arrangement before issue #11);
  fw-process  - ``run_emulated(realtime=True, emulator="process")``: the emulator in a spawned child on
                a shared-memory bus (device/shm_bus.py), truth/display over the shared-memory sim link
                (device/shm_sim_link.py; the default);
  demo+log    - with ``--log``: ``demo --realtime`` as the command runs it by default, the same
                arrangement writing its MCAP log through the I/O process, the summary streamed;
  control     - with ``--control``: no daemon, the empty loop doing fixed interpreter work worth the
                fw-process run's compute p50 per cycle, beside the same emulator process (its frames
                drained, its truth read): what the host does to a loop with the daemon's CPU share;
                not an acceptance run;
  control Nus - with ``--control-us N,...``: the same control at fixed budgets of N us of work per
                cycle (0 = only the frames drained): how a run's overruns grow with its cycle's length
                on this host, the yardstick for how short a cycle the acceptance needs here;
  empty again - the host may drift during the run: a second empty loop at the end shows by how much.
Each at Experiment 1, default safety config, no log unless said. Prints lateness p50/p99, compute p50,
overruns, stalls (> 10 periods), skipped deadlines, what the supervisor latched, and the ratios of
overruns and lateness p99 to the first empty loop's (issue #11 acceptance: <= 1.5x, and nothing latched),
each with the overrun rate ratio's exact 95 % interval and whether it lies above or below 1.5x or the
counts cannot tell (``overrun_rate_ratio``; the verdict itself stays the issue's plain ratio). With
``--rt-priority P`` every loop (the empty ones too) runs SCHED_FIFO P and the emulator P-1, as
deploy/anklebot-hil.service (FIFO 10) and a firmware would on the lab PC (needs root). Timings
also in loop units (1 lu = a 10^6-iteration ``s += i`` loop timed in this run). A ``*_MISSING`` latch that
the emulator process's own longest tick lateness explains (its frames stopped for longer than the
missing-frame limit) is said so, and still counts as latched. ``--repeat N`` runs the sequence N times
and prints how many were within the acceptance, and each run's overruns pooled over the sequences
against the empty loops' with the rate ratio's interval (``--no-thread`` leaves the fw-thread run out).
Not a test.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from loopunit import loop_unit, plain_loop  # noqa: E402

from anklebot_hil.app.session import run_emulated  # noqa: E402
from anklebot_hil.core.timing import LoopTiming  # noqa: E402
from anklebot_hil.device.profile import load_profile  # noqa: E402
from anklebot_hil.loop.clock import RealtimeClock  # noqa: E402


def empty_loop(
    seconds: float, rate: float, rt_priority: int | None = None, work: Callable[[], None] | None = None
) -> dict:
    """The daemon's clock with nothing to do; with ``work``, that runs each cycle and is timed as the
    cycle's compute (the control run)."""
    import os

    from anklebot_hil.loop.rt import set_fifo

    ts = 1.0 / rate
    clock = RealtimeClock(ts)
    timing = LoopTiming(ts)
    old = (os.sched_getscheduler(0), os.sched_getparam(0))
    if rt_priority is not None:
        set_fifo(rt_priority)
    clock.start()
    now = time.perf_counter
    c0, w0 = time.thread_time(), now()
    try:
        for _ in range(int(seconds * rate)):
            _, late = clock.wait_next()
            if work is None:
                timing.add(ts, late, 0.0)
            else:
                t0 = now()
                work()
                timing.add(ts, late, now() - t0)
    finally:
        os.sched_setscheduler(0, *old)
    c1, w1 = time.thread_time(), now()
    timing.skipped_deadlines = clock.skipped
    out = timing.summary()
    out["latched"] = []
    out["loop_cpu_per_cycle_us"] = (c1 - c0) / ((w1 - w0) * rate) * 1e6  # the clock's spin, mostly
    out["loop_cpu_share"] = (c1 - c0) / (w1 - w0)
    return out


def calibrate_work(target_us: float) -> int:
    """Iterations of :func:`loopunit.plain_loop` that take ``target_us`` now (best of 20 runs of a
    probe). A fixed amount of work, not a fixed time: time stolen from it makes it longer, as it makes
    the daemon's cycle longer."""
    probe = 2000
    best = min(_timed(plain_loop, probe) for _ in range(20))
    return max(1, round(probe * target_us * 1e-6 / best))


def _timed(f: Callable[[int], None], n: int) -> float:
    t0 = time.perf_counter()
    f(n)
    return time.perf_counter() - t0


def control_loop(seconds: float, rate: float, rt_priority: int | None, work_us: float) -> dict:
    """Control, not an acceptance run: the empty loop doing :func:`loopunit.plain_loop` worth the
    daemon's compute p50 each cycle (calibrated just before, then on its own median every 1000 cycles
    for the first 5 000), beside the emulator process of the fw-process arrangement
    (:meth:`EmulatorProcess.beside_the_loop`: the same CPU split and priorities), whose frames it
    drains and whose truth it reads each cycle. No daemon code runs: what is left of the daemon's
    overruns beyond this loop's is its cycle's own. (Without a daemon the emulator's command watchdog
    trips after its timeout; it goes on ticking and sending.)"""
    from anklebot_hil.app.emulator_process import EmulatorProcess
    from anklebot_hil.loop.rt import pin_python_threads, restore_affinity

    n = calibrate_work(work_us)
    emu = EmulatorProcess.beside_the_loop(load_profile(), rt_priority=rt_priority)
    with emu:
        emu.start()
        emu.wait_ready()
        recv, truth = emu.bus.recv, emu.sim_link.truth_sample
        now = time.perf_counter
        took = [0.0] * 1000  # the work's own times: every 1000 cycles n is scaled so their median is
        i, rescales = 0, 5  # work_us, in the first 5 000 cycles only (the sort then stays out of the run)

        def work() -> None:
            nonlocal i, n, rescales
            t0 = now()
            while recv(0.0) is not None:
                pass
            truth()
            plain_loop(n)
            took[i] = now() - t0
            i += 1
            if i == len(took):
                i = 0
                if rescales > 0:
                    rescales -= 1
                    n = max(1, round(n * work_us * 1e-6 / sorted(took)[len(took) // 2]))

        loop_cpus = emu.loop_cpus()
        old_cpus = pin_python_threads(loop_cpus) if loop_cpus else {}
        try:
            emu.go()
            out = empty_loop(seconds, rate, rt_priority, work)
        finally:
            restore_affinity(old_cpus)
        fw = emu.stop()
    out["fw_overruns"] = int(fw.get("counters", {}).get("rt_overruns", 0))
    out["work_iterations"] = n
    return out


def daemon_with(emulator: str, seconds: float, rate: float, rt_priority: int | None = None) -> dict:
    marks: list[tuple[float, float]] = []  # (loop-thread CPU, wall) once a second, from the loop thread

    def progress(_t: float, _total: float) -> None:
        marks.append((time.thread_time(), time.perf_counter()))

    res = run_emulated(
        load_profile(),
        experiment=1,
        duration_s=seconds,
        rate_hz=rate,
        realtime=True,
        emulator=emulator,
        progress=progress,
        rt_priority=rt_priority,
    )
    out = figures(res.summary, seconds)
    if len(marks) >= 2:  # the loop thread's CPU per cycle (its compute, clock spin and waits)
        (c0, w0), (c1, w1) = marks[0], marks[-1]
        out["loop_cpu_per_cycle_us"] = (c1 - c0) / ((w1 - w0) * rate) * 1e6
        out["loop_cpu_share"] = (c1 - c0) / (w1 - w0)
    return out


def demo_logged(seconds: float, rate: float, rt_priority: int | None = None) -> dict:
    """``demo --realtime`` as the command runs it by default: the MCAP log written by the I/O process
    (the shared record ring and frame log), the summary streamed (``app.demo.run_demo``)."""
    import tempfile

    from anklebot_hil.app.demo import run_demo

    with tempfile.TemporaryDirectory() as tmp:
        summary = run_demo(
            load_profile(), experiment=1, duration_s=seconds, rate_hz=rate, realtime=True, output=Path(tmp),
            quiet=True, rt_priority=rt_priority,
        )  # fmt: skip
    return figures(summary, seconds)


def figures(summary: dict, seconds: float) -> dict:
    """A session summary's loop timing, latched stops and the emulator process's own figures."""
    out = dict(summary["timing"])
    out["latched"] = summary["safety"]["latched_now"]
    fw = summary["firmware"]
    out["fw_overruns"] = int(fw.get("counters", {}).get("rt_overruns", 0))
    late_max = fw.get("timing", {}).get("late_max_s")  # the emulator process's longest tick lateness
    if late_max is not None:
        out["fw_late_max_s"] = float(late_max)
        out["fw_late_max_at_s"] = float(fw["timing"]["late_max_at_s"])  # when (emulator time)
    fw_cpu = fw.get("timing", {}).get("cpu_s")  # the emulator process reports its CPU time
    if fw_cpu is not None:
        out["fw_cpu_share"] = fw_cpu / seconds
    return out


def missing_explained(run: dict, missing_after_cycles: int, rate: float) -> str | None:
    """Why ``*_MISSING`` latched, when the emulator's own timing explains it: its longest tick lateness
    exceeds the daemon's missing-frame limit, so its frames really stopped for longer (a host stall of
    the emulator process, not the daemon's loop). None: not latched, or not explained so."""
    late = run.get("fw_late_max_s")
    if late is None or not any(f.endswith("_MISSING") for f in run["latched"]):
        return None
    limit = missing_after_cycles / rate
    if late <= limit:
        return None
    at = run.get("fw_late_max_at_s")
    return (
        f"the emulator process's longest tick lateness {late * 1e3:.1f} ms"
        + (f" (at {at:.2f} s)" if at is not None else "")
        + f" > the missing-frame limit ({missing_after_cycles} cycles = {limit * 1e3:.1f} ms): its frames "
        "stopped, a host stall of the emulator"
    )


def run_round(a: argparse.Namespace) -> dict[str, dict]:
    """One sequence: empty loop, the daemon arrangements, empty loop again (see the module docstring)."""
    rt = a.rt_priority
    runs = {"empty": empty_loop(a.seconds, a.rate, rt)}
    if not a.no_thread:
        runs["fw-thread"] = daemon_with("thread", a.seconds, a.rate, rt)
    runs["fw-process"] = daemon_with("process", a.seconds, a.rate, rt)
    if a.control:
        runs["control"] = control_loop(a.seconds, a.rate, rt, runs["fw-process"]["compute"]["p50_us"])
    for us in a.control_us:  # the sweep: how long a cycle this host lets through (docs/hot-path.md)
        runs[f"control {us:g}us"] = control_loop(a.seconds, a.rate, rt, us)
    if a.log:
        runs["demo+log"] = demo_logged(a.seconds, a.rate, rt)
    runs["empty again"] = empty_loop(a.seconds, a.rate, rt)
    return runs


def overrun_rate_ratio(k: int, k_base: int, base_runs: int = 1) -> tuple[float, float, float] | None:
    """The ratio of a run's overrun rate to the empty loops' (``k_base`` overruns in ``base_runs`` runs
    of the same length) with its exact 95 % confidence interval (Poisson counts: conditional on the
    total, ``k`` is binomial; Clopper-Pearson via scipy). None when neither had an overrun. Counts of a
    few overruns cannot tell 1.5x from 1x or 5x; this says how far they can. It takes overruns as
    independent; they come in bursts (one host stall, several late cycles), so the true interval is
    wider still: a narrow one here is not proof, a wide one is a reason to repeat the run."""
    from scipy.stats import binomtest

    n = k + k_base
    if n == 0:
        return None
    ci = binomtest(k, n).proportion_ci(0.95, method="exact")

    def ratio(p: float) -> float:
        return float("inf") if p >= 1.0 else p / (1.0 - p) * base_runs

    return ratio(k / n), ratio(ci.low), ratio(ci.high)


def rate_ratio_words(rr: tuple[float, float, float] | None) -> str:
    """``rate ratio 2.0 (95 % CI 0.6-8.6): ...`` with what the interval says of the 1.5x bound."""
    if rr is None:
        return "no overruns in either"
    r, lo, hi = rr
    where = "above 1.5x" if lo > 1.5 else ("below 1.5x" if hi < 1.5 else "the counts cannot tell")
    return f"rate ratio {r:.2f} (95 % CI {lo:.2f}-{hi:.2f}): {where}"


def pooled_rate_lines(rounds: list[dict[str, dict]]) -> list[str]:
    """Each non-empty run's overruns summed over all sequences against both empty loops' sums (twice
    as many runs of the same length): the rate ratio of ``--repeat N`` as a whole, with its interval."""
    k_base = sum(r["empty"]["overruns"] + r["empty again"]["overruns"] for r in rounds)
    names = [n for n in rounds[0] if n not in ("empty", "empty again")]
    lines = []
    for name in names:
        k = sum(r[name]["overruns"] for r in rounds)
        words = rate_ratio_words(overrun_rate_ratio(k, k_base, 2))
        lines.append(f"  {name:<24} {k} overruns against {k_base} in {2 * len(rounds)} empty loops: {words}")
    return lines


def report_round(runs: dict[str, dict], lu: float, rate: float) -> dict[str, bool]:
    """Print one sequence's table and verdicts; returns, per daemon arrangement, whether it is within the
    acceptance against the mean of both empty loops (and against the first one, ``<name> vs first``)."""
    from anklebot_hil.safety.config import SafetyConfig

    missing_after = SafetyConfig().missing_after_cycles
    print(
        f"{'loop':<14} {'late p50':>9} {'p99':>9} {'p99 ulu':>8} {'max':>8} {'cpu p50':>8} {'cpu ulu':>8} "
        f"{'overruns':>9} {'stalls':>7} {'skipped':>8} {'fw overr.':>9}  latched"
    )
    for name, s in runs.items():
        lt, cp = s["lateness"], s["compute"]
        print(
            f"{name:<14} {lt['p50_us']:>9.0f} {lt['p99_us']:>9.0f} {lt['p99_us'] / lu:>8.0f} "
            f"{lt['max_us']:>8.0f} "
            f"{cp['p50_us']:>8.0f} {cp['p50_us'] / lu:>8.0f} {s['overruns']:>9d} "
            f"{s['stalls_over_10_periods']:>7d} {s['skipped_deadlines']:>8d} "
            f"{s.get('fw_overruns', 0):>9d}  {','.join(s['latched']) or '-'}"
        )
    for name, s in runs.items():
        if "loop_cpu_share" in s:
            fw_share = f", emulator process {100 * s['fw_cpu_share']:.0f} %" if "fw_cpu_share" in s else ""
            print(
                f"{name}: loop thread CPU {s['loop_cpu_per_cycle_us']:.0f} us per cycle "
                f"({100 * s['loop_cpu_share']:.0f} % of a core){fw_share}"
            )
    first, again = runs["empty"], runs["empty again"]
    bases = {  # the host drifts: compare with the first empty loop, and with the mean of both
        # (overruns summed over the base's runs, how many runs, their lateness p99)
        "the first empty loop's": (first["overruns"], 1, first["lateness"]["p99_us"]),
        "the mean of both empty loops'": (
            first["overruns"] + again["overruns"],
            2,
            (first["lateness"]["p99_us"] + again["lateness"]["p99_us"]) / 2,
        ),
    }
    verdicts: dict[str, bool] = {}
    for name in (n for n in runs if n != "empty"):
        s = runs[name]
        for what, (k_base, n_base, b_p99) in bases.items():
            if name == "empty again" and what != "the first empty loop's":
                continue
            r_over = s["overruns"] / max(k_base / n_base, 1)
            r_p99 = s["lateness"]["p99_us"] / (b_p99 or 1.0)
            ok = r_over <= 1.5 and r_p99 <= 1.5 and not s["latched"]
            said = f"{name}: overruns {r_over:.2f}x, lateness p99 {r_p99:.2f}x {what}"
            said += f" [overrun {rate_ratio_words(overrun_rate_ratio(s['overruns'], k_base, n_base))}]"
            if name.startswith("control"):  # a yardstick for the daemon's runs, not one of them
                print(f"{said} (not an acceptance run)")
                continue
            verdicts[name if what.startswith("the mean") else f"{name} vs first"] = ok
            verdict = "within" if ok else "outside"
            print(f"{said}; latched {len(s['latched'])} -> {verdict} the 1.5x acceptance")
        why = missing_explained(s, missing_after, rate)
        if why is not None:
            print(f"{name}: latched because {why}")
    return verdicts


def us_list(text: str) -> list[float]:
    """An argparse type for a comma-separated list of durations in us, each >= 0 (``--control-us 0,25,50``
    here, ``--idle-us`` of idle_cost.py)."""
    try:
        out = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of numbers: {text!r}") from None
    if any(x < 0 for x in out):
        raise argparse.ArgumentTypeError(f"durations must be >= 0 us: {text!r}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rate", type=float, default=2000.0)
    ap.add_argument("--rt-priority", type=int, default=None, help="SCHED_FIFO priority of the loops (root)")
    ap.add_argument("--repeat", type=int, default=1, help="run the whole sequence N times, then a tally")
    ap.add_argument("--no-thread", action="store_true", help="leave out the fw-thread arrangement")
    ap.add_argument("--log", action="store_true", help="also demo+log: demo --realtime with its MCAP log")
    ap.add_argument("--control", action="store_true", help="also control: emulator + fixed work")
    ap.add_argument(
        "--control-us", type=us_list, default=[], metavar="US,US,...",
        help="also a control run per fixed work budget (us per cycle): overruns against cycle length",
    )  # fmt: skip
    a = ap.parse_args()
    if a.repeat < 1:
        ap.error("--repeat must be >= 1")
    policy = f"SCHED_FIFO {a.rt_priority}" if a.rt_priority is not None else "SCHED_OTHER"
    tally: dict[str, list[bool]] = {}
    rounds: list[dict[str, dict]] = []
    for k in range(a.repeat):
        lu0 = loop_unit()
        print(f"\n{a.seconds:g} s per loop at {a.rate:g} Hz, {policy}, {time.strftime('%Y-%m-%d %H:%M:%S')}"
              + (f", sequence {k + 1} of {a.repeat}" if a.repeat > 1 else ""))  # fmt: skip
        runs = run_round(a)
        rounds.append(runs)
        lu = (lu0 + loop_unit()) / 2
        print(f"loop unit: {lu:.3f} s (start {lu0:.3f} s); latency figures in us and in micro-lu (1e-6 lu)")
        for name, ok in report_round(runs, lu, a.rate).items():
            tally.setdefault(name, []).append(ok)
    if a.repeat > 1:
        print(f"\ntally of {a.repeat} sequences (within the 1.5x acceptance, nothing latched):")
        for name, oks in tally.items():
            print(f"  {name:<24} {sum(oks)} of {len(oks)}")
        print("pooled over the sequences (overrun rate ratio to the empty loops'):")
        print("\n".join(pooled_rate_lines(rounds)))


if __name__ == "__main__":
    main()
