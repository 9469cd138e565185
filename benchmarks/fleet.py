"""A fleet on one machine: N bridges, each on its own simulated MCU with its
own prefix, behind one Zenoh router, one client subscribing to `*/data`;
against N bare Zenoh publishers at 100 Hz in the same topology.

    python benchmarks/fleet.py [--quick]

Bridges: `python -m mcu_bridge run --port DIR/robotK --mode client --connect
tcp/127.0.0.1:<router> --prefix robotK`, each on its own pty; the N
virtual MCUs behind them run in one other process (`_simfarm.py`), so the
bridges' CPU is theirs alone and the simulators' is reported apart. In
client mode a daemon listens on nothing by default, so any number of them
share the machine.
Baseline: N `_bare.py pub --connect <router> --key robotK/data --free-run 100`.
Router: tests/zenoh_router.py. One window of `secs` seconds for CPU
(utime + stime) and frames: received = the frames whose sender stamped
them (the attachment's rx_ns: the bridge's serial read, the baseline's
put) inside the window and that reached the subscriber by LATE_S after
it; a frame later than that counts as not received (behind). Lost = the
gaps in each robot's attachment `seq` (the sender's count of its puts)
seen by the subscriber between its two dumps. "decoded/s" comes from the
bridges' status documents, queried just before and just after. Sizes 1,
16, 32 and 64 (quick: 1 and 4); a size that cannot start is reported as
such, and the next size still runs. Latency = subscriber arrival minus
rx_ns, both CLOCK_REALTIME on this machine, for the frames counted. The simulator does not stamp frames, so the
pty leg is not in this figure (section 2 measures it).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from _common import (
    PY,
    ROOT,
    Procs,
    cpu_seconds,
    daemon_args,
    endpoint,
    free_port,
    lat_stats,
    log,
    mem_kb,
    module_main,
    open_client,
    query_json,
    ratio,
    script,
    table,
    wait_status,
)


def _statuses(session, n: int) -> list[dict | None]:
    out = []
    for k in range(n):
        st = None
        for _ in range(3):
            try:
                st = query_json(session, f"robot{k}/status", timeout=2.0)
            except Exception:
                st = None
            if st is not None:
                break
        out.append(st)
    return out


#: How long after the window a frame stamped in it may still arrive and count.
LATE_S = 0.5


def fleet(kind: str, n: int, secs: float) -> dict:
    # The links go after the processes that hold them (the simulators) have stopped.
    with tempfile.TemporaryDirectory(prefix="mcub-fleet-") as tmp, Procs() as procs:
        rport = free_port()
        router = procs.start("router", [PY, str(ROOT / "tests" / "zenoh_router.py"), endpoint(rport)])
        assert router.readline(timeout=30) == "ready"
        session = open_client(rport)
        try:
            senders = []
            farm = None
            t_start = time.monotonic()
            if kind == "bridge":
                links = Path(tmp)
                farm = procs.start("simfarm", script("_simfarm.py", "--dir", str(links), "--count", str(n)))
                assert farm.readline(timeout=120) == "ready"
            for k in range(n):
                if kind == "bridge":
                    # No --listen: a client-mode bridge listens on nothing by default (a
                    # free port picked for each of 64 daemons can be taken before it binds).
                    args = daemon_args(str(links / f"robot{k}"), f"robot{k}", connect=rport)
                else:
                    args = script("_bare.py", "pub", "--connect", str(rport), "--key", f"robot{k}/data", "--free-run", "100")
                senders.append(procs.start(f"{kind}{k}", args))
            if kind == "bridge":
                for k, d in enumerate(senders):
                    wait_status(session, f"robot{k}", [d], state="connected", timeout=120)
            else:
                for p in senders:
                    assert p.readline(timeout=120) == "ready"
            startup_s = round(time.monotonic() - t_start, 1)
            sub = procs.start("fleet-sub", script("_subscriber.py", "--connect", str(rport), "--key", "*/data", "--by-key"))
            assert sub.readline(timeout=60) == "ready"
            deadline = time.monotonic() + 60
            while int(sub.request("count").split()[1]) < n:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"fleet subscriber sees only {sub.request('count')} of {n} robots")
                time.sleep(0.1)
            time.sleep(0.5)
            pids = [p.pid for p in senders]
            st0 = _statuses(session, n) if kind == "bridge" else None
            sub.request("dump", timeout=60)
            # One window, [t0, t1], for the CPU and for the frames: a frame
            # counts if its sender stamped it (the serial read; the put) in
            # the window and it reached the subscriber by the time of the
            # closing dump, LATE_S after the window. The subscriber's backlog
            # from before t0 (status queries, the first dump) is not counted.
            s0 = json.loads(farm.request("stats")) if farm else None
            t0 = time.monotonic()
            c0 = sum(cpu_seconds(p) for p in pids)
            r0 = cpu_seconds(router.pid)
            f0 = cpu_seconds(farm.pid) if farm else 0.0
            time.sleep(secs)
            c1 = sum(cpu_seconds(p) for p in pids)
            r1 = cpu_seconds(router.pid)
            f1 = cpu_seconds(farm.pid) if farm else 0.0
            t1 = time.monotonic()
            s1 = json.loads(farm.request("stats")) if farm else None
            time.sleep(LATE_S)
            d = json.loads(sub.request("dump", timeout=60))
            st1 = _statuses(session, n) if kind == "bridge" else None
            window = t1 - t0
            lo, hi = int(t0 * 1e9), int(t1 * 1e9)
            inside = [(k, f) for m, f, k in zip(d["mono"], d["from_rx"], d["key"]) if f >= 0 and lo <= m - f < hi]
            received = len(inside)
            lost = sum(d.get("gaps", {}).values())
            per_key: dict[str, int] = {}
            for k, _ in inside:
                per_key[k] = per_key.get(k, 0) + 1
            per_robot = [per_key.get(f"robot{k}/data", 0) for k in range(n)]
            out = {
                "kind": kind,
                "robots": n,
                "startup_s": startup_s,
                "seconds": round(window, 2),
                "received": received,
                "received_fps": round(received / window, 1),
                "lost": lost,
                "lost_robots": sum(1 for v in d.get("gaps", {}).values() if v),
                "router_rss_mb": round(mem_kb(router.pid)["VmRSS"] / 1024, 1),
                "expected_fps": 100 * n,
                "per_robot_fps_min": round(min(per_robot) / window, 1),
                "per_robot_fps_max": round(max(per_robot) / window, 1),
                "latency": lat_stats([f for _, f in inside]),
                "senders_cpu_pct": round(100 * (c1 - c0) / window, 1),
                "router_cpu_pct": round(100 * (r1 - r0) / window, 1),
            }
            if kind == "bridge":
                out["simulators_cpu_pct"] = round(100 * (f1 - f0) / window, 1)
                # What the simulated MCUs did in the window: frames they could
                # not send because a bridge had not read (the firmware's rule),
                # ticks they skipped because their own loop was late.
                out["simulators"] = {k: s1[k] - s0[k] for k in s0}
                rate = 0.0
                ok = True
                for a, b in zip(st0, st1):
                    if a is None or b is None or b["uptime_s"] <= a["uptime_s"]:
                        ok = False
                        continue
                    rate += (b["frames"]["D"] - a["frames"]["D"]) / (b["uptime_s"] - a["uptime_s"])
                out["published_fps"] = round(rate, 1) if ok else None
                out["delivered_ratio"] = ratio(out["received_fps"], rate) if ok else None
            return out
        finally:
            session.close()


def measure(quick: bool = False, frames: int | None = None) -> dict:
    sizes = [1, 4] if quick else [1, 16, 32, 64]
    secs = 1.5 if quick else 5.0
    out = {}
    for n in sizes:
        v: dict = {}
        for kind in ("bridge", "bare"):
            try:
                v[kind] = fleet(kind, n, secs)
            except Exception as e:  # this size is beyond the machine: say so, try the next
                v[kind] = {"kind": kind, "robots": n, "error": f"{type(e).__name__}: {e}"}
        b, z = v["bridge"], v["bare"]
        if "error" not in b and "error" not in z:
            v["fps_ratio"] = ratio(b["received_fps"], z["received_fps"])
            v["p99_ratio"] = ratio(b["latency"]["p99_us"], z["latency"]["p99_us"])
            v["bridge_without_loss"] = b["lost"] == 0
            log(f"fleet N={n}: bridge {b['received_fps']} fps, lost {b['lost']}; bare {z['received_fps']} fps, lost {z['lost']}")
        out[str(n)] = v
    return out


def render(r: dict) -> str:
    rows = []
    for n, v in r.items():
        for kind in ("bridge", "bare"):
            x = v[kind]
            if "error" in x:
                rows.append([f"N={n} {kind}", 100 * int(n), None, None, None, None, None, None, None, None, None, x["error"][:60]])
                continue
            rows.append([f"N={n} {kind}", x["expected_fps"], x.get("published_fps"), x["received_fps"], x["lost"],
                         f"{x['per_robot_fps_min']:.0f}-{x['per_robot_fps_max']:.0f}", x["latency"]["p50_us"],
                         x["latency"]["p99_us"], x["senders_cpu_pct"], x["router_cpu_pct"], x["startup_s"], None])
        if "fps_ratio" in v:
            rows.append([f"N={n} bridge/bare", None, None, v["fps_ratio"], None, None, None, v["p99_ratio"], None, None, None, None])
    return table("6. fleet: N bridges (each on a pty, N simulators in one other process) -> router -> one '*/data' subscriber",
                 ["fleet", "expected/s", "published/s", "received/s", "lost", "per robot/s", "p50 us", "p99 us",
                  "senders cpu%", "router cpu%", "startup s", "error"], rows)


def main() -> None:
    module_main("fleet", measure, render)


if __name__ == "__main__":
    sys.exit(main())
