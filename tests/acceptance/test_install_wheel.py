"""A regular (non-editable) install works: the README's lab-PC steps 2-3 run on a copy of the checkout,
into a fresh venv outside it, and the installed programs run from ``/``.

Slow (a real ``pip install .``: builds the wheel, installs the dependencies from pip's cache): marked
``slow``; ``.ci/run`` runs it as its own step. What it proves:
- the wheel carries the DBC, the default profile and the default Zenoh config as real files (in the
  checkout ``anklebot_hil/data/*`` are symlinks to ``device_profiles/`` and ``config/``);
- ``anklebot-hil demo --duration 2 --json`` (cwd ``/``) runs 4000 cycles with no lost frames or stop,
  and its MCAP log shows the ankle following theta_ref;
- ``anklebot-hil doctor --config <etc>/daemon.toml`` loads the installed config, profile and DBC;
- ``python -m firmware_sim --help`` works.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.slow
_IGNORE = shutil.ignore_patterns(
    ".git", ".venv*", "__pycache__", "*.egg-info", "build", "runs", "logs", "reports", ".*_cache"
)


def _lab_pc_steps() -> str:
    """The shell lines of steps 2-3 of "Install on the lab PC" (README.md, or its docs/ page)."""
    for doc in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        text = doc.read_text() if doc.exists() else ""
        m = re.search(r"^#+ Install on the lab PC\n(.*?)(?=^#+ |\Z)", text, re.S | re.M)
        if m is None:
            continue
        sec = m.group(1)
        steps = re.split(r"^\d+\. ", sec, flags=re.M)  # steps[k] = text of step k
        blocks = [b for s in steps[2:4] for b in re.findall(r"```sh\n(.*?)```", s, re.S)]
        if blocks:
            return "".join(textwrap.dedent(b) for b in blocks)
    raise AssertionError("no 'Install on the lab PC' section with steps 2-3 in README.md or docs/")


def _run(cmd: list[str] | str, cwd: Path | str, timeout: float, **kw: object) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    env["PIP_NO_COMPILE"] = "1"  # no .pyc for all of scipy/pandas/matplotlib: minutes on a loaded host
    p = subprocess.run(
        cmd,
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        shell=isinstance(cmd, str),
        **kw,
    )
    return p


def test_readme_lab_pc_install_then_demo_doctor_and_emulator_from_root(tmp_path: Path) -> None:
    src = tmp_path / "checkout"  # a fresh clone: the committed tree, symlinks kept as symlinks
    shutil.copytree(REPO, src, symlinks=True, ignore=_IGNORE)
    assert (src / "anklebot_hil" / "data" / "anklebot.dbc").is_symlink()
    root = tmp_path / "root"  # stands in for / : /opt and /etc of the lab PC
    script = _lab_pc_steps()
    script = script.replace("/opt/", f"{root}/opt/").replace("/etc/", f"{root}/etc/")
    script = script.replace("-g anklebot ", "")  # no such group on a CI host (step 1 makes it)
    script = script.replace("python3 -m venv", f"{sys.executable} -m venv")  # the interpreter under test
    p = _run(["bash", "-euxo", "pipefail", "-c", script], cwd=src, timeout=1500)
    assert p.returncode == 0, f"README steps 2-3 failed:\n{script}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"

    venv = root / "opt" / "anklebot-hil" / "venv"
    etc = root / "etc" / "anklebot-hil"
    site = next((venv / "lib").glob("python3*/site-packages"))
    assert not list(site.glob("__editable__*")), "a regular install, not an editable one"
    for name, one_copy in (
        ("anklebot.dbc", REPO / "device_profiles" / "anklebot.dbc"),
        ("anklebot.toml", REPO / "device_profiles" / "anklebot.toml"),
        ("zenoh-default.json5", REPO / "config" / "zenoh-default.json5"),
    ):
        f = site / "anklebot_hil" / "data" / name
        assert f.is_file() and not f.is_symlink(), f"{f}: not a real file in the installed package"
        assert f.read_bytes() == one_copy.read_bytes()

    # doctor with the installed config: config, profile (/etc copy) and the packaged DBC all load
    p = _run([str(venv / "bin" / "anklebot-hil"), "doctor", "--config", str(etc / "daemon.toml")], "/", 300)
    out = p.stdout
    assert re.search(r"^\[ OK \] config: .*daemon\.toml loaded", out, re.M), out
    assert re.search(rf"^\[ OK \] DBC: {re.escape(str(site))}/anklebot_hil/data/anklebot\.dbc", out, re.M), (
        out
    )
    assert re.search(rf"^\[ OK \] device profile: {re.escape(str(etc))}/anklebot\.toml", out, re.M), out
    assert p.returncode in (0, 1) and "Traceback" not in p.stderr, p.stderr  # 1: this host has no can0

    p = _run([str(venv / "bin" / "python"), "-m", "firmware_sim", "--help"], "/", 300)
    assert p.returncode == 0 and "--profile" in p.stdout and "--channel" in p.stdout, p.stdout + p.stderr

    out_dir = tmp_path / "run"
    p = _run(
        [str(venv / "bin" / "anklebot-hil"), "demo", "--duration", "2", "--json", "--output", str(out_dir)],
        "/",
        900,
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    s = json.loads(p.stdout[p.stdout.find("{") :])
    assert s["cycles"] == 4000 and s["simulated_s"] == pytest.approx(2.0)
    fr = s["frames"]
    assert fr["dropped"] == 0 and fr["malformed"] == 0 and fr["unknown_id"] == 0
    assert fr["sent"] >= 4000 and fr["received"] >= 3 * 4000  # encoder, current, load cell every cycle
    assert s["records_dropped"] == 0 and s["safety"]["latched_now"] == []
    mcap = Path(s["outputs"]["mcap"])
    assert mcap.is_file() and mcap.is_relative_to(out_dir)

    # the demo's own log, read back by the installed package: the ankle follows theta_ref
    code = (
        "import json, sys, numpy as np\n"
        "from anklebot_hil.io.mcap_recover import load_records\n"
        "from anklebot_hil.core.record import COL\n"
        "r = load_records(sys.argv[1]); late = r[len(r) // 2 :]\n"
        "err = late[:, COL['theta_rad']] - late[:, COL['theta_ref_rad']]\n"
        "ref = late[:, COL['theta_ref_rad']]\n"
        "print(json.dumps({'n': len(r), 'rms': float(np.sqrt(np.mean(err**2))),"
        " 'ref_rms': float(np.sqrt(np.mean((ref - ref.mean()) ** 2)))}))\n"
    )
    p = _run([str(venv / "bin" / "python"), "-c", code, str(mcap)], "/", 300)
    assert p.returncode == 0, p.stderr[-3000:]
    t = json.loads(p.stdout)
    assert t["n"] == 4000
    # second 2 of passive mode, still inside the 2 s torque ramp-in ([experiment].ramp_s; the summary's
    # tracking metrics drop those 2 s): 0.073 rad measured (lockstep, seed 0: deterministic)
    assert math.isfinite(t["rms"]) and t["rms"] < 0.1, t
    assert t["ref_rms"] > 0.01, t  # theta_ref moves: a zero error is not a trivial pass


#: a session whose records depend on everything the compiled build compiles (emulator, loop, safety,
#: frame bookkeeping under drop/duplicate/delay faults): the sha256 of its records, wall-clock column zeroed
_RECORD_HASH = """
import json, numpy as np
from anklebot_hil.app.session import run_emulated
from anklebot_hil.core.record import COL, records_digest
from anklebot_hil.device.profile import load_profile
from anklebot_hil.hot_path import hot_path_build
res = run_emulated(load_profile(), experiment=2, user=1, duration_s=3.0, seed=3,
                   faults=["drop:encoder@1.0+0.3", "duplicate:current@1.5+0.2", "delay:load_cell@2.0+0.3"])
