"""The baselines: bare Zenoh, no bridge in between. One process.

    python benchmarks/_bare.py pub --listen PORT --key KEY         (peer, line commands)
    python benchmarks/_bare.py pub --connect PORT --key KEY --free-run HZ   (client, until SIGTERM)
    python benchmarks/_bare.py queryable --listen PORT --key KEY [--pty PATH [--loop]]
    python benchmarks/_bare.py ptypub --listen PORT --key KEY --pty PATH
    python benchmarks/_bare.py relay --listen PORT --key KEY --pty PATH

`pub` publishes exactly what the bridge publishes for a McuData frame:
the same JSON payload (the same 256 template frames, `response_time`
carrying the sequence number), APPLICATION_JSON, congestion control DROP,
and an attachment `{"seq":N,"rx_ns":T}` with T = time.time_ns() at the put.
Line commands on stdin (each answered with one line):

  warm               -> one put (sequence 4294967295), "ok"
  run FIRST N RATE [START] -> N puts paced at RATE/s against absolute
                        deadlines (from START, CLOCK_MONOTONIC seconds), then a JSON line {"seq": [...], "mono": [...]}: the
                        CLOCK_MONOTONIC ns taken just before each put
  flat FIRST SECONDS -> puts as fast as possible for SECONDS, "<count>"
  quit

`ptypub` is the floor of any serial -> Zenoh relay written in Python: a
blocking os.read on the pty, and for each whole 116-byte frame the put of
the same precomputed payload (sequence number from bytes 3..6, no decode,
no encode), attachment rx_ns = time.time_ns() after the read. Runs until
SIGTERM.

`relay` is the like-for-like baseline of the daemon: the shortest honest
serial -> Zenoh bridge in Python. A blocking os.read on the same kind of
pty, each whole McuData frame checked (header, type, trailer) and decoded
with `struct` into a plain dict, encoded with msgspec's JSON encoder (the
daemon's; byte for byte the bridge's payload: `relay_payload`, checked by
a test), one put per frame
with the bridge's attachment. No asyncio, no decoder object, no status.
Runs until SIGTERM.

`queryable` answers every query with {"ok": true, "t": <monotonic ns at
the callback>}: a trivial queryable, the baseline of a bridge command.
With `--pty PATH` it is the command relay, the like-for-like baseline of
the daemon's command path: the shortest honest Zenoh -> serial bridge for
`inverse_kinematics` in Python. In the query callback (no asyncio, no
hand-off, no queue) it decodes the JSON payload with msgspec, checks that
x, y and rotation are there and finite float32 values, packs the 15 bytes
with `struct` (byte for byte the bridge's), writes them to the pty in one
os.write, then replies. No read-only mode, watchdog, closing state,
stale-command rule or in-flight bound: what the daemon adds for safety
is the difference.

With `--loop` as well it is the command relay under the daemon's threading
rules, the floor of any bridge that keeps them: the callback parses and
checks as above and hands the 15 bytes to an asyncio event loop
(`call_soon_threadsafe`), the only writer of the pty; the loop writes them
and hands the reply to a reply thread (a plain queue), which replies, so a
congested querier never blocks the loop. Nothing else: no status, router
or watchdog. What the daemon pays over it is its own code; what this
pays over the command relay is the two hand-offs the rules ask for.
"""

from __future__ import annotations

import argparse
import json
import signal
import struct
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _relay_frame import RELAY_BODY, relay_dict  # noqa: E402


def _exit(*_):
    raise SystemExit(0)


def open_session(args):
    import zenoh
    from _common import endpoint, zenoh_config

    if args.connect:
        conf = zenoh_config(mode="client", connect=[endpoint(args.connect)], listen=[], multicast_scouting=False)
    else:
        conf = zenoh_config(mode="peer", connect=[], listen=[endpoint(args.listen)], multicast_scouting=False)
    return zenoh.open(conf)


def open_publisher(args):
    """A session and the publisher every baseline puts with: the bridge's
    encoding and congestion control for McuData."""
    import zenoh

    session = open_session(args)
    pub = session.declare_publisher(
        args.key, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=zenoh.CongestionControl.DROP
    )
    return session, pub


