"""CPU and memory of the daemon at 100 Hz, against its like-for-like
baseline (`relay`: the shortest honest bridge, reading its own pty,
decoding with struct, encoding the same JSON, one put per frame), a bare
Zenoh publisher of the same stream (`bare`: no pty, no decoding), and
between the two `pty_floor` (a pty read and a put of a precomputed
payload, no decoding), so the daemon/bare difference splits into the pty
read (pty_floor - bare), decoding and JSON (relay - pty_floor) and what
the daemon adds to the shortest bridge (daemon - relay).

    python benchmarks/resources.py [--quick]

The four run at once, interleaved (see _pubsub.pubsub_pair), one
subscriber each, and the 100 Hz stream is repeated (`runs`) on the same
processes so the spread between runs is in the results. CPU is the sum of
every live thread's /proc/<pid>/task/*/schedstat run time (ns resolution)
over the run, as % of one core; memory is VmRSS at the end and VmHWM (peak
RSS). Before the stream, every process is measured idle (connected, one
subscriber, no frames), with the daemon's per-thread wake-ups: which
threads wake, how often, and what each wake-up costs. Last, one frame's
CPU on the thread that reads the port (the daemon's serial reader thread;
the event loop in daemons before it), stage by stage (thread CPU time,
from the stamped daemon, _stamped_daemon.py), in a run of its own. With run.py --before REF, the daemon of git REF runs beside them too
(`bridge_before`): a before/after comparison in the same run. Both the relay and
the bare publisher import the same libraries (msgspec, mcu_bridge.protocol
for the payloads) as the daemon.
"""

from __future__ import annotations

import sys

import _common
from _common import module_main, ratio, table
from _pubsub import pubsub_pair

TARGET_CPU_PCT = 3.0
TARGET_RSS_MB = 80.0
TARGET_IDLE_PCT = 0.3
TARGET_VS_RELAY = 1.15  # issue #23: the data path within 15 % of the like-for-like relay


def frame_costs(count: int, before: str | None = None) -> list[dict]:
    """One frame's CPU on the daemon's thread that reads the port, by stage, at 100 Hz
    (the stamped daemon: _stamped_daemon.frame_profile). `before`: of the
    daemon of that git ref."""
    import json
    import os
    import tempfile
    from pathlib import Path

    from _common import HERE, Procs, checkout, log
    from _pty import Pty
    from _pubsub import BridgeSource, Subscribers
    from _stamped_daemon import frame_profile

    fd, path = tempfile.mkstemp(prefix="mcub-frames-", suffix=".json")
    os.close(fd)
    env = {"MCU_BENCH_FRAME_STAMPS": path}
    if before:
        env["MCU_BENCH_ROOT"] = str(checkout(before))
    try:
        for attempt in (1, 2):
            with Pty() as pty, Procs() as procs:
                src = BridgeSource(procs, pty, entry=(str(HERE / "_stamped_daemon.py"),), env=env)
                try:
                    subs = Subscribers(procs, src, 1)
                    subs.warm_up(src)
                    src.run(0, count, 100)
                    subs.settle()
                finally:
                    src.close()
                rc = procs.stop(src.proc)
            stamps = json.loads(Path(path).read_text() or "[]")
            rows = frame_profile(stamps)
            if rows[-1]["n"] or attempt == 2:
                return rows
            # No whole frame in the stamps (seen once in a full run, not
            # reproduced): say so and measure again rather than report nothing.
            log(f"frame profile: no frame in {len(stamps)} stamps (daemon exit {rc}); measuring again")
    finally:
        os.unlink(path)