r = res.records
flags = int(np.bitwise_or.reduce(r[:, COL["flags"]].astype(np.int64)))
print(json.dumps({"sha256": records_digest(r), "n": len(r), "flags": flags, "build": hot_path_build().kind}))
"""


# The protocol's error contract in the compiled build (the unit tests run pure Python): odd values are
# EncodeFailed, bad ids and out-of-range payloads MalformedFrame, never a TypeError or OverflowError
# from typed compiled code; every frame's codec is the compiled dbc_codecs one.
_COMPILED_PROTOCOL = r"""
import json
from anklebot_hil.device import dbc_codecs
from anklebot_hil.device.protocol import EncodeFailed, MalformedFrame, MalformedKind, Protocol
p = Protocol()
wrong = []
for v in (10**400, -(10**400), 2**70, float("nan"), float("inf"), "1", None, 1 + 0j):
    for i in range(4):
        args = [0.5, 1, 0, 7]
        args[i] = v
        try:
            p.packer("MOTOR_CMD")(*args)
            wrong.append(f"MOTOR_CMD {i} = {v!r:.20} encoded")
        except EncodeFailed:
            pass
for fid in (None, "0x110", 1.5, [1], 0x7FF):
    try:
        p.decode(fid, b"\x00\x00\x00")
        wrong.append(f"id {fid!r} decoded")
    except MalformedFrame:
        pass
