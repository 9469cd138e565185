"""Benchmark subscriber for the ROS 2 measure, one process, several keys:
native `<p>/data` keys (JSON) and rmw_zenoh keys (CDR) alike.

    python benchmarks/_ros2_subscriber.py --sub PORT=KEY [--sub PORT=KEY ...]

One client-mode session per port (a client talks to one endpoint only) to
tcp/127.0.0.1:PORT, multicast scouting off. Prints
"ready" once subscribed, then answers line commands on stdin: `count`
(samples per key, as a JSON list), `dump` (one JSON line with what was
recorded, and starts over), `quit` (or EOF, or SIGTERM).

Per sample, in the Zenoh callback: CLOCK_MONOTONIC ns at entry, and
- JSON: the frame's sequence number in `response_time` (`seq`), the
  attachment's `seq` (`aseq`: the bridge's count of McuData frames) and `rx_ns`;
- CDR (a header-first message such as nav_msgs/Odometry): the attachment's
  sequence number (`aseq`, i64 LE at 0: the same count) and header.stamp
  (`rx_ns`: the bridge's receive time).
"""

from __future__ import annotations

import argparse
import json
import signal
import struct
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

STAMP = struct.Struct("<iI")  # builtin_interfaces/Time right after the CDR header


def _exit(*_):
    raise SystemExit(0)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sub", action="append", required=True, metavar="PORT=KEY")
    args = ap.parse_args()
    pairs = [(int(p), k) for p, _, k in (x.partition("=") for x in args.sub)]

    import zenoh

    from mcu_bridge.common.session import zenoh_config

    lock = threading.Lock()
    keys = [k for _, k in pairs]
    rec = {k: {"mono": [], "seq": [], "aseq": [], "rx_ns": []} for k in keys}
    mono = time.monotonic_ns

    def handler(k: str):
        r = rec[k]

        def on_sample(sample) -> None:
            t = mono()
            b = sample.payload.to_bytes()
            a = sample.attachment.to_bytes() if sample.attachment is not None else b""
            if b[:1] == b"{":
                seq = int(b[17 : b.index(b",", 17)])
                aseq = int(a[7 : a.index(b",")]) if a else -1  # {"seq":N,"rx_ns":T}
                rx = int(a[a.rindex(b":") + 1 : -1]) if a else -1
            else:
                seq = -1
                aseq = int.from_bytes(a[:8], "little", signed=True) if len(a) >= 8 else -1
                sec, nsec = STAMP.unpack_from(b, 4)
                rx = sec * 1_000_000_000 + nsec
            with lock:
                r["mono"].append(t)
                r["seq"].append(seq)
                r["aseq"].append(aseq)
                r["rx_ns"].append(rx)

        return on_sample

    sessions = {}
    for port in dict.fromkeys(p for p, _ in pairs):
        ep = [f"tcp/127.0.0.1:{port}"]
        sessions[port] = zenoh.open(zenoh_config(mode="client", connect=ep, listen=[], multicast_scouting=False))
    subs = [sessions[p].declare_subscriber(k, handler(k)) for p, k in pairs]
    signal.signal(signal.SIGTERM, _exit)
    print("ready", flush=True)
    try:
        for line in sys.stdin:
            cmd = line.strip()
            if cmd == "count":
                with lock:
                    print(json.dumps([len(rec[k]["mono"]) for k in keys]), flush=True)
            elif cmd == "dump":
                with lock:
                    out = {k: dict(v) for k, v in rec.items()}
                    for v in rec.values():
                        v.update(mono=[], seq=[], aseq=[], rx_ns=[])
                print(json.dumps(out, separators=(",", ":")), flush=True)
            elif cmd == "quit":
                break
    except SystemExit:
        pass
    finally:
        for s in subs:
            s.undeclare()
        for session in sessions.values():
            session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
