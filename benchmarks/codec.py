"""Codec throughput: FrameDecoder on 116-byte McuData frames fed in 4 KiB chunks,
decode + JSON encode, and a bare struct.unpack_from loop as the floor; the
size of the JSON the bridge publishes per frame (over 256 distinct frames);
and the relay baseline's JSON (`_relay_frame.relay_dict`) encoded by msgspec, as
the relay does, against the standard library's json.dumps.

    python benchmarks/codec.py [--frames N] [--runs N]

Each figure is the best of `--runs` passes over the same bytes. Prints a
table and, last, one JSON line with every figure.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import msgspec  # noqa: E402
from _relay_frame import RELAY_BODY, relay_dict  # noqa: E402

from mcu_bridge.protocol import FrameDecoder, encode_frame  # noqa: E402
from mcu_bridge.protocol.wire import DATA_BODY  # noqa: E402
from mcu_bridge.sim.random_frames import random_data  # noqa: E402

CHUNK = 4096


def make_stream(count: int, seed: int = 1) -> bytes:
    rng = random.Random(seed)
    # 256 distinct frames, repeated: realistic bytes, cheap to build.
    frames = [encode_frame(random_data(rng, i, bound=50.0)) for i in range(256)]
    return b"".join(frames[i % 256] for i in range(count))


def chunks(data: bytes) -> list[bytes]:
    return [data[i : i + CHUNK] for i in range(0, len(data), CHUNK)]


def best_of(runs: int, fn) -> float:
    best = float("inf")
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def measure(count: int, runs: int = 5) -> dict:
    data = make_stream(count)
    parts = chunks(data)

    def decode():
        dec = FrameDecoder()
        n = 0
        for c in parts:
            n += len(dec.feed(c))
        assert n == count, n

    encoder = msgspec.json.Encoder()

    def decode_json():
        dec = FrameDecoder()
        enc = encoder.encode
        for c in parts:
            for frame in dec.feed(c):
                enc(frame)

    unpack = DATA_BODY.unpack_from

    def floor():
        for off in range(3, len(data), 116):
            unpack(data, off)

    # What the bridge publishes per frame: the JSON of each of the 256 distinct
    # frames (sizes vary with the floats' digits) and its attachment.
    sizes = [len(encoder.encode(f)) for f in FrameDecoder().feed(make_stream(256))]
    attachment = len(b'{"seq":%d,"rx_ns":%d}' % (1_000_000, time.time_ns()))

    # The relay's dicts, made once: only the encoders are timed.
    dicts = [relay_dict(RELAY_BODY.unpack_from(data, off)) for off in range(3, min(len(data), 116 * 10_000), 116)]
    dumps = json.dumps

    def relay_msgspec():
        enc = encoder.encode
        for d in dicts:
            enc(d)

    def relay_stdlib():
        for d in dicts:
            dumps(d)

    t_dec = best_of(runs, decode)
    t_json = best_of(runs, decode_json)
    t_floor = best_of(runs, floor)
    t_rm = best_of(runs, relay_msgspec)
    t_rs = best_of(runs, relay_stdlib)
    return {
        "frames": count,
        "decode_fps": round(count / t_dec),
        "decode_json_fps": round(count / t_json),
        "struct_unpack_fps": round(count / t_floor),
        "decode_vs_unpack": round(t_dec / t_floor, 2),
        "relay_json_fps": round(len(dicts) / t_rm),
        "relay_json_stdlib_fps": round(len(dicts) / t_rs),
        "stdlib_vs_msgspec": round(t_rs / t_rm, 1),
        "payload_bytes": {"frames": len(sizes), "min": min(sizes), "max": max(sizes),
                          "mean": round(sum(sizes) / len(sizes), 1), "attachment": attachment},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200_000)
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    r = measure(args.frames, args.runs)
    print(f"{'measure':<28}{'frames/s':>14}")
    print(f"{'FrameDecoder.feed':<28}{r['decode_fps']:>14,}")
    print(f"{'decode + JSON encode':<28}{r['decode_json_fps']:>14,}")
    print(f"{'struct.unpack_from floor':<28}{r['struct_unpack_fps']:>14,}")
    print(f"{'relay dict -> msgspec JSON':<28}{r['relay_json_fps']:>14,}")
    print(f"{'relay dict -> json.dumps':<28}{r['relay_json_stdlib_fps']:>14,}")
    print(f"decoder costs {r['decode_vs_unpack']}x the bare unpack loop; json.dumps {r['stdlib_vs_msgspec']}x msgspec")
    print(json.dumps({"codec": r}))


if __name__ == "__main__":
    main()