try:
    p.decode(p.id.MOTOR_CURRENT, (0x7FFF).to_bytes(6, "little"))  # 32.767 A, outside [-20, 20]
    wrong.append("32.767 A decoded")
except MalformedFrame as exc:
    assert exc.kind is MalformedKind.RANGE, exc.kind
print(json.dumps({"wrong": wrong, "prebuilt": sorted(n for n, c in p.codecs.items() if c and c.prebuilt),
                  "module": dbc_codecs.__file__, "bytes": p.packer("MOTOR_CMD")(1.234, 1, 0, 17).hex()}))
"""


def test_compiled_wheel_records_are_bit_identical_to_pure_python(tmp_path: Path) -> None:
    """``ANKLEBOT_HIL_MYPYC=1 pip install .`` (docs/hot-path.md, "The compiled build") into a fresh venv:
    every module of ``COMPILED_MODULES`` imports as an extension, doctor and the demo say so, a
    faulted 3 s session's records hash the same as this (pure-Python) checkout's, and the protocol
    keeps its error contract there."""
    from anklebot_hil.hot_path import COMPILED_MODULES

    src = tmp_path / "checkout"
    shutil.copytree(REPO, src, symlinks=True, ignore=_IGNORE)
    venv = tmp_path / "venv"
    p = _run([sys.executable, "-m", "venv", str(venv)], tmp_path, 300)
    assert p.returncode == 0, p.stderr
    p = _run(f"ANKLEBOT_HIL_MYPYC=1 {venv}/bin/python -m pip install -q {src}", tmp_path, 1800)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-5000:]
    site = next((venv / "lib").glob("python3*/site-packages"))
    for name in COMPILED_MODULES:
        path = site.joinpath(*name.split("."))
        assert list(path.parent.glob(path.name + ".cpython-*.so")), f"{name}: not compiled in {site}"

    p = _run([str(venv / "bin" / "python"), "-c", _RECORD_HASH], "/", 600)
    assert p.returncode == 0, p.stderr[-3000:]
    compiled = json.loads(p.stdout)
    out: dict[str, str] = {}
    with contextlib.redirect_stdout(io.StringIO()) as buf:
        exec(_RECORD_HASH, out)  # noqa: S102 - the same script, here on the pure-Python checkout
    pure = json.loads(buf.getvalue())
    assert pure["build"] == "python" and compiled["build"] == "mypyc"
    assert compiled["n"] == pure["n"] == 6000
    assert pure["flags"] != 0  # the faults showed in the flags: the hash covers the fault paths
    assert compiled["sha256"] == pure["sha256"], "the compiled build's records differ from pure Python's"

    p = _run([str(venv / "bin" / "python"), "-c", _COMPILED_PROTOCOL], "/", 300)
    assert p.returncode == 0, p.stderr[-3000:]
    proto = json.loads(p.stdout)
    assert proto["wrong"] == []
    assert proto["module"].endswith(".so") and len(proto["prebuilt"]) == 10
    assert proto["bytes"] == "d2040111"  # 1.234 N m = 1234 = 0x04D2, enable, seq 17

    p = _run([str(venv / "bin" / "anklebot-hil"), "doctor"], "/", 300)
    n = len(COMPILED_MODULES)
    assert f"[ OK ] hot path: compiled by mypyc ({n} modules)" in p.stdout, p.stdout
    p = _run(
        [
            str(venv / "bin" / "anklebot-hil"),
            "demo",
            "--duration",
            "1",
            "--json",
            "--output",
            str(tmp_path / "run"),
        ],
        "/",
        600,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    s = json.loads(p.stdout[p.stdout.find("{") :])
    assert s["hot_path"] == "mypyc" and s["cycles"] == 2000 and s["safety"]["latched_now"] == []