def measure(quick: bool = False, frames: int | None = None) -> dict:
    secs = 2 if quick else 10
    count = frames or 100 * secs
    repeats = 2 if quick else 3
    before = _common.BEFORE_REF
    r = pubsub_pair(100, count, resources=True, idle=2 if quick else 10,
                    baselines=("relay", "pty_floor", "bridge_before") if before else ("relay", "pty_floor"), repeats=repeats)
    runs = []
    for run in r["runs"]:
        b, rl, z = run["bridge"], run["relay"], run["bare"]
        runs.append({
            "daemon_cpu_pct": b["cpu_pct"],
            "relay_cpu_pct": rl["cpu_pct"],
            "bare_cpu_pct": z["cpu_pct"],
            "pty_floor_cpu_pct": run["pty_floor"]["cpu_pct"],
            "vs_relay": ratio(b["cpu_pct"], rl["cpu_pct"]),
            "vs_bare": ratio(b["cpu_pct"], z["cpu_pct"]),
            "lost": {k: run[k]["lost"] for k in ("bridge", "relay", "bare")},
            "daemon_threads": run["daemon_threads"],
            "threads": {k: v for k, v in run["threads"].items() if k in ("bridge", "relay", "bare")},
        })
        if before:
            runs[-1]["before_cpu_pct"] = run["bridge_before"]["cpu_pct"]
            runs[-1]["vs_before"] = ratio(b["cpu_pct"], run["bridge_before"]["cpu_pct"])
    last = r["runs"][-1]
    vs_relay = [x["vs_relay"] for x in runs]
    costs = frame_costs(frames or (200 if quick else 1000))
    costs_before = frame_costs(frames or (200 if quick else 1000), before) if before else None
    return {
        "frame_costs": costs,
        "frame_costs_before": costs_before,
        "before_ref": before,
        "seconds": round(count / 100, 1),
        "repeats": repeats,
        "runs": runs,
        "idle_seconds": r["idle_seconds"],
        "idle_cpu_pct": r["idle_cpu_pct"],
        "daemon_idle_cpu_pct": r["daemon_idle_cpu_pct"],
        "daemon_idle_threads": r["daemon_idle_threads"],
        "idle_threads": {k: v for k, v in r["idle_threads"].items() if k in ("bridge", "relay", "bare")},
        "daemon_cpu_pct": max(x["daemon_cpu_pct"] for x in runs),
        "daemon_rss_mb": last["bridge"]["rss_mb"],
        "daemon_peak_rss_mb": last["bridge"]["peak_rss_mb"],
        "relay_rss_mb": last["relay"]["rss_mb"],
        "relay_peak_rss_mb": last["relay"]["peak_rss_mb"],
        "bare_rss_mb": last["bare"]["rss_mb"],
        "bare_peak_rss_mb": last["bare"]["peak_rss_mb"],
        "vs_relay_min": min(vs_relay),
        "vs_relay_max": max(vs_relay),
        "vs_bare_min": min(x["vs_bare"] for x in runs),
        "vs_bare_max": max(x["vs_bare"] for x in runs),
        "rss_ratio": ratio(last["bridge"]["peak_rss_mb"], last["bare"]["peak_rss_mb"]),
        "cpu_target_met": all(x["daemon_cpu_pct"] <= TARGET_CPU_PCT for x in runs),
        "rss_target_met": last["bridge"]["peak_rss_mb"] <= TARGET_RSS_MB,
        "idle_target_met": r["daemon_idle_cpu_pct"] <= TARGET_IDLE_PCT,
        "vs_relay_target_met": all(x is not None and x <= TARGET_VS_RELAY for x in vs_relay),
    }


def render(r: dict) -> str:
    idle = r["idle_cpu_pct"]
    rows = [["idle (connected, no frames)", idle["bridge"], idle["relay"], idle["bare"], None, None, idle.get("bridge_before")]]
    for i, x in enumerate(r["runs"], 1):
        rows.append([f"100 Hz, run {i}", x["daemon_cpu_pct"], x["relay_cpu_pct"], x["bare_cpu_pct"], x["vs_relay"], x["vs_bare"],
                     x.get("before_cpu_pct")])
    rows.append(["peak RSS MB", r["daemon_peak_rss_mb"], r["relay_peak_rss_mb"], r["bare_peak_rss_mb"], None, r["rss_ratio"], None])
    header = ["what", "daemon", "relay", "bare", "daemon/relay", "daemon/bare", f"daemon of {r['before_ref']}"]
    if not r["before_ref"]:
        header, rows = header[:-1], [row[:-1] for row in rows]
    t = table(f"4. CPU (% of one core) and memory, {r['repeats']} x {r['seconds']} s at 100 Hz", header, rows)
    rows = [[x["thread"], x["wakeups_per_s"], x["cpu_pct"], x["us_per_wakeup"]] for x in r["daemon_idle_threads"]]
    t += "\n" + table(f"4b. daemon threads idle ({r['idle_seconds']} s)", ["thread", "wake-ups/s", "% core", "us/wake-up"], rows)
    rows = [[x["thread"], x["wakeups_per_s"], x["cpu_pct"], x["us_per_wakeup"]] for x in r["runs"][0]["daemon_threads"]]
    t += "\n" + table("4c. daemon threads at 100 Hz (run 1)", ["thread", "wake-ups/s", "% core", "us/wake-up"], rows)
    before = {x["span"]: x["p50_us"] for x in r["frame_costs_before"] or []}
    rows = [[x["span"], x["n"], x["p50_us"], before.get(x["span"])] for x in r["frame_costs"]]
    t += "\n" + table("4d. one frame's CPU on the thread that reads the port (stamped daemon, us)",
                       ["stage", "frames", "p50", f"p50, {r['before_ref']}"], rows)
    return t


def main() -> None:
    module_main("resources", measure, render)


if __name__ == "__main__":
    sys.exit(main())
