"""A plain outside observer of a running system (what a trackside laptop with stock Zenoh tools is):
`python tests/observer_client.py ENDPOINT OUT.json [PASSWORD_FILE]`.

Zenoh's default configuration, as `zenoh.Config()` gives it, with only the mode (client), the
endpoint and multicast scouting off (this machine's rule: nothing leaves the loopback) set. It
connects as soon as the router listens (retrying until then), subscribes `drift/amg/**` and counts
what it receives: the sequence numbers of ins/state, control/command and vehicle/feedback, and,
per CAN frame id, the frames and the alive counters they skip (a frame the observer missed shows
as a gap of its E2E counter). On SIGTERM it writes the counts as JSON and exits. With a
PASSWORD_FILE (a secure router, `up --sim --secure`) it authenticates as the trackside: Zenoh's
`transport/auth/usrpwd` with user "trackside" and that password.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time

import msgspec
import zenoh

SEQ_KEYS = ("ins/state", "control/command", "vehicle/feedback")


class _Seq(msgspec.Struct):
    seq: int = 0


class _Frame(msgspec.Struct):
    arbitration_id: int = 0
    data: bytes = b""


def main() -> int:
    endpoint, out = sys.argv[1], sys.argv[2]
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if len(sys.argv) > 3:
        password = open(sys.argv[3]).read().strip()
        cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": "trackside", "password": password}))
    session = None
    t_start = time.monotonic()
    while session is None and not stop.is_set():
        try:
            session = zenoh.open(cfg)
        except Exception:
            time.sleep(0.05)
    if session is None:
        return 1
    seqs: dict[str, list[int]] = {k: [] for k in SEQ_KEYS}
    frames: dict[int, list[int]] = {}
    lock = threading.Lock()
    dec_seq = msgspec.msgpack.Decoder(_Seq)
    dec_frame = msgspec.msgpack.Decoder(_Frame)
    joined = {"t": None}

    def cb(sample) -> None:
        key = str(sample.key_expr).split("/", 2)[2]
        payload = sample.payload.to_bytes()
        with lock:
            if joined["t"] is None:
                joined["t"] = time.monotonic() - t_start
            if key in seqs:
                seqs[key].append(dec_seq.decode(payload).seq)
            elif key.startswith("can/"):
                f = dec_frame.decode(payload)
                if len(f.data) >= 2:
                    frames.setdefault(f.arbitration_id, []).append(f.data[1] & 0x0F)

    session.declare_subscriber("drift/amg/**", cb)
    print("observer: connected", flush=True)
    while not stop.wait(0.1):
        pass
    with lock:
        res = {"first_message_after_s": joined["t"], "seq": {}, "can": {}}
        for k, v in seqs.items():
            u = sorted(set(v))
            res["seq"][k] = {"received": len(u), "first": u[0] if u else None, "last": u[-1] if u else None,
                             "duplicates": len(v) - len(u)}
        for fid, counters in frames.items():
            missed = sum((b - a) % 16 - 1 for a, b in zip(counters, counters[1:]) if (b - a) % 16 != 1)
            res["can"][str(fid)] = {"received": len(counters), "missed": missed}
    with open(out, "w") as fh:
        json.dump(res, fh, indent=2)
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
