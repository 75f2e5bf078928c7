#!/usr/bin/env bash
# End-to-end check on a REAL SocketCAN bus: emulator and daemon as two processes on vcan0.
#
# This host's kernel has no SocketCAN, so everything runs inside the throw-away QEMU guest of
# ../shared/tools/vcan-vm/run-in-vcan-vm (real vcan0/vcan1, the host's / shared over 9p):
#   - candump -L vcan0 records the control bus,
#   - python -m firmware_sim (the emulator) on vcan0 (+ sim channel on vcan1),
#   - anklebot-hil run --config <generated: socketcan vcan0, 100 Hz, clock "firmware", zenoh off> --duration 8 --json.
# Paced: the emulator runs with --paced (once commanded, each tick waits for the daemon's MOTOR_CMD; until then it ticks at 20 Hz)
# and the daemon with [loop] clock = "firmware" (each cycle starts on the firmware's LOAD_CELL frame):
# under TCG a Python cycle costs 20-40x the host's and varies with the host's load, and a wall-clock
# rate made the result depend on that (watchdog trips, overruns). Paced, both processes share device
# time over the real vcan0: a slower guest makes the run longer, not different, so the profile's own
# watchdog and the default safety limits apply unchanged.
# Then, on the host: the daemon's JSON summary must show the ankle following theta_ref (correlation
# and relative RMS error per mode, no stop latched) and zero malformed / dropped frames, and `python -m cantools decode device_profiles/anklebot.dbc` must decode the log.
# The same VM then runs the CANopen profile on vcan0 (PROTOCOLS, default "dbc canopen"): python -m firmware_sim
# --protocol canopen (CiA 402 drive + CiA 404 force sensor, one tick per SYNC: paced by the daemon, the SYNC
# producer) and the daemon on device_profiles/anklebot_canopen.toml ("firmware" clock: each cycle starts on
# the force sensor's TPDO, so paced as the DBC run); the same summary assertions, and its candump decoded by .ci/canopen_candump.py (the
# `canopen` package's PDO maps of the EDS): every frame accounted for, counts checked against the daemon's.
#
# Never skips: if the VM cannot start, it says so loudly and exits non-zero.
#
# usage: .ci/vcan_check.sh            (from anywhere; needs root for apt-get if can-utils is missing)
# knobs (environment): VENV (.venv), RATE (100), DURATION (8), TRACKING_CORR_MIN (0.8),
#   TRACKING_REL_MAX (0.75; the lockstep demo's passive segment is ~0.5), MAX_SEQ_GAPS (-1 = report only),
#   PACED (1; 0 = the old wall-clock run: realtime clock, free-running emulator), PACE_TIMEOUT_MS (10000: a daemon stall longer than this trips the firmware watchdog),
#   FW_WATCHDOG_MS / FW_HB_TIMEOUT_S / SAFETY_MISSING_CYCLES (empty = the profile's and defaults; the
#   PACED=0 run sets 500 / 2.0 / RATE, the most [safety] allows: 1 s), LOG (0: no MCAP logger in the guest), VM_TIMEOUT (2400 s),
#   FW_START_TIMEOUT (420 s; exit 40 if the emulator is not up by then), VCAN_VM_TOOL, DAEMON_CMD / FW_CMD (override the two commands),
#   DAEMON_ARGS (extra `run` options), DAEMON_DBC (the daemon's [bus].dbc; the log is still decoded
#   with DBC), NO_RETRY=1 (no second attempt at half the rate), KEEP=1 (keep the work dir),
#   PROTOCOLS ("dbc canopen": which runs, in order), CANOPEN_PROFILE (the emulator's and, unless
#   DAEMON_CANOPEN_PROFILE names another, the daemon's CANopen profile), CO_DAEMON_CMD (the CANopen daemon).
set -uo pipefail

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)

