"""Frozen encoder (issue #36, point 2): is it flagged before the joint is 0.05 rad off, without false alarms?

    .venv/bin/python benchmarks/frozen_encoder_matrix.py matrix          # ~3 min of CPU
    .venv/bin/python benchmarks/frozen_encoder_matrix.py study --seeds 0 1 2   # ~5 min per seed

``matrix``: lockstep sessions (simulated time) with ``freeze:encoder@T+10`` at three moments in every
experiment and mode; per cell the first ``ENC_FROZEN`` (cycles after the onset), the emulator's true
departure from the frozen reading then and at most over the 4 s after the onset, and whether the
torque stayed 0 after the flag (the motor-encoder cross-check, safety/plausibility.py). For contrast the
same cell with both encoders frozen (``freeze:motor_encoder`` too: the cross-check sees no disagreement,
only the torque-balance rule is left): cycles to 0.05 rad, its ``ENC_FROZEN``, and the evidence the
daemon had until 0.05 rad: the robot-side torque balance ``R = tau_r + tau_lc`` (range over the
interval) and the load-cell change since the freeze, with two rejected rules replayed on its records.

``study``: the study's sessions (6 users x 3 experiments, study seeds, ``app.study.study_specs``) without
a fault; counts false ``ENC_FROZEN`` / ``ENC_MISMATCH`` and, over every healthy stick phase (encoder
count unchanged for >= 10 frames after the first 2 s), the largest ``|R|`` and the largest load-cell
change 10 ms after the last count change (EMA, 5 ms), per mode. Where these healthy figures overlap the
matrix's evidence, no threshold on that signal separates a stuck joint from a frozen encoder
(docs/safety-plausibility.md). Not a test (tests/safety/test_frozen_encoder_matrix.py asserts the bound): the
figures are quoted in
docs/safety-plausibility.md.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict

import numpy as np

from anklebot_hil.app.session import run_emulated
from anklebot_hil.app.study import study_specs
from anklebot_hil.core.protocol_of_use import Mode
from anklebot_hil.core.record import COL
from anklebot_hil.device.profile import load_profile
from anklebot_hil.safety import MASK

RATE = 2000.0
HARM_RAD = 0.05
ENC = MASK["ENC_FROZEN"]
XCHECK = MASK["ENC_FROZEN"] | MASK["ENC_MISMATCH"]
#: (experiment, user, seed, freeze start s): Exp 1 passive 0-20 s, resistive 20-40 s, cooperative 40-60 s
#: (sine 0.25 Hz: reversals at odd t, fastest at even t); the gait's moments span its velocity range.
CELLS: tuple[tuple[int, int, int, float], ...] = (
    (1, 1, 0, 3.0),
    (1, 1, 0, 7.3),
    (1, 1, 0, 9.0),
    (1, 1, 0, 25.0),
    (1, 1, 0, 26.0),
    (1, 1, 0, 27.3),
    (1, 1, 0, 45.0),
    (1, 1, 0, 46.0),
    (1, 1, 0, 47.3),
    (2, 2, 0, 2.0),
    (2, 2, 0, 5.0),
    (2, 2, 0, 8.0),
    (3, 3, 0, 2.0),
    (3, 3, 0, 5.0),
    (3, 3, 0, 8.0),
)


def settled_lc_change(r: np.ndarray, settle: int = 20, alpha: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Per cycle: frames the count has been unchanged, and |EMA(tau_lc) - its value ``settle`` frames after
    the last count change| (0 before that): the load cell's change while the joint looks stuck."""
    th = r[:, COL["theta_rad"]]
    lc = r[:, COL["tau_lc_nm"]]
    run = np.zeros(len(r), np.int64)
    change = np.zeros(len(r))
    n, ema, l0 = 0, float(lc[0]), None
    for k in range(1, len(r)):
        ema += alpha * (float(lc[k]) - ema)
        if th[k] == th[k - 1]:
            n += 1
        else:
            n, l0 = 0, None
        if n == settle:
            l0 = ema
        run[k] = n
        change[k] = 0.0 if l0 is None else abs(ema - l0)
    return run, change


def load_cell_rule(r: np.ndarray, threshold_nm: float = 3.0) -> np.ndarray:
    """Offline replay of the rejected rule "count unchanged, settled |d tau_lc| > threshold"."""
    return settled_lc_change(r)[1] > threshold_nm


