"""A second process on the daemon's Zenoh endpoint (tests): connects as one role, sends commands,
prints one JSON object with what it saw.

    python tests/helpers/cmdpeer.py '{"connect": "tcp/127.0.0.1:P", "device": "sec", "role": "observer",
                              "creds": DIR, "tls": {...}?, "send": [[verb, args], ...],
                              "flood": {"verb", "args" | "args_i", "rate", "n", "timeout",
                                        "zids": "own" | "random", "sessions": k}?, "user": NAME?}'

``role``: "operator" / "observer" (usrpwd from ``creds``), "usrpwd" (the ``usrpwd`` dict
``{"user", "password"}``), "none" (no credentials), "wrong" (a wrong password), "tls" (the ``tls``
dict is the client's transport/link/tls section). ``user``: the sender named in the command keys
(default "operator"). ``args_i``: per-command arguments, ``{i}`` -> the command's index, ``{v}`` ->
``1 + i/100``. ``zids: "random"``: each flood command's attachment claims a fresh random Zenoh id.
``sessions: k``: the flood goes out over ``k`` sessions of the same role, command ``i`` on session
``i % k`` with that session's own Zenoh id.
"""

from __future__ import annotations

import secrets
import sys
import threading
import time
from pathlib import Path

import orjson
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from anklebot_hil.io.security.credentials import role_zenoh_config  # noqa: E402
from anklebot_hil.io.streaming.command_server import send_command  # noqa: E402
from anklebot_hil.io.streaming.keys import Keys  # noqa: E402

_OFF = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def config(spec: dict) -> zenoh.Config:
    role, ep = spec["role"], spec["connect"]
    if role in ("operator", "observer"):
        return role_zenoh_config(role, ep, spec["creds"])
    cfg: dict = {"mode": "client", "connect": {"endpoints": [ep]}, "scouting": _OFF}
    if role == "usrpwd":
        cfg["transport"] = {"auth": {"usrpwd": spec["usrpwd"]}}
    if role == "wrong":
        cfg["transport"] = {"auth": {"usrpwd": {"user": "operator", "password": "not-the-password"}}}
    if role == "tls":
        cfg["transport"] = {"link": {"tls": spec["tls"]}}
    return zenoh.Config.from_json5(orjson.dumps(cfg).decode())


def flood(sessions: list[zenoh.Session], spec: dict, device: str, user: str) -> dict:
    """``n`` commands at ``rate``/s, each with its own timeout; replies collected by callbacks."""
    f = spec
    key = Keys(device).cmd(f["verb"], user)
    lock = threading.Lock()
    sent: list[float] = []
    replies: dict[int, tuple[float, dict]] = {}
    done = threading.Semaphore(0)
    zids = [str(s.zid()) for s in sessions]

    def on_reply(i: int):  # noqa: ANN202
        def cb(r: zenoh.Reply) -> None:
            body = r.ok.payload.to_bytes() if r.ok is not None else r.err.payload.to_bytes()
            try:
                rep = orjson.loads(body)
            except orjson.JSONDecodeError:  # Zenoh's own error reply, e.g. "Timeout"
                rep = {"ok": False, "error": f"zenoh: {body.decode('utf-8', 'replace')}"}
            with lock:
                replies.setdefault(i, (time.monotonic(), rep))

        return cb

    def on_done() -> None:
        done.release()

    period = 1.0 / f["rate"]
    t_next = time.monotonic()
    for i in range(f["n"]):
        if "args_i" in f:
            args = orjson.loads(f["args_i"].replace("{i}", str(i)).replace("{v}", f"{1 + i / 100:.2f}"))
        else:
            args = f.get("args", {})
        now = time.monotonic()
        if t_next > now:
            time.sleep(t_next - now)
        t_next += period
        sent.append(time.monotonic())
        session = sessions[i % len(sessions)]
        claim = secrets.token_hex(16) if f.get("zids") == "random" else zids[i % len(sessions)]
        att = {"zid": claim, "timeout_s": f["timeout"], "deadline_unix_s": time.time() + f["timeout"]}
        session.get(
            key,
            handler=zenoh.handlers.Callback(on_reply(i), on_done),
            payload=orjson.dumps(args),
            attachment=orjson.dumps(att),
            timeout=f["timeout"],
        )
    end = time.monotonic() + f["timeout"] + 10  # one deadline for all, not one per query
    for _ in range(f["n"]):
        if not done.acquire(timeout=max(0.0, end - time.monotonic())):
            break
    with lock:
        return {
            "sent_t": sent,
            "replies": {str(i): {"t": t, "reply": rep} for i, (t, rep) in replies.items()},
        }


def main() -> None:
    spec = orjson.loads(sys.argv[1])
    out: dict = {"role": spec["role"]}
    try:
        session = zenoh.open(config(spec))
    except zenoh.ZError as exc:
        out["open_error"] = str(exc)
        print(orjson.dumps(out).decode(), flush=True)
        return
    out["zid"] = str(session.zid())
    time.sleep(spec.get("settle_s", 0.3))  # let declarations (queryables) propagate
    try:
        st = list(session.get(Keys(spec["device"]).status, timeout=2.0))
        out["status_replies"] = len([r for r in st if r.ok is not None])
        user = spec.get("user", "operator")
        timeout = spec.get("timeout", 2.0)
        out["sent"] = [
            [verb, send_command(session, spec["device"], verb, args, timeout_s=timeout, user=user)]
            for verb, args in spec.get("send", [])
        ]
        if "flood" in spec:
            more = [zenoh.open(config(spec)) for _ in range(spec["flood"].get("sessions", 1) - 1)]
            time.sleep(spec.get("settle_s", 0.3) if more else 0.0)
            try:
                out["flood"] = flood([session, *more], spec["flood"], spec["device"], user)
            finally:
                for s in more:
                    s.close()
    finally:
        session.close()
    print(orjson.dumps(out).decode(), flush=True)


if __name__ == "__main__":
    main()
