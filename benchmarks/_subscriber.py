"""Benchmark subscriber, one process: records every sample's arrival.

    python benchmarks/_subscriber.py --connect PORT [--connect PORT...] --key KEY

Client-mode session to tcp/127.0.0.1:PORT, multicast scouting off. Prints
"ready" once subscribed, then answers line commands on stdin:

  count  -> "<samples> <distinct keys>" since the last dump
  dump   -> one JSON line with what was recorded, and starts over; its
            "since_ns" and "until_ns" (CLOCK_MONOTONIC) bound what it holds
  quit   -> exits (so does EOF on stdin, and SIGTERM)

Per sample it records, in the Zenoh callback: CLOCK_MONOTONIC ns at entry
(system-wide on Linux, so comparable with the sender's stamps), the
sequence number in the payload's `response_time`, the key, and
time.time_ns() minus the attachment's `rx_ns` (for the bridge: serial read
-> here; for the bare publisher: put -> here), and the attachment's `seq`
(the sender's per-key count: gaps in it are samples lost on the way;
`dump` also gives {key: samples skipped} since the last dump, as "gaps").
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _exit(*_):
    raise SystemExit(0)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", type=int, action="append", required=True)
    ap.add_argument("--key", required=True)
    ap.add_argument("--by-key", action="store_true", help="also record each sample's key (dump: \"key\")")
    args = ap.parse_args()

    import zenoh

    from mcu_bridge.common.session import zenoh_config

    lock = threading.Lock()
    rec = {"seq": [], "mono": [], "from_rx": [], "keys": {}}
    if args.by_key:
        rec["key"] = []
    last_seq: dict[str, int] = {}  # per key, the attachment seq last seen
    gaps: dict[str, int] = {}  # per key, seq numbers skipped since the last dump
    mono = time.monotonic_ns
    wall = time.time_ns
    since = [mono()]  # when what rec holds began: the start, then the last dump

    def on_sample(sample) -> None:
        t = mono()
        w = wall()
        b = sample.payload.to_bytes()
        try:
            seq = int(b[17 : b.index(b",", 17)]) if b.startswith(b'{"response_time":') else -1
        except ValueError:
            seq = -1
        att = sample.attachment
        from_rx = -1
        att_seq = -1
        if att is not None:
            a = att.to_bytes()
            try:
                from_rx = w - int(a[a.rindex(b":") + 1 : -1])
                if a.startswith(b'{"seq":'):
                    att_seq = int(a[7 : a.index(b",")])
            except ValueError:
                pass
        key = str(sample.key_expr)
        with lock:
            rec["seq"].append(seq)
            rec["mono"].append(t)
            rec["from_rx"].append(from_rx)
            keys = rec["keys"]
            keys[key] = keys.get(key, 0) + 1
            if args.by_key:
                rec["key"].append(key)
            if att_seq >= 0:
                prev = last_seq.get(key)
                if prev is not None and att_seq > prev + 1:
                    gaps[key] = gaps.get(key, 0) + att_seq - prev - 1
                last_seq[key] = att_seq

    eps = [f"tcp/127.0.0.1:{p}" for p in args.connect]
    session = zenoh.open(zenoh_config(mode="client", connect=eps, listen=[], multicast_scouting=False))
    sub = session.declare_subscriber(args.key, on_sample)
    signal.signal(signal.SIGTERM, _exit)
    print("ready", flush=True)
    try:
        for line in sys.stdin:
            cmd = line.strip()
            if cmd == "count":
                with lock:
                    print(len(rec["seq"]), len(rec["keys"]), flush=True)
            elif cmd == "dump":
                with lock:
                    now = mono()
                    out = dict(rec)
                    out["gaps"] = dict(gaps)
                    out["since_ns"], out["until_ns"] = since[0], now
                    since[0] = now
                    gaps.clear()
                    rec.update(seq=[], mono=[], from_rx=[], keys={})
                    if args.by_key:
                        rec["key"] = []
                print(json.dumps(out, separators=(",", ":")), flush=True)
            elif cmd == "quit":
                break
    except SystemExit:
        pass
    finally:
        sub.undeclare()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
