"""Decode a ``candump -L`` log of the CANopen robot by an independent path, and check it against the
daemon's summary (.ci/vcan_check.sh, CANopen run).

Independent of the daemon's codecs: the PDO maps are the ``canopen`` package's own (``RemoteNode`` of each
EDS, ``tpdo``/``rpdo`` read from the object dictionary), the payloads decoded by its ``PdoMap``. Every
frame must be one of SYNC, NMT, EMCY, SDO request/answer, heartbeat/boot-up or a PDO of the EDS mapping
with exactly its length; the counts are printed and checked against the daemon's frame counters.

usage: python .ci/canopen_candump.py CANDUMP_LOG PROFILE_TOML SUMMARY_JSON   (exit 1 and one line a
failure when a check fails)
"""

from __future__ import annotations

import json
import re
import sys
from collections import Counter
from pathlib import Path

import canopen

from anklebot_hil.device.canopen_profile import eds_file, load_canopen_profile

LINE = re.compile(r"^\((?P<t>[\d.]+)\)\s+\S+\s+(?P<id>[0-9A-Fa-f]{3,8})#(?P<data>[0-9A-Fa-f]*)$")
SW_OPERATION_ENABLED = 0x27  # statusword & 0x6F (CiA 402)


def parse(path: Path) -> list[tuple[int, bytes]]:
    """``(COB-ID, data)`` of each frame; a line that is no classic data frame raises ValueError."""
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        m = LINE.match(line.strip())
        if m is None:
            raise ValueError(f"{path}:{n}: not a candump -L data frame: {line!r}")
        out.append((int(m["id"], 16), bytes.fromhex(m["data"])))
    return out


def pdo_maps(node: canopen.RemoteNode, which: str) -> dict[int, canopen.pdo.PdoMap]:
    """The enabled PDO maps of ``node.tpdo`` / ``node.rpdo`` by COB-ID, read from its EDS."""
    pdos = getattr(node, which)
    pdos.read(from_od=True)
    return {m.cob_id: m for m in pdos.map.values() if m.enabled}


def check(log: Path, profile: Path, summary_path: Path) -> list[str]:
    """Classify and decode every frame, print the counts; the failures, one line each."""
    _, co = load_canopen_profile(profile)
    network = canopen.Network()  # never connected: the maps only decode
    nodes = {}
    for name, cfg in (("drive", co.drive), ("force", co.force_sensor)):
        node = canopen.RemoteNode(cfg.node_id, str(eds_file(cfg, profile)))
        network.add_node(node)
        nodes[name] = node
    ids = {n.id: name for name, n in nodes.items()}
    pdos: dict[int, tuple[str, canopen.pdo.PdoMap]] = {}
    for name, node in nodes.items():
        pdos |= {c: (f"{name}_tpdo", m) for c, m in pdo_maps(node, "tpdo").items()}
        pdos |= {c: (f"{name}_rpdo", m) for c, m in pdo_maps(node, "rpdo").items()}
    counts: Counter[str] = Counter()
    bad: list[str] = []
    master = ("nmt", "sync", "sdo_request") + tuple(n for n, _ in pdos.values() if n.endswith("_rpdo"))
    op_enabled = torque_cmds = 0
    force_range = co.force_sensor.newton_per_count
    max_force = 0.0
    for cid, data in parse(log):
        if cid in pdos:
            kind, m = pdos[cid]
            size = sum(v.length for v in m) // 8
            if len(data) != size:
                bad.append(f"{kind} 0x{cid:03X}: {len(data)} bytes, the EDS mapping has {size}")
                continue
            m.on_message(cid, data, 0.0)
            values = {(v.index, v.subindex): v.raw for v in m}
            if kind == "drive_tpdo" and values[0x6041, 0] & 0x6F == SW_OPERATION_ENABLED:
                op_enabled += 1
            elif kind == "drive_rpdo" and values[0x6071, 0]:
                torque_cmds += 1
            elif kind == "force_tpdo":
                max_force = max(max_force, abs(values[0x6130, 1]) * force_range)
        elif cid == 0x000:
            kind = "nmt"
        elif cid == 0x080:
            kind = "sync"
        elif 0x081 <= cid <= 0x0FF and cid - 0x80 in ids:
            kind = "emcy"
            code = int.from_bytes(data[:2], "little") if len(data) >= 2 else -1
            if code:  # 0 = error reset; anything else is a fault in what must be a clean run
                bad.append(f"EMCY of node {cid - 0x80} ({ids[cid - 0x80]}): error code 0x{code:04X}")
        elif cid - 0x600 in ids:
            kind = "sdo_request"
        elif cid - 0x580 in ids:
            kind = "sdo_answer"
        elif cid - 0x700 in ids:
            kind = "bootup" if data[:1] == b"\x00" else "heartbeat"
        else:
            bad.append(f"frame 0x{cid:03X}#{data.hex()} is none of SYNC/NMT/EMCY/SDO/heartbeat/EDS PDO")
            continue
        counts[kind] += 1
    total = sum(counts.values())
    print(
        "canopen_candump: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) + f"; {total} frames"
    )
    print(
        f"canopen_candump: drive TPDOs in OPERATION ENABLED {op_enabled}, RPDOs with a torque {torque_cmds}, "
        f"largest force {max_force:.2f} N"
    )
    s = json.loads(summary_path.read_text()[summary_path.read_text().find("{") :])
    frames = s.get("frames") or {}
    sent = sum(counts[k] for k in master)
    syncs = counts["sync"]
    print(
        f"canopen_candump: daemon sent {frames.get('sent')} (candump: {sent} from the master), "
        f"received {frames.get('received')} (candump: {total - sent} from the nodes)"
    )
    if frames.get("sent") != sent:
        bad.append(f"the daemon counted {frames.get('sent')} frames sent, the bus carried {sent} from it")
    if not 0 < (frames.get("received") or 0) <= total - sent:
        bad.append(f"the daemon counted {frames.get('received')} received of {total - sent} node frames")
    if frames.get("unknown_id"):
        bad.append(f"the daemon counted {frames.get('unknown_id')} frames of unknown id")
    for kind in ("drive_rpdo", "drive_tpdo", "force_tpdo"):
        n = counts[kind]  # one RPDO before every SYNC; each node's TPDO answers it (the last may be cut off)
        if not syncs - (0 if kind == "drive_rpdo" else 1) <= n <= syncs:
            bad.append(f"{n} {kind} frames for {syncs} SYNCs")
    if syncs < 10:
        bad.append(f"only {syncs} SYNC frames")
    if counts["bootup"] < 2 or counts["heartbeat"] == 0:
        bad.append(f"boot-ups {counts['bootup']}, heartbeats {counts['heartbeat']} (want both nodes')")
    if not op_enabled or not torque_cmds:
        bad.append("the drive never reported OPERATION ENABLED with a torque commanded")
    return bad


def main(argv: list[str]) -> int:
    if len(argv) != 3:
        print(__doc__.strip().splitlines()[-2], file=sys.stderr)
        return 2
    bad = check(Path(argv[0]), Path(argv[1]), Path(argv[2]))
    for b in bad:
        print(f"vcan_check: FAIL: candump (CANopen): {b}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
