"""Serial -> subscriber latency at 100 Hz and 1,000 Hz, against a bare Zenoh
publisher sending the same payloads to the same kind of subscriber.

    python benchmarks/latency.py [--quick] [--frames N]

Four pipelines run at once on fresh processes, interleaved (each a quarter
of a period after the previous), so noise on the machine hits all alike:
the bridge; `bare`, a bare Zenoh publisher (_bare.py pub, no pty); `relay`,
the like-for-like baseline (_bare.py relay: a blocking read on its own
pty, struct decode, JSON encode, one put per frame: the shortest honest
bridge); and `pty_floor`, the least any Python serial -> Zenoh relay pays
(_bare.py ptypub: a blocking read and one put of a precomputed payload per
frame, no decode). bridge/bare is the ratio the target is set on;
bridge/relay is what the daemon costs over the shortest bridge;
pty_floor/bare is what the extra pty hop alone costs.
Latency = CLOCK_MONOTONIC at the subscriber's callback minus CLOCK_MONOTONIC
just before the frame was written to the pty master (bridge, relay,
pty_floor) or just before the put (bare). For the pty pipelines it is also
split at the reader's serial read (the attachment's rx_ns, taken right
after the read returned and before decoding): `to_rx` is pty write ->
read, `from_rx` is read -> subscriber (CLOCK_REALTIME, both clocks read
together in the subscriber, so their offset cancels).
"""

from __future__ import annotations

import sys

from _common import module_main, ratio, table
from _pubsub import pubsub_pair


def plan(quick: bool, frames: int | None):
    secs = {100: 1, 1000: 1} if quick else {100: 10, 1000: 5}
    return [(rate, frames or rate * s) for rate, s in secs.items()]


def measure(quick: bool = False, frames: int | None = None) -> dict:
    out = {}
    for rate, count in plan(quick, frames):
        r = pubsub_pair(rate, count, baselines=("relay", "pty_floor"))
        b, z, rl, f = r["bridge"], r["bare"], r["relay"], r["pty_floor"]

        def p(x, q):
            return x["latency"][f"{q}_us"]

        out[f"{rate}hz"] = {
            "bridge": b,
            "bare": z,
            "relay": rl,
            "pty_floor": f,
            "p50_ratio": ratio(p(b, "p50"), p(z, "p50")),
            "p99_ratio": ratio(p(b, "p99"), p(z, "p99")),
            "relay_p50_ratio": ratio(p(rl, "p50"), p(z, "p50")),
            "floor_p50_ratio": ratio(p(f, "p50"), p(z, "p50")),
            "floor_p99_ratio": ratio(p(f, "p99"), p(z, "p99")),
            "bridge_vs_relay_p50": ratio(p(b, "p50"), p(rl, "p50")),
            "bridge_vs_relay_p99": ratio(p(b, "p99"), p(rl, "p99")),
            "bridge_vs_floor_p50": ratio(p(b, "p50"), p(f, "p50")),
            "bridge_vs_floor_p99": ratio(p(b, "p99"), p(f, "p99")),
        }
    return out


def render(r: dict) -> str:
    rows = []
    for name, v in r.items():
        for kind in ("bridge", "relay", "pty_floor", "bare"):
            x = v[kind]
            L = x["latency"]
            br = kind != "bare"
            rows.append([f"{name} {kind}", x["sent"], x["lost"], L["p50_us"], L["p99_us"], L["max_us"],
                         x["to_rx"]["p50_us"] if br else None, x["to_rx"]["p99_us"] if br else None,
                         x["from_rx"]["p50_us"] if br else None, x["from_rx"]["p99_us"] if br else None, x["cpu_pct"]])
        rows.append([f"{name} bridge/bare", None, None, v["p50_ratio"], v["p99_ratio"], None, None, None, None, None, None])
        rows.append([f"{name} bridge/relay", None, None, v["bridge_vs_relay_p50"], v["bridge_vs_relay_p99"], None, None, None, None, None, None])
        rows.append([f"{name} pty_floor/bare", None, None, v["floor_p50_ratio"], v["floor_p99_ratio"], None, None, None, None, None, None])
        rows.append([f"{name} bridge/pty_floor", None, None, v["bridge_vs_floor_p50"], v["bridge_vs_floor_p99"], None, None, None, None, None, None])
    return table("2. serial -> subscriber latency (us); bridge split at its serial read",
                 ["scenario", "frames", "lost", "p50", "p99", "max", "pty->read p50", "p99", "read->sub p50", "p99",
                  "sender cpu%"], rows)


def main() -> None:
    module_main("latency", measure, render, frames=True)


if __name__ == "__main__":
    sys.exit(main())
