"""Issue #40's tuning acceptance on the emulator: tune on study seed 0 (six users, Experiments 1-3),
evaluate on the held-out sessions of study seed 31; per KF, GMO, KF-M: the evaluation set's median
NRMSE per condition (experiment x mode) before and after, how many conditions improved (needs >= 4
of 5) and the worst change (needs <= +5 %); the run's trials per minute.

    .venv/bin/python benchmarks/tune_acceptance.py [--out /tmp/tune-acceptance] [--trials 100]
        [--scheduler tcp://HOST:8786]

Two 18-session studies (about 2-4 min each on the 2-core host when quiet) and the tuning (each
trial replays the 18 tuning sessions). Studies already in ``--out`` are reused.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from anklebot_hil.app.study import run_study
from anklebot_hil.app.tune import run_tune
from anklebot_hil.device.profile import DEFAULT_PROFILE

PAPER = {"kf_int": "KF", "gmo_int": "GMO", "kfm_int": "KF-M"}


def study(out: Path, seed: int, scheduler: str | None) -> Path:
    d = out / f"study-seed{seed}"
    if not (d / "observations.csv").exists():
        t0 = time.perf_counter()
        run_study(DEFAULT_PROFILE, d, seed=seed, scheduler=scheduler)
        print(f"study seed {seed}: {time.perf_counter() - t0:.0f} s wall", flush=True)
    return d / "logs"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("/tmp/tune-acceptance"))
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scheduler", default=None)
    a = ap.parse_args()
    tuning, held = study(a.out, 0, a.scheduler), study(a.out, 31, a.scheduler)
    res = run_tune(
        [tuning],
        a.out / "tune",
        eval_sessions=[held],
        params=[p for inst in PAPER for p in (f"{inst}.q", f"{inst}.r", f"{inst}.K_I") if _known(p)],
        n_trials=a.trials,
        seed=a.seed,
        scheduler=a.scheduler,
        progress=lambda d, n, b: print(f"trial {d}/{n}: best mean {b:.4f}", flush=True),
    )
    print(f"{res.trials} trials over {len(res.tuning)} sessions in {res.wall_s:.0f} s: "
          f"{res.trials_per_min:.2f} trials/min")  # fmt: skip
    print("| estimator | experiment | mode | eval NRMSE before | after | change |")
    print("|---|---|---|---|---|---|")
    ok = True
    for r in res.results:
        changes = {k: (r.eval_after[k] - v) / v for k, v in r.eval_before.items()}
        for (exp, mode), c in changes.items():
            b, after = r.eval_before[(exp, mode)], r.eval_after[(exp, mode)]
            print(f"| {PAPER[r.instance]} | {exp} | {mode} | {b:.4f} | {after:.4f} | {c:+.1%} |")
        better, worst = sum(c < 0 for c in changes.values()), max(changes.values())
        passed = better >= 4 and worst <= 0.05
        ok &= passed
        print(f"{PAPER[r.instance]}: {better} of {len(changes)} conditions better, worst {worst:+.1%}, "
              f"verdict {r.verdict}: {'PASS' if passed else 'FAIL'}")  # fmt: skip
    print("acceptance:", "PASS" if ok else "FAIL", f"(report: {res.report})")


def _known(name: str) -> bool:
    from anklebot_hil.app.tune import tunable

    inst, _, p = name.partition(".")
    return p in tunable().get(inst, {})


if __name__ == "__main__":
    main()
