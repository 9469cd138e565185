"""Maximum sustained rate, and latency with 1, 4 and 16 subscribers; each
against its baselines in the same setup.

    python benchmarks/throughput.py [--quick]

Rate sweep: one fresh sender and one subscriber process; frames are
written at 2k, 5k, 10k, 20k, 40k frames/s against absolute deadlines
(every frame due by the time of a write goes out in that write), then as
fast as the pty takes them ("flat out", 64 frames per write). After each
step the subscriber is given time to catch up. Senders: the bridge; the
relay (the like-for-like baseline: _bare.py relay on its own pty); the
bare Zenoh publisher (no pty).

Two pty writers, labelled in the results:
- `blocking`: the writer waits until the pty takes every byte, so it waits
  for the reader. Nothing can be lost before the reader's read: this
  measures "the daemon never loses what it read" (decoded = published =
  written), and loss downstream of its put.
- `dropping`: like the firmware, which drops a frame when USB is busy
  (the host has not read what it was sent), a frame is not sent while
  more than 4 KiB wait unread in the pty (the tty's read buffer; see
  _pty.Pty.write_paced): `dropped` is what the reader missed because it
  did not read in time. Loss = dropped + lost
  downstream. No flat-out step (it would only measure the pty).

Lost = written (or put) but never received by the subscriber. A step that
loses frames is run a second time (this machine is shared: one descheduled
process makes frames drop), for every sender alike, and both attempts are
kept. One rule for every sender, two readings of it: `max_zero_loss_fps_first`
is the highest step such that it and every step below it lost nothing on
the first attempt at >= 97 % of the target rate; `max_zero_loss_fps` lets
each step have its second attempt.

Fan-out: 1,000 Hz to N subscriber processes (separate client sessions);
latency pooled over all of them.
"""

from __future__ import annotations

import sys
import time

from _common import Procs, cpu_seconds, module_main, ratio, table
from _pty import Pty
from _pubsub import BareSource, BridgeSource, RelaySource, Subscribers, match, pubsub

TARGET_FPS = 5000
MIN_RATE_FRACTION = 0.97


def _diff(st0, st1, key):
    if st0 is None or st1 is None:
        return None
    if key == "D":
        return st1["frames"].get("D", 0) - st0["frames"].get("D", 0)
    return st1[key] - st0[key]


def max_zero_loss(steps: list[dict], attempt: int | None) -> int:
    """The highest target rate such that it and every step below it lost
    nothing at >= 97 % of the rate: on the first attempt (`attempt=0`) or
    on the better of the attempts (`None`). A later lucky step does not count."""
    best = 0
    for s in steps:
        tries = s["attempts"] if attempt is None else s["attempts"][attempt : attempt + 1]
        if not any(a["lost"] == 0 and a["write_fps"] >= MIN_RATE_FRACTION * s["target_fps"] for a in tries):
            break
        best = s["target_fps"]
    return best


def sweep(kind: str, rates: list[int], secs: float, *, drop: bool = False) -> dict:
    with Pty() as pty, Procs() as procs:  # the sender ends before its pty closes
        if kind == "bridge":
            src = BridgeSource(procs, pty)
        elif kind == "relay":
            src = RelaySource(procs, pty)
        else:
            assert not drop, "the bare publisher has no pty to drop at"
            src = BareSource(procs)
        try:
            subs = Subscribers(procs, src, 1)
            subs.warm_up(src)
            steps = []
            seq = 0
            for rate in rates:
                count = int(rate * secs)
                attempts = []
                for _ in range(2):  # a second attempt only when the first lost frames
                    st0 = src.status()
                    d0 = pty.frames_dropped
                    c0, t0 = cpu_seconds(src.proc.pid), time.monotonic()
                    sent = src.run(seq, count, rate, drop=True) if drop else src.run(seq, count, rate)
                    c1, t1 = cpu_seconds(src.proc.pid), time.monotonic()
                    subs.settle(timeout=15)
                    st1 = src.status()
                    m = match(sent, subs.dump())
                    seq += count
                    dropped = pty.frames_dropped - d0
                    attempts.append({
                        "written": count - dropped,
                        "write_fps": round(count / (t1 - t0)),
                        "dropped": dropped,
                        "received": m["received"],
                        "lost_downstream": m["lost"],
                        "lost": m["lost"] + dropped,
                        "decoded": _diff(st0, st1, "D"),
                        "published": _diff(st0, st1, "frames_published"),
                        "p50_us": m["latency"]["p50_us"],
                        "p99_us": m["latency"]["p99_us"],
                        "sender_cpu_pct": round(100 * (c1 - c0) / (t1 - t0), 1),
                    })
                    if attempts[-1]["lost"] == 0:
                        break
                steps.append({"target_fps": rate, "frames": count, "attempts": attempts,
                              "lost_per_attempt": [a["lost"] for a in attempts]})
            out = {
                "writer": "dropping" if drop else ("blocking" if kind != "bare" else "none (no pty)"),
                "steps": steps,
                "max_zero_loss_fps_first": max_zero_loss(steps, 0),
                "max_zero_loss_fps": max_zero_loss(steps, None),
            }
            if drop:
                return out
            st0 = src.status()
            c0, t0 = cpu_seconds(src.proc.pid), time.monotonic()
            n = src.flat_out(seq, secs)
            c1, t1 = cpu_seconds(src.proc.pid), time.monotonic()
            subs.settle(timeout=20)
            st1 = src.status()
            got = set()
            for d in subs.dump():
                got.update(s for s in d["seq"] if seq <= s < seq + n)
            out["flat_out"] = {
                "written": n,
                "write_fps": round(n / (t1 - t0)),
                "received": len(got),
                "lost": n - len(got),
                "received_fps": round(len(got) / (t1 - t0)),
                "decoded": _diff(st0, st1, "D"),
                "published": _diff(st0, st1, "frames_published"),
                "sender_cpu_pct": round(100 * (c1 - c0) / (t1 - t0), 1),
            }
            return out
        finally:
            src.close()