# A failed attempt (exit 1: assertions) is retried ONCE (unpaced: at half the rate), and said so loudly: a guest
# slowed by a loaded host must not refuse good work, a broken daemon fails both attempts
# (.ci/vcan_negative.sh shows it). NO_RETRY=1: one attempt only.
if [ -z "${VCAN_ATTEMPT:-}" ]; then
	VCAN_ATTEMPT=1 bash "${BASH_SOURCE[0]}" "$@"
	rc=$?
	[ "$rc" = 1 ] && [ "${NO_RETRY:-0}" != 1 ] || exit $rc
	# Paced (the default), the guest's speed does not matter, and half the rate would make the 20 ms
	# watchdog one tick instead of two (at 50 Hz a single late command trips it: seen 2026-12-17):
	# the retry keeps the rate. Unpaced (PACED=0), half the rate (floor 50 Hz) as before.
	if [ "${PACED:-1}" = 1 ]; then r2=${RATE:-100}; else r2=$(( ${RATE:-100} / 2 < 50 ? 50 : ${RATE:-100} / 2 )); fi
	echo "################################################################################" >&2
	echo "## vcan_check: RETRY: attempt 1 failed its assertions; attempt 2 at RATE=$r2 Hz" >&2
	echo "################################################################################" >&2
	VCAN_ATTEMPT=2 RATE=$r2 bash "${BASH_SOURCE[0]}" "$@"
	rc=$?
	[ "$rc" = 0 ] && echo "vcan_check: PASSED ON RETRY (attempt 2, $r2 Hz): attempt 1 failed, see above" >&2
	exit $rc
fi
VM=${VCAN_VM_TOOL:-}
if [ -z "$VM" ]; then # next to the checkout (../shared), else this host's shared tools
	for VM in "$REPO/../shared/tools/vcan-vm/run-in-vcan-vm" /work/shared/tools/vcan-vm/run-in-vcan-vm; do
		[ -x "$VM" ] && break
	done