def cmd_pub(args) -> int:
    from _pty import paced, template_json

    templates = template_json()
    session, pub = open_publisher(args)
    put = pub.put
    mono = time.monotonic_ns
    wall = time.time_ns

    def publish(seq: int) -> None:
        head, tail = templates[seq & 0xFF]
        put(head + b"%d" % seq + tail, attachment=b'{"seq":%d,"rx_ns":%d}' % (seq, wall()))

    signal.signal(signal.SIGTERM, _exit)
    try:
        if args.free_run:
            period = 1.0 / args.free_run
            t0 = time.monotonic()
            i = 0
            print("ready", flush=True)
            while True:
                delay = t0 + i * period - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                publish(i)
                i += 1
        print("ready", flush=True)
        for line in sys.stdin:
            words = line.split()
            if not words:
                continue
            if words[0] == "warm":
                publish(0xFFFFFFFF)
                print("ok", flush=True)
            elif words[0] == "run":
                first, count, rate = int(words[1]), int(words[2]), float(words[3])
                seqs, stamps = [], []
                start = float(words[4]) if len(words) > 4 else None
                for i, due in paced(count, rate, start):
                    for s in range(first + i, first + due):
                        seqs.append(s)
                        stamps.append(mono())
                        publish(s)
                print(json.dumps({"seq": seqs, "mono": stamps}, separators=(",", ":")), flush=True)
            elif words[0] == "flat":
                seq, end = int(words[1]), time.monotonic() + float(words[2])
                n = 0
                while time.monotonic() < end:
                    for _ in range(64):
                        publish(seq + n)
                        n += 1
                print(n, flush=True)
            elif words[0] == "quit":
                break
    except SystemExit:
        pass
    finally:
        pub.undeclare()
        session.close()
    return 0


def cmd_ptypub(args) -> int:
    import os
    import struct

    from _pty import template_json

    templates = template_json()
    session, pub = open_publisher(args)
    put = pub.put
    wall = time.time_ns
    seq_at = struct.Struct("<I").unpack_from
    fd = os.open(args.pty, os.O_RDWR | os.O_NOCTTY)
    signal.signal(signal.SIGTERM, _exit)
    print("ready", flush=True)
    buf = b""
    try:
        while True:
            data = os.read(fd, 65536)
            if not data:
                break
            rx = wall()
            buf += data
            p = 0
            while len(buf) - p >= 116:
                if buf[p] != 0xAA or buf[p + 1] != 0x55 or buf[p + 2] != 0x44:
                    p += 1
                    continue
                seq = seq_at(buf, p + 3)[0]
                head, tail = templates[seq & 0xFF]
                put(head + b"%d" % seq + tail, attachment=b'{"seq":%d,"rx_ns":%d}' % (seq, rx))
                p += 116
            buf = buf[p:]
    except (SystemExit, OSError):
        pass
    finally:
        os.close(fd)
        pub.undeclare()
        session.close()
    return 0


def _json_encoder():
    # The fastest JSON encoder the daemon has, so the baseline is not slowed
    # by its JSON (codec.py measures the standard library's json.dumps on
    # the same dicts: "relay_json_stdlib_fps" against "relay_json_fps").
    import msgspec

    return msgspec.json.Encoder().encode


_encode = _json_encoder()
_DATA_LEN = 3 + RELAY_BODY.size + 2


def relay_payload(buf, off: int) -> bytes | None:
    """The JSON of the McuData frame at buf[off:off + 116], or None if the
    bytes there are not one (the relay then slides one byte)."""
    if buf[off] != 0xAA or buf[off + 1] != 0x55 or buf[off + 2] != 0x44:
        return None
    if buf[off + _DATA_LEN - 2] != 0xA5 or buf[off + _DATA_LEN - 1] != 0x5A:
        return None
    return _encode(relay_dict(RELAY_BODY.unpack_from(buf, off + 3)))


def cmd_relay(args) -> int:
    import os

    session, pub = open_publisher(args)
    put = pub.put
    wall = time.time_ns
    fd = os.open(args.pty, os.O_RDWR | os.O_NOCTTY)
    signal.signal(signal.SIGTERM, _exit)
    print("ready", flush=True)
    buf = b""
    seq = 0
    try:
        while True:
            data = os.read(fd, 65536)
            if not data:
                break
            rx = wall()
            buf += data
            p = 0
            while len(buf) - p >= _DATA_LEN:
                payload = relay_payload(buf, p)
                if payload is None:
                    p += 1
                    continue
                seq += 1
                put(payload, attachment=b'{"seq":%d,"rx_ns":%d}' % (seq, rx))
                p += _DATA_LEN
            buf = buf[p:]
    except (SystemExit, OSError):
        pass
    finally:
        os.close(fd)
        pub.undeclare()
        session.close()
    return 0