def stopping_rule(profile, r: np.ndarray, window: int = 4, counts: float = 3.0) -> np.ndarray:  # noqa: ANN001
    """Offline replay of the rejected stopping-distance rule (docs/safety-plausibility.md, item 3): from the
    speed the counts prove over the last ``window`` frames, the least distance the robot side lets the
    joint travel with the smallest inertia and the largest friction (+15 %) and torque error allowed."""
    ts = 1.0 / RATE
    q = 2.0 * np.pi / profile.encoder.counts_per_rev
    f = profile.friction
    i_min = profile.robot.inertia_kgm2 / 1.15
    i_max = profile.robot.inertia_kgm2 * 1.15
    tc, ts_max = 1.15 * f.coulomb_nm, 1.15 * f.static_nm
    b = 1.15 * (f.viscous_nms_per_rad + profile.robot.damping_nms_per_rad)
    c = np.rint(r[:, COL["theta_rad"]] / q).astype(np.int64)
    big_r = r[:, COL["tau_r_nm"]] + r[:, COL["tau_lc_nm"]]
    eps = 0.031 * np.abs(r[:, COL["tau_r_nm"]]) + 0.25
    out = np.zeros(len(r), bool)
    u = d = 0.0
    s = 1
    for j in range(window + 1, len(r)):
        if c[j] != c[j - 1]:
            dc = int(c[j] - c[j - window])
            s = 1 if dc > 0 else -1
            vbar = (abs(dc) - 1) * q / (window * ts) if abs(dc) >= 2 else 0.0
            vup = (np.abs(np.diff(c[j - window : j + 1])).max() + 1) * q / ts
            dmax = max(-s * big_r[k] + eps[k] + ts_max + b * vup for k in range(j - window + 1, j + 1))
            u = max(0.0, vbar - dmax / i_min * window * ts / 2.0)
            d = 0.0
        elif u > 0.0:
            dec = -s * big_r[j] + eps[j] + (tc if u > f.stiction_velocity_rad_s else ts_max) + b * u
            un = max(0.0, u - dec * ts / (i_min if dec > 0 else i_max))
            d += 0.5 * (u + un) * ts
            u = un
        out[j] = d > counts * q
    return out


def _first(mask: np.ndarray, ks: int) -> int | None:
    hit = np.flatnonzero(mask[ks:])
    return int(hit[0]) if len(hit) else None


def _stop_after(n: int):  # noqa: ANN202
    left = [n]

    def stop() -> bool:
        left[0] -= 1
        return left[0] < 0

    return stop


def run_cell(
    profile, experiment: int, user: int, seed: int, t0: float, faults: list[str], after_s: float = 4.0
):  # noqa: ANN001, ANN201
    """Records of one matrix cell (full-length protocol up to ``t0 + after_s``, so the segment
    boundaries are the study's) and the index of the onset cycle."""
    k0 = int(round(t0 * RATE))
    r = run_emulated(
        profile,
        experiment=experiment,
        user=user,
        seed=seed,
        faults=faults,
        stop=_stop_after(k0 + int(after_s * RATE)),
    ).records
    return r, int(np.searchsorted(r[:, COL["cycle"]], k0))


def cell(profile, experiment: int, user: int, seed: int, t0: float) -> dict:  # noqa: ANN001
    """One matrix cell: the joint encoder frozen (cross-check), then both encoders frozen (contrast)."""
    r, ks = run_cell(profile, experiment, user, seed, t0, [f"freeze:encoder@{t0}+10"])
    dep = np.abs(r[:, COL["true_theta_rad"]] - r[ks, COL["theta_rad"]])
    fl = r[:, COL["flags"]].astype(np.int64)
    kf = _first((fl & ENC) != 0, ks)
    out = {
        "experiment": experiment,
        "mode": Mode(int(r[ks, COL["mode"]])).name.lower(),
        "t0": t0,
        "dref": float(r[ks, COL["dtheta_ref_rad_s"]]),
        "flag_cycles": kf,
        "dep_at_flag": None if kf is None else float(dep[ks + kf]),
        "dep_max": float(dep[ks:].max()),
        "torque_zero_after": kf is not None and bool((r[ks + kf :, COL["tau_cmd_nm"]] == 0.0).all()),
        "mismatch": bool((fl[ks:] & MASK["ENC_MISMATCH"]).any()),
    }
    # contrast: both encoders frozen, only the torque-balance rule can see it
    r, ks = run_cell(
        profile, experiment, user, seed, t0, [f"freeze:encoder@{t0}+10", f"freeze:motor_encoder@{t0}+10"]
    )
    dep = np.abs(r[:, COL["true_theta_rad"]] - r[ks, COL["theta_rad"]])
    late = np.flatnonzero(dep[ks:] > HARM_RAD)
    k50 = ks + int(late[0]) if len(late) else None
    fl = r[:, COL["flags"]].astype(np.int64)
    kb = _first((fl & ENC) != 0, ks)
    end = k50 if k50 is not None else len(r) - 1
    rr = r[ks : end + 1, COL["tau_r_nm"]] + r[ks : end + 1, COL["tau_lc_nm"]]
    lc = r[ks : end + 1, COL["tau_lc_nm"]] - r[ks, COL["tau_lc_nm"]]
    rules = {"lc": _first(load_cell_rule(r), ks), "stop": _first(stopping_rule(profile, r), ks)}
    out["both"] = {
        "rules": {k: (v, None if v is None else float(dep[ks + v])) for k, v in rules.items()},
        "cycles_to_harm": None if k50 is None else k50 - ks,
        "flag_cycles": kb,
        "dep_at_flag": None if kb is None else float(dep[ks + kb]),
        "R_range": (float(np.abs(rr).min()), float(np.abs(rr).max())),
        "dlc_max": float(np.abs(lc).max()),
    }
    return out


