#!/usr/bin/env bash
# Negative check of .ci/vcan_check.sh: a broken daemon must make the SocketCAN step FAIL.
#   ignore-encoder  the daemon drops every ENCODER frame (DbcHardware._on_encoder is a no-op)
#   send-nothing    the daemon never puts a frame on the bus (DbcHardware._send is a no-op)
#   wrong-dbc       the daemon runs with a DBC whose MOTOR_CMD has another frame id ([bus].dbc)
#   canopen-mapping the CANopen daemon's drive EDS maps TPDO1 as statusword, torque, position where the
#                   drive sends statusword, position, torque (PROTOCOLS=canopen): it must refuse to start
#                   with its one-line error, and that line must be in the check's output
# Each case boots the vcan VM once (TCG: minutes). Passes only if every case makes vcan_check.sh exit 1
# (its assertions failed, or the broken daemon itself exited non-zero in the guest); a VM or emulator that
# did not run (exit 124/125/40) or a check that passed is a FAILURE here: it would show nothing.
# usage: .ci/vcan_negative.sh [CASE...]      (default: all four; VENV as for vcan_check.sh)
set -uo pipefail
REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
VENV=${VENV:-$REPO/.venv}
case $VENV in /*) ;; *) VENV=$REPO/$VENV ;; esac
PY=$VENV/bin/python
CASES=("$@")
[ ${#CASES[@]} -gt 0 ] || CASES=(ignore-encoder send-nothing wrong-dbc canopen-mapping)
N=$(mktemp -d /tmp/anklebot-vcan-negative.XXXXXX) # /tmp is shared with the guest
chmod 755 "$N"
trap 'rm -rf "$N"' EXIT

shim() { # shim NAME PYTHON-PATCH: an `anklebot-hil` that runs the real CLI with one patch applied
	cat >"$N/$1.py" <<PYEOF
from anklebot_hil.device.dbc_hardware import DbcHardware
$2
from anklebot_hil.app.cli import main
main()
PYEOF
	echo "$PY $N/$1.py"
}
sed -E 's/^(BO_ )[0-9]+( MOTOR_CMD:)/\11900\2/' "$REPO/device_profiles/anklebot.dbc" >"$N/wrong.dbc"
grep -q '^BO_ 1900 MOTOR_CMD:' "$N/wrong.dbc" || { echo "vcan_negative: could not make the wrong DBC" >&2; exit 2; }
# the CANopen profile with a drive EDS beside it (found before the packaged one) whose TPDO1 entries 2 and
# 3 are swapped: a valid mapping, not the drive's
mkdir -p "$N/co" && cp "$REPO/device_profiles/anklebot_canopen.toml" "$N/co/"
"$PY" - "$REPO/device_profiles/anklebot_drive.eds" "$N/co/anklebot_drive.eds" <<'PYEOF' || exit 2
import re, sys
eds = open(sys.argv[1]).read()
for sec, value in {"1A00sub2": "0x60770010", "1A00sub3": "0x60640020"}.items():
    eds, n = re.subn(rf"(\[{sec}\][^\[]*?DefaultValue=)0x[0-9A-Fa-f]+", rf"\g<1>{value}", eds)
    assert n == 1, sec
open(sys.argv[2], "w").write(eds)
PYEOF

bad=0
for c in "${CASES[@]}"; do
	case $c in
	ignore-encoder) env=(DAEMON_CMD="$(shim "$c" 'DbcHardware._on_encoder = lambda self, s: None')") ;;
	send-nothing) env=(DAEMON_CMD="$(shim "$c" 'DbcHardware._send = lambda self, *a: True')") ;;
	wrong-dbc) env=(DAEMON_DBC="$N/wrong.dbc") ;;
	canopen-mapping) env=(PROTOCOLS=canopen DAEMON_CANOPEN_PROFILE="$N/co/anklebot_canopen.toml") ;;
	*) echo "vcan_negative: unknown case $c" >&2; exit 2 ;;
	esac
	echo "== vcan_negative: $c (expect the SocketCAN check to FAIL)"
	t=$SECONDS
	env "${env[@]}" VENV="$VENV" NO_RETRY=1 bash "$REPO/.ci/vcan_check.sh" >"$N/$c.log" 2>&1
	rc=$?
	grep -E 'vcan_check: (FAIL|  )|VM run took|refusing to start' "$N/$c.log" | sed "s/^/   $c: /"
	want= # the broken daemon's own one-line error, which the check must show
	[ "$c" = canopen-mapping ] && want='refusing to start: canopen start-up: node 1 PDO mapping 0x1A00 sub 2: expected 0x60770010'
	if [ $rc = 1 ] && [ -n "$want" ] && ! grep -qF "$want" "$N/$c.log"; then
		echo "== vcan_negative: $c: WRONG: the check failed, but not with the daemon's error: $want" >&2
		tail -n 40 "$N/$c.log" >&2
		bad=1
	elif [ $rc = 1 ]; then
		echo "== vcan_negative: $c: the check failed as it must (exit 1, $((SECONDS - t)) s)"
	else
		echo "== vcan_negative: $c: WRONG: the check exited $rc (want 1: assertions failed); log:" >&2
		tail -n 40 "$N/$c.log" >&2
		bad=1
	fi
done
[ $bad = 0 ] && echo "vcan_negative: OK: every broken daemon failed the SocketCAN check (${CASES[*]})"
exit $bad