def measure(quick: bool = False, frames: int | None = None) -> dict:
    rates = [2000, 5000] if quick else [2000, 5000, 10000, 20000, 40000]
    secs = 1.0 if quick else 3.0
    sweeps = {
        "bridge": sweep("bridge", rates, secs),
        "relay": sweep("relay", rates, secs),
        "bare": sweep("bare", rates, secs),
        "bridge_dropping": sweep("bridge", rates, secs, drop=True),
        "relay_dropping": sweep("relay", rates, secs, drop=True),
    }
    # The daemon never loses what it read: decoded = published = written at every blocking step.
    b = sweeps["bridge"]
    kept = [a for s in b["steps"] for a in s["attempts"]] + [b["flat_out"]]
    fan = {}
    fan_secs = 1 if quick else 3
    for n in [1, 4] if quick else [1, 4, 16]:
        fb = pubsub("bridge", 1000, frames or 1000 * fan_secs, n)
        fz = pubsub("bare", 1000, frames or 1000 * fan_secs, n)
        fan[str(n)] = {
            "bridge": {k: fb[k] for k in ("sent", "received", "lost", "latency", "cpu_pct")},
            "bare": {k: fz[k] for k in ("sent", "received", "lost", "latency", "cpu_pct")},
            "p50_ratio": ratio(fb["latency"]["p50_us"], fz["latency"]["p50_us"]),
            "p99_ratio": ratio(fb["latency"]["p99_us"], fz["latency"]["p99_us"]),
        }
    base = fan["1"]["bridge"]["latency"]
    for v in fan.values():
        v["bridge_p99_vs_1_sub"] = ratio(v["bridge"]["latency"]["p99_us"], base["p99_us"])
        v["bridge_p50_vs_1_sub"] = ratio(v["bridge"]["latency"]["p50_us"], base["p50_us"])
    return {
        "sweeps": sweeps,
        "step_seconds": secs,
        "daemon_read_all": all(a["decoded"] == a["published"] == a["written"] for a in kept),
        "daemon_flat_out_fps": b["flat_out"]["write_fps"],
        "max_zero_loss_fps": b["max_zero_loss_fps_first"],
        "target_met": b["max_zero_loss_fps_first"] >= TARGET_FPS,
        "fanout_1000hz": fan,
    }


def render(r: dict) -> str:
    rows = []
    for name, sw in r["sweeps"].items():
        for s in sw["steps"]:
            for k, a in enumerate(s["attempts"]):
                rows.append([f"{name} {s['target_fps']:,}/s" + (" (retry)" if k else ""), a["written"], a["write_fps"],
                             a["dropped"], a["decoded"], a["published"], a["received"], a["lost"], a["p50_us"],
                             a["sender_cpu_pct"]])
        f = sw.get("flat_out")
        if f:
            rows.append([f"{name} flat out", f["written"], f["write_fps"], None, f["decoded"], f["published"],
                         f["received"], f["lost"], None, f["sender_cpu_pct"]])
    t1 = table("5a. sustained rate (frames/s; latency us; sender = daemon, relay or bare publisher)",
               ["step", "written", "write/s", "dropped", "decoded", "published", "received", "lost", "p50", "sender cpu%"], rows)
    rows = [[name, sw["writer"], sw["max_zero_loss_fps_first"], sw["max_zero_loss_fps"]] for name, sw in r["sweeps"].items()]
    t1 += "\n" + table("5a. max zero-loss rate, one rule for every sender",
                       ["sender", "pty writer", "first attempt", "with a retry"], rows)
    t1 += (f"\ndaemon decoded = published = written at every blocking step: {r['daemon_read_all']};"
           f" target >= {TARGET_FPS:,}/s (bridge, first attempt) {'met' if r['target_met'] else 'MISSED'}")
    rows = []
    for n, v in r["fanout_1000hz"].items():
        b, z = v["bridge"], v["bare"]
        rows.append([f"{n} subscriber(s)", b["latency"]["p50_us"], b["latency"]["p99_us"], b["lost"],
                     z["latency"]["p50_us"], z["latency"]["p99_us"], z["lost"], v["p50_ratio"], v["p99_ratio"],
                     v["bridge_p99_vs_1_sub"], b["cpu_pct"]])
    t2 = table("5b. fan-out at 1,000 Hz (latency us)", ["subscribers", "bridge p50", "bridge p99", "lost", "bare p50",
               "bare p99", "lost", "p50 ratio", "p99 ratio", "p99 vs 1 sub", "daemon cpu%"], rows)
    return t1 + "\n" + t2


def main() -> None:
    module_main("throughput", measure, render)


if __name__ == "__main__":
    sys.exit(main())