fi
VENV=${VENV:-$REPO/.venv}
case $VENV in /*) ;; *) [ -d "$VENV" ] || VENV=$REPO/$VENV ;; esac # .ci/run passes a relative VENV
VENV=$(cd "$VENV" 2>/dev/null && pwd || echo "$VENV")              # absolute: the guest has another cwd
PY=$VENV/bin/python # absolute venv interpreter: no pyenv shim inside the guest
RATE=${RATE:-100}
DURATION=${DURATION:-8}
TRACKING_CORR_MIN=${TRACKING_CORR_MIN:-0.8}
TRACKING_REL_MAX=${TRACKING_REL_MAX:-0.75}
MAX_SEQ_GAPS=${MAX_SEQ_GAPS:--1}
PACED=${PACED:-1}
PACE_TIMEOUT_MS=${PACE_TIMEOUT_MS:-10000} # a guest process stalled >2 s at load ~45 (3 timeouts: FW watchdog tripped)
if [ "$PACED" = 1 ]; then
	FW_WATCHDOG_MS=${FW_WATCHDOG_MS:-} FW_HB_TIMEOUT_S=${FW_HB_TIMEOUT_S:-} SAFETY_MISSING_CYCLES=${SAFETY_MISSING_CYCLES:-}
else
	FW_WATCHDOG_MS=${FW_WATCHDOG_MS:-500} FW_HB_TIMEOUT_S=${FW_HB_TIMEOUT_S:-2.0} SAFETY_MISSING_CYCLES=${SAFETY_MISSING_CYCLES:-$RATE}
fi
VM_TIMEOUT=${VM_TIMEOUT:-2400} # both runs on a loaded host: seen 635 s before the DBC emulator was up
FW_START_TIMEOUT=${FW_START_TIMEOUT:-420}
LOG=${LOG:-0}
DBC=${DBC:-$REPO/device_profiles/anklebot.dbc}
PROFILE_SRC=${PROFILE:-$REPO/device_profiles/anklebot.toml}
PROTOCOLS=${PROTOCOLS:-dbc canopen}
CO_PROFILE=${CANOPEN_PROFILE:-$REPO/device_profiles/anklebot_canopen.toml}
CO_DAEMON_PROFILE=${DAEMON_CANOPEN_PROFILE:-$CO_PROFILE}
has() { case " $PROTOCOLS " in *" $1 "*) return 0 ;; esac; return 1; }

say() { echo "vcan_check: $*"; }
die() {
	echo "vcan_check: FAIL: $*" >&2
	[ -n "${W:-}" ] && echo "vcan_check: artefacts kept in $W" >&2
	exit 1
}
loud() {
	{
		echo "################################################################################"
		echo "## vcan_check: $*"
		echo "################################################################################"
	} >&2
}

# --- host preconditions ------------------------------------------------------------------------
[ -x "$VM" ] || {
	loud "VCAN VM TOOL NOT FOUND at $VM: cannot run the SocketCAN check (not skipped: FAILED)"
	exit 1
}
[ -x "$PY" ] || die "no venv interpreter at $PY (set VENV=)"
if ! command -v candump >/dev/null; then
	say "can-utils missing on the host (the guest runs the host's candump): installing"
	SUDO=
	[ "$(id -u)" = 0 ] || SUDO="sudo -n"
	$SUDO apt-get install -y can-utils >/dev/null 2>&1 ||
		{ $SUDO apt-get update -qq && $SUDO apt-get install -y can-utils >/dev/null; }
	command -v candump >/dev/null || die "candump not available: apt-get install -y can-utils"
fi
[ -f "$DBC" ] || die "no DBC at $DBC"
[ -f "$PROFILE_SRC" ] || die "no profile at $PROFILE_SRC"
for p in $PROTOCOLS; do case $p in dbc | canopen) ;; *) die "PROTOCOLS: unknown $p (dbc, canopen)" ;; esac; done
if has canopen; then [ -f "$CO_PROFILE" ] && [ -f "$CO_DAEMON_PROFILE" ] || die "no CANopen profile at $CO_PROFILE"; fi

W=$(mktemp -d /tmp/anklebot-vcan-check.XXXXXX) # /tmp is shared with the guest
chmod 755 "$W"
trap '[ "${KEEP:-0}" = 1 ] || [ "${FAILED:-1}" = 1 ] || rm -rf "$W"' EXIT
FAILED=1
mkdir -p "$W/logs"

# PACED=0 only: a profile copy with a longer firmware command watchdog (under TCG a Python cycle can
# exceed the real 20 ms in wall time, which would disable the motor and say nothing about CAN
# plumbing). Paced, the watchdog counts ticks that wait for the daemon: the profile's value holds.
PROFILE=$W/profile.toml
if [ -n "$FW_WATCHDOG_MS" ]; then
	sed -E "s/^(watchdog_ms[[:space:]]*=[[:space:]]*)[0-9.]+/\1${FW_WATCHDOG_MS}.0/" "$PROFILE_SRC" >"$PROFILE"
	grep -q "^watchdog_ms *= *${FW_WATCHDOG_MS}" "$PROFILE" || die "could not set watchdog_ms in the profile copy"
else
	cp "$PROFILE_SRC" "$PROFILE"
fi

# daemon_toml ID PROFILE BUS-LINES LOOP-LINES SAFETY-LINES: a daemon config on vcan0 (sim channel vcan1),
# experiment 1 of user 1 at once, Zenoh off, the MCAP log as LOG says.
daemon_toml() {
	cat <<EOF
# generated by .ci/vcan_check.sh
device_id = "$1"
profile = "$2"

[bus]
interface = "socketcan"
channel = "vcan0"
$3

[sim_bus]
enabled = true
interface = "socketcan"
channel = "vcan1"

[loop]
rate_hz = $RATE
$4
# No SCHED_FIFO in the guest: the loop's spin phase (sleep(0)) would starve the SCHED_OTHER emulator
# on the guest's 2 vCPUs. Real-time scheduling is the lab PC's business (doctor, unit file).
realtime_scheduling = false
lock_memory = false

[experiment]
number = 1
user = 1
autostart = true

[zenoh]
enabled = false

$5

[log]
enabled = $([ "$LOG" = 1 ] && echo true || echo false)
dir = "$W/logs"
EOF
}
TCG_SAFETY="# PACED=0: TCG makes the Python loop ~40x slower (a 200 Hz cycle computes ~4.5 ms): overrun/clock-jump/
# missing limits sized for the lab PC would latch a stop within a second: 1 s, the most allowed (paced: defaults).
[safety]
fw_status_timeout_cycles = $RATE
overrun_stop_cycles = $RATE
clock_jump_periods = $RATE"
daemon_toml vcancheck "$PROFILE" \
	"$([ -n "${DAEMON_DBC:-}" ] && echo "dbc = \"$DAEMON_DBC\"  # DAEMON_DBC: another DBC for the daemon only")" \
	"$(if [ "$PACED" = 1 ]; then
		echo 'clock = "firmware"  # a cycle per firmware tick (its LOAD_CELL frame): device time, not wall time'
		echo "sync_timeout_ms = $PACE_TIMEOUT_MS"
	else echo 'clock = "realtime"'; fi)" \
	"$([ -n "$SAFETY_MISSING_CYCLES" ] && printf '%s\nmissing_after_cycles = %s' "$TCG_SAFETY" "$SAFETY_MISSING_CYCLES")" \
	>"$W/daemon.toml"
# The CANopen daemon, paced as the DBC run is: it is the SYNC producer and the devices tick once per SYNC,
# and its "firmware" clock starts each cycle on the force sensor's TPDO (the last frame a SYNC brings), so
# both share device time over vcan0 whatever the guest's speed: the profile's limits and the defaults hold.
daemon_toml vcancheck-canopen "$CO_DAEMON_PROFILE" "" \
	"$(printf 'clock = "firmware"  # a cycle per SYNC answered (the force TPDO): device time\nsync_timeout_ms = %s' \
		"$PACE_TIMEOUT_MS")" "" >"$W/daemon-canopen.toml"

DAEMON_CMD=${DAEMON_CMD:-$VENV/bin/anklebot-hil}
CO_DAEMON_CMD=${CO_DAEMON_CMD:-$VENV/bin/anklebot-hil}
DAEMON_ARGS=${DAEMON_ARGS:-} # extra `anklebot-hil run` options (e.g. to show that a broken daemon fails)
# The emulator's DAEMON_HEARTBEAT timeout (0.35 s) is a constructor keyword, not a CLI option: a shim
# raises it for TCG (the daemon's 10 Hz heartbeat arrives up to ~0.3 s apart there), then runs the CLI.
cat >"$W/fw_tcg.py" <<PYEOF
from firmware_sim.firmware import Firmware
if "$FW_HB_TIMEOUT_S":
    Firmware.__init__.__kwdefaults__["heartbeat_timeout_s"] = float("$FW_HB_TIMEOUT_S" or 0)
from firmware_sim.__main__ import app
app(prog_name="firmware_sim")
PYEOF
FW_CMD=${FW_CMD:-$PY $W/fw_tcg.py}
FW_PACE=
[ "$PACED" = 1 ] && FW_PACE="--paced --pace-timeout-ms $PACE_TIMEOUT_MS"

cat >"$W/guest.sh" <<EOF
#!/bin/bash
# runs inside the vcan VM as root
set -u
cd "$REPO"
t0=\$(date +%s.%N)
ts() { awk -v a=\$t0 -v b=\$(date +%s.%N) 'BEGIN{printf "%.1f", b-a}'; }
# Host-side copies of files written here appear only at the guest's final sync (9p cache=loose):
# progress and the daemon's log therefore also go to this command's stderr, which streams live.
note() { echo "guest: \$* at \$(ts) s" | tee -a "$W/timing.txt" >&2; }
export PYTHONUNBUFFERED=1
[ -e /dev/fd ] || ln -s /proc/self/fd /dev/fd # the guest's fresh devtmpfs lacks it (needed for >(...))
# Frames are dropped SILENTLY when a socket's receive buffer overflows: raise it for every socket.
sysctl -qw net.core.rmem_default=33554432 net.core.rmem_max=67108864 # ~1 KiB per queued CAN frame
ip -details link show vcan0 >"$W/ip-link.txt" 2>&1
# run_pair NAME SUFFIX EMULATOR-COMMAND DAEMON-COMMAND: candump, emulator and daemon of one protocol on
# vcan0 (files: candump\$SUFFIX.log, fw\$SUFFIX.err, daemon\$SUFFIX.err, summary\$SUFFIX.json); the daemon's exit code.
run_pair() {
    local name=\$1 sfx=\$2 fw_cmd=\$3 dm_cmd=\$4 cd fw dm rc
    candump -L vcan0 >"$W/candump\$sfx.log" 2>"$W/candump\$sfx.err" &
    cd=\$!
    bash -c "\$fw_cmd" >"$W/fw\$sfx.out" 2>"$W/fw\$sfx.err" &
    fw=\$!
    note "\$name: emulator pid \$fw started"
    # The daemon starts at once: its imports and model precomputation (20-40x slower under TCG, ~1 min)
    # overlap the emulator's; its firmware handshake (up to 120 s) only begins after them.
    bash -c "\$dm_cmd" >"$W/summary\$sfx.json" 2> >(tee "$W/daemon\$sfx.err" | sed -u "s/^/guest \$name daemon: /" >&2) &
    dm=\$!
    note "\$name: daemon pid \$dm started"
    for _ in \$(seq 1 $((FW_START_TIMEOUT * 10))); do
        grep -q '^firmware_sim:' "$W/fw\$sfx.err" 2>/dev/null && break
        kill -0 \$fw 2>/dev/null || break
        sleep 0.1
    done
    if ! grep -q '^firmware_sim:' "$W/fw\$sfx.err" 2>/dev/null; then
        note "\$name: EMULATOR NOT UP"
        cat "$W/fw\$sfx.err" >&2
        kill -TERM \$fw \$dm \$cd 2>/dev/null; wait
        return 40  # not a daemon exit code (service.py: 0, 2-5)
    fi
    note "\$name: emulator up"
    wait \$dm
    rc=\$?
    note "\$name: daemon exited \$rc"
    if kill -0 \$fw 2>/dev/null; then kill -TERM \$fw; wait \$fw 2>/dev/null; else
        wait \$fw; note "\$name: EMULATOR DIED EARLY (exit \$?)"; [ \$rc = 0 ] && rc=41; fi  # 41: the emulator died
    sleep 0.2
    kill -TERM \$cd 2>/dev/null; wait \$cd 2>/dev/null
    return \$rc
}
RC=0
if [ "$(has dbc && echo 1)" = 1 ]; then
    run_pair dbc "" "$FW_CMD --interface socketcan --channel vcan0 --sim-interface socketcan --sim-channel vcan1 \
--profile '$PROFILE' --user 1 --rate $RATE $FW_PACE" \
        "$DAEMON_CMD run --config '$W/daemon.toml' --duration $DURATION --json $DAEMON_ARGS"
    RC=\$?
fi
if [ \$RC = 0 ] && [ "$(has canopen && echo 1)" = 1 ]; then
    # --sync-wait-ms: the devices never free-run (a stalled guest daemon is not a lost master here)
    run_pair canopen -canopen "$PY -m firmware_sim --protocol canopen --interface socketcan --channel vcan0 \
--sim-interface socketcan --sim-channel vcan1 --profile '$CO_PROFILE' --user 1 --rate $RATE --sync-wait-ms 600000" \
        "$CO_DAEMON_CMD run --config '$W/daemon-canopen.toml' --duration $DURATION --json"
    RC=\$?
fi
ip -statistics -details link show vcan0 >>"$W/ip-link.txt" 2>&1
note "done"
exit \$RC
EOF

# Byte-compile the checkout on the host (a second): under TCG, compiling the package's sources at
# import would cost each guest process ~20-40x that (the environment sets PYTHONDONTWRITEBYTECODE, and
# the editable install imports from the checkout; site-packages was compiled by pip).
"$PY" -m compileall -q "$REPO/anklebot_hil" "$REPO/firmware_sim" >/dev/null || say "compileall failed (not fatal)"
say "work dir $W; booting the vcan VM (TCG: slow) ..."
start=$(date +%s)
"$VM" --timeout "$VM_TIMEOUT" --vcan vcan0,vcan1 --cwd "$REPO" -- bash "$W/guest.sh"
rc=$?
say "VM run took $(($(date +%s) - start)) s, guest exit code $rc"

show_logs() {
	for f in daemon.err fw.err candump.err daemon-canopen.err fw-canopen.err candump-canopen.err; do
		[ -s "$W/$f" ] && {
			echo "---- $f (tail) ----"
			tail -n 30 "$W/$f"
		}
	done >&2
}

case $rc in
0) ;;
125)
	loud "THE VCAN VM FAILED TO START OR DIED (exit 125): NO SocketCAN CHECK WAS RUN. See the console tail above."
	FAILED=0 # nothing to keep: the guest never ran
	exit 125
	;;
40)
	show_logs
	loud "THE EMULATOR DID NOT START IN THE GUEST within ${FW_START_TIMEOUT} s (exit 40): NO SocketCAN CHECK WAS RUN (host too slow? raise FW_START_TIMEOUT)"
	exit 40
	;;
124)
	say "(host copies of the guest's files may be stale after a timeout: see the live 'guest' lines above)"
	show_logs
	loud "VCAN VM TIMED OUT after ${VM_TIMEOUT} s (exit 124)"
	exit 124
	;;
*)
	show_logs
	die "daemon/emulator run failed in the VM (exit $rc)"
	;;
esac

# --- assertions (each protocol's run) -----------------------------------------------------------
check_summary() { # check_summary SUMMARY-JSON NAME: the daemon followed theta_ref, no stop, no lost frames
	[ -s "$1" ] || {
		show_logs
		die "$2: daemon printed no JSON summary"
	}
	say "$2 run:"
	"$PY" - "$1" "$TRACKING_CORR_MIN" "$TRACKING_REL_MAX" "$MAX_SEQ_GAPS" <<'PYEOF' || {
import json, math, sys

path, corr_min, rel_max, max_gaps = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
text = open(path).read()
start = text.find("{")
s = json.loads(text[start:]) if start >= 0 else {}
bad = []

tracking = s.get("tracking_rms_rad") or {}
if not tracking:
    bad.append("no tracking_rms_rad in the summary")
for mode, v in tracking.items():
    rms, rel, corr = v.get("rms_error_rad"), v.get("relative_error"), v.get("correlation")
    ok = corr is not None and math.isfinite(corr) and corr >= corr_min and rel is not None and rel <= rel_max
    print(f"vcan_check:   tracking {mode}: rms {rms:.4f} rad, relative {rel:.3f}, correlation {corr}"
          + ("" if ok else f"  (want correlation >= {corr_min}, relative <= {rel_max})"))
    if not ok:
        bad.append(f"the ankle does not follow theta_ref in {mode}")
latched = (s.get("safety") or {}).get("latched_now") or []
print(f"vcan_check:   safety flags seen {(s.get('safety') or {}).get('flags_seen')}, latched {latched}")
if latched:
    bad.append(f"stop-level flags latched: {latched}")

frames = s.get("frames") or {}
print("vcan_check:   frames " + ", ".join(f"{k}={frames.get(k)}" for k in ("sent", "received", "dropped", "malformed", "dropped_before_loop")))
# dropped = lost while the loop ran; dropped_before_loop = lost in the start-up backlog (the firmware
# sends from boot, the daemon drains at loop start; a slow guest can overflow a socket buffer then)
for key in ("dropped", "malformed"):
    if frames.get(key) != 0:
        bad.append(f"frames.{key} = {frames.get(key)!r} (want 0)")
if not frames.get("received") or not frames.get("sent"):
    bad.append("no frames sent/received")
gaps = s.get("seq_gaps", frames.get("seq_gaps", 0))
total_gaps = sum(gaps.values()) if isinstance(gaps, dict) else int(gaps or 0)
print(f"vcan_check:   seq_gaps {gaps}")
if max_gaps >= 0 and total_gaps > max_gaps:
    bad.append(f"seq_gaps {total_gaps} > {max_gaps}")
for b in bad:
    print(f"vcan_check: FAIL: {b}", file=sys.stderr)
sys.exit(1 if bad else 0)
PYEOF
		show_logs
		die "$2: summary assertions failed ($1)"
	}
}

if has dbc; then
	check_summary "$W/summary.json" dbc
	lines=$(wc -l <"$W/candump.log")
	[ "$lines" -gt 0 ] || die "candump recorded nothing on vcan0"
	"$PY" -m cantools decode -s "$DBC" <"$W/candump.log" >"$W/decoded.txt" 2>"$W/decode.err" ||
		die "cantools decode failed: $(tail -n 5 "$W/decode.err")"
	decoded=$(grep -c ' :: [A-Z_0-9]*(' "$W/decoded.txt")
	unknown=$(grep -c 'Unknown frame id' "$W/decoded.txt")
	total=$(grep -c ' :: ' "$W/decoded.txt")
	failed=$((total - decoded - unknown)) # cantools prints the DecodeError text after ' :: '

	say "candump: $lines frames on vcan0, cantools decoded $decoded, unknown id $unknown, undecodable $failed"
	say "messages: $(grep -o ' :: [A-Z_0-9]*(' "$W/decoded.txt" | sort | uniq -c | awk '{printf "%s %s  ", $3, $1}' | tr -d '(')"
	[ "$unknown" = 0 ] || die "frames with ids unknown to the DBC on the bus"
	[ "$failed" = 0 ] || die "frames the DBC cannot decode"
	for msg in ENCODER MOTOR_CURRENT LOAD_CELL MOTOR_CMD; do
		grep -q " :: $msg(" "$W/decoded.txt" || die "no $msg frame in the candump log"
	done
fi

if has canopen; then
	check_summary "$W/summary-canopen.json" canopen
	[ -s "$W/candump-canopen.log" ] || die "candump recorded nothing on vcan0 (CANopen run)"
	# independent of the daemon's codecs: the canopen package's PDO maps of the emulator's EDS
	"$PY" "$REPO/.ci/canopen_candump.py" "$W/candump-canopen.log" "$CO_PROFILE" "$W/summary-canopen.json" ||
		die "the CANopen candump does not account for every frame / match the daemon's counters"
fi

FAILED=0
say "OK: daemon and emulator on a real SocketCAN vcan0 ($RATE Hz, ${DURATION} s; $PROTOCOLS)"