def cmd_queryable(args) -> int:
    import math
    import os

    import msgspec
    import zenoh

    session = open_session(args)
    json_enc = zenoh.Encoding.APPLICATION_JSON
    mono = time.monotonic_ns
    fd = os.open(args.pty, os.O_RDWR | os.O_NOCTTY) if args.pty else None
    if fd is not None:
        import termios
        import tty

        tty.setraw(fd, termios.TCSANOW)
    decode = msgspec.json.Decoder().decode
    ik = struct.Struct("<3f")
    f32_max = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]

    def valid(v) -> bool:
        return type(v) in (int, float) and math.isfinite(v) and abs(v) <= f32_max

    def command_bytes(query) -> bytes | None:
        """The shortest honest command path, but the write: parse, check,
        pack. None for a request that is not valid (answered so here)."""
        try:
            a = decode(query.payload.to_bytes())
            xyr = (a["x"], a["y"], a["rotation"])
            ok = len(a) == 3 and all(valid(v) for v in xyr)
        except (msgspec.DecodeError, KeyError, TypeError, AttributeError):  # (AttributeError: no payload)
            ok = False
        if not ok:
            query.reply_err(b'{"error":"invalid_request","message":"x, y, rotation"}', encoding=json_enc)
            return None
        return b"\xaa\x55I" + ik.pack(*xyr)

    if args.loop:
        return _loop_relay(args, session, fd, command_bytes, json_enc)

    def on_query(query) -> None:
        t = mono()
        try:
            if fd is not None:
                data = command_bytes(query)
                if data is None:
                    return
                os.write(fd, data)  # one write
            query.reply(query.key_expr, b'{"ok":true,"t":%d}' % t, encoding=json_enc)
        finally:
            query.drop()

    q = session.declare_queryable(args.key, on_query)
    signal.signal(signal.SIGTERM, _exit)
    print("ready", flush=True)
    try:
        for line in sys.stdin:
            if line.strip() == "quit":
                break
    except SystemExit:
        pass
    finally:
        q.undeclare()
        session.close()
        if fd is not None:
            os.close(fd)
    return 0


def _loop_relay(args, session, fd: int, command_bytes, json_enc) -> int:
    """`queryable --pty PATH --loop`: Zenoh thread -> loop (the write) ->
    reply thread (the reply), each hand-off the cheapest there is."""
    import asyncio
    import contextlib
    import os
    import queue
    import threading
    import traceback

    if fd is None:
        raise SystemExit("--loop needs --pty")
    mono = time.monotonic_ns
    replies: queue.SimpleQueue = queue.SimpleQueue()
    write = os.write

    def reply_thread() -> None:
        while (item := replies.get()) is not None:
            query, t = item
            try:
                query.reply(query.key_expr, b'{"ok":true,"t":%d}' % t, encoding=json_enc)
            except Exception:  # as the daemon's reply threads: one failed reply must not end the others
                traceback.print_exc()
            finally:
                query.drop()

    def on_loop(query, data: bytes, t: int) -> None:
        write(fd, data)
        replies.put((query, t))

    def on_query(query) -> None:
        t = mono()
        data = command_bytes(query)
        if data is None:
            query.drop()
            return
        try:
            loop.call_soon_threadsafe(on_loop, query, data, t)
        except RuntimeError:  # the loop is closed: shutting down
            query.drop()

    def read_lines(stop: asyncio.Event) -> None:
        for line in sys.stdin:  # "quit", or the end of stdin, stops the relay, as the others
            if line.strip() == "quit":
                break
        with contextlib.suppress(RuntimeError):  # the loop closed first (SIGTERM)
            loop.call_soon_threadsafe(stop.set)

    async def serve() -> None:
        stop = asyncio.Event()
        loop.add_signal_handler(signal.SIGTERM, stop.set)
        threading.Thread(target=read_lines, args=(stop,), daemon=True).start()
        print("ready", flush=True)
        await stop.wait()

    loop = asyncio.new_event_loop()
    replier = threading.Thread(target=reply_thread, name="reply", daemon=True)
    replier.start()
    q = session.declare_queryable(args.key, on_query)
    try:
        loop.run_until_complete(serve())
    finally:
        q.undeclare()
        replies.put(None)
        replier.join(5)
        session.close()
        loop.close()
        os.close(fd)
    return 0


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["pub", "queryable", "ptypub", "relay"])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--listen", type=int)
    g.add_argument("--connect", type=int)
    ap.add_argument("--key", required=True)
    ap.add_argument("--free-run", type=float, default=0.0, metavar="HZ")
    ap.add_argument("--pty", help="ptypub, relay: the pty slave to read; queryable: the pty slave to write commands to")
    ap.add_argument("--loop", action="store_true", help="queryable --pty: write from an event loop, reply from a thread")
    args = ap.parse_args()
    return {"pub": cmd_pub, "queryable": cmd_queryable, "ptypub": cmd_ptypub, "relay": cmd_relay}[args.what](args)


if __name__ == "__main__":
    sys.exit(main())