def _rule(x: tuple[int | None, float | None]) -> str:
    return "none" if x[0] is None else f"{x[0]}, {x[1]:.3f}"


def matrix() -> None:
    profile = load_profile()
    print(
        "| exp | mode | freeze at (s) | ref velocity (rad/s) | ENC_FROZEN after (cycles)"
        " | true departure at flag (rad) | max true departure in 4 s (rad) | torque 0 after flag |"
    )
    print("|---|---|---|---|---|---|---|---|")
    both = []
    for e, u, s, t0 in CELLS:
        c = cell(profile, e, u, s, t0)
        flag = "none" if c["flag_cycles"] is None else str(c["flag_cycles"])
        dep = "-" if c["dep_at_flag"] is None else f"{c['dep_at_flag']:.4f}"
        print(
            f"| {e} | {c['mode']} | {t0:g} | {c['dref']:+.3f} | {flag} | {dep} | {c['dep_max']:.4f} "
            f"| {'yes' if c['torque_zero_after'] else 'NO'} |",
            flush=True,
        )
        both.append(c)
    print("\nBoth encoders frozen (the cross-check sees no disagreement; the torque-balance rule alone):\n")
    print(
        "| exp | mode | freeze at (s) | cycles to 0.05 rad | ENC_FROZEN after (cycles)"
        " | true departure at flag (rad) | \\|R\\| until 0.05 rad (N m)"
        " | max \\|d tau_lc\\| (N m)"
        " | load-cell rule (cycles, departure)"
        " | stopping rule (cycles, departure) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for c in both:
        b = c["both"]
        flag = "none" if b["flag_cycles"] is None else str(b["flag_cycles"])
        dep = "-" if b["dep_at_flag"] is None else f"{b['dep_at_flag']:.3f}"
        lo, hi = b["R_range"]
        print(
            f"| {c['experiment']} | {c['mode']} | {c['t0']:g} | {b['cycles_to_harm']} | {flag} | {dep} "
            f"| {lo:.2f}-{hi:.2f} | {b['dlc_max']:.2f} | {_rule(b['rules']['lc'])} "
            f"| {_rule(b['rules']['stop'])} |",
            flush=True,
        )


def stick_evidence(r: np.ndarray, skip: int = 4000) -> dict[int, tuple[float, float]]:
    """Per mode: max |R| and max settled load-cell change over healthy stick phases (>= 10 frames)."""
    run, change = settled_lc_change(r)
    big_r = np.abs(r[:, COL["tau_r_nm"]] + r[:, COL["tau_lc_nm"]])
    mode = r[:, COL["mode"]].astype(int)
    out = {}
    for m in np.unique(mode[skip:]):
        sel = np.zeros(len(r), bool)
        sel[skip:] = mode[skip:] == m
        stuck = sel & (run >= 10)
        out[int(m)] = (float(big_r[stuck].max()) if stuck.any() else 0.0, float(change[sel].max()))
    return out


def study(seeds: list[int]) -> None:
    profile = load_profile()
    worst: dict[int, list[float]] = defaultdict(lambda: [0.0, 0.0])
    false_flags = sessions = 0
    cpu0 = time.process_time()
    for seed in seeds:
        for spec in study_specs(range(1, 7), (1, 2, 3), seed, None):
            r = run_emulated(profile, experiment=spec.experiment, user=spec.user, seed=spec.seed).records
            sessions += 1
            fl = r[:, COL["flags"]].astype(np.int64)
            hit = int(((fl & XCHECK) != 0).any())
            false_flags += hit
            for m, (big, dlc) in stick_evidence(r).items():
                worst[m][0] = max(worst[m][0], big)
                worst[m][1] = max(worst[m][1], dlc)
            print(f"seed {seed} user {spec.user} exp {spec.experiment}: false flag {hit}", flush=True)
    cpu = time.process_time() - cpu0
    print(f"{sessions} sessions, {cpu:.0f} s CPU; sessions with ENC_FROZEN or ENC_MISMATCH: {false_flags}")
    for m in sorted(worst):
        big, dlc = worst[m]
        name = Mode(m).name.lower()
        print(f"{name}: healthy stick phases max |R| {big:.2f} N m, max settled |d tau_lc| {dlc:.2f} N m")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("matrix")
    st = sub.add_parser("study")
    st.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    a = ap.parse_args()
    if a.cmd == "matrix":
        matrix()
    else:
        study(a.seeds)


if __name__ == "__main__":
    main()
