"""Section 4 of RESULTS.md: CPU and memory at 100 Hz and idle, the split of
the daemon's CPU over a bare publisher, one frame's cost per stage, and
which threads wake how often (benchmarks/resources.py).
"""

from __future__ import annotations

from .formatting import MISSING, fmt, md_table, measured, pct


def block_resources(res: dict) -> str:
    r = measured(res, "resources")
    if not r:
        return MISSING
    idle = r["idle_cpu_pct"]
    rows = [[f"idle (connected, one subscriber, no frames), {fmt(r['idle_seconds'])} s",
             pct(idle["bridge"]), pct(idle.get("relay")), pct(idle.get("bare")), "", ""]]
    for i, x in enumerate(r["runs"], 1):
        rows.append([f"100 Hz, run {i} of {len(r['runs'])}, {fmt(r['seconds'])} s", pct(x["daemon_cpu_pct"]),
                     pct(x["relay_cpu_pct"]), pct(x["bare_cpu_pct"]), fmt(x["vs_relay"]), fmt(x["vs_bare"])])
    rows.append(["peak RSS (MB)", fmt(r["daemon_peak_rss_mb"]), fmt(r["relay_peak_rss_mb"]), fmt(r["bare_peak_rss_mb"]),
                 "", fmt(r["rss_ratio"])])
    return md_table(["what", "daemon", "relay", "bare publisher", "daemon/relay", "daemon/bare"], rows)


def block_cpu_split(res: dict) -> str:
    """Where the daemon's CPU over a bare publisher goes, per run: each
    step is the difference between two pipelines measured at once."""
    r = measured(res, "resources")
    if not r or "pty_floor_cpu_pct" not in r["runs"][0]:
        return MISSING
    rows = []
    for i, x in enumerate(r["runs"], 1):
        bare, floor, relay, daemon = x["bare_cpu_pct"], x["pty_floor_cpu_pct"], x["relay_cpu_pct"], x["daemon_cpu_pct"]
        rows.append([f"run {i}", pct(bare), f"{floor - bare:+.2f}", f"{relay - floor:+.2f}", f"{daemon - relay:+.2f}", pct(daemon)])
    return md_table(["100 Hz", "bare publisher (a timed sleep and a put per frame)", "+ a pty read instead of the sleep (pty_floor − bare)",
                     "+ decode and JSON (relay − pty_floor)", "+ what the daemon adds (daemon − relay)", "= daemon"], rows)


def _threads(rows: list[dict]) -> str:
    return md_table(["thread", "wake-ups/s", "% of a core", "µs per wake-up"],
                    [[x["thread"], x["wakeups_per_s"], fmt(x["cpu_pct"], 3), x["us_per_wakeup"]] for x in rows])


def block_frame_costs(res: dict) -> str:
    r = measured(res, "resources")
    if not r or not r.get("frame_costs"):
        return MISSING
    if r.get("frame_costs_before"):
        before = {x["span"]: x["p50_us"] for x in r["frame_costs_before"]}
        rows = [[x["span"], x["n"], x["p50_us"], before.get(x["span"])] for x in r["frame_costs"]]
        return md_table(["stage", "frames", "p50 µs of CPU", f"p50 µs, daemon of `{r['before_ref']}`"], rows)
    rows = [[x["span"], x["n"], x["p50_us"]] for x in r["frame_costs"]]
    return md_table(["stage", "frames", "p50 µs of CPU"], rows)


PROCESS_NAMES = {"bridge": "daemon", "relay": "relay", "bare": "bare publisher", "pty_floor": "pty_floor"}


def _process_threads(by_process: dict) -> str:
    """One table for every process measured at once: which threads woke,
    how often, at what cost; threads that woke less than once in two
    seconds are left out."""
    rows = []
    for kind, name in PROCESS_NAMES.items():
        threads = by_process.get(kind) or []
        total = sum(x["cpu_pct"] for x in threads)
        for x in threads:
            if x["wakeups_per_s"] >= 0.5:
                rows.append([name, x["thread"], x["wakeups_per_s"], fmt(x["cpu_pct"], 3), x["us_per_wakeup"]])
        if threads:
            rows.append([name, "**all threads**", sum(x["wakeups_per_s"] for x in threads), fmt(total, 3), ""])
    return md_table(["process", "thread", "wake-ups/s", "% of a core", "µs per wake-up"], rows, "llrrr")


def block_threads_idle(res: dict) -> str:
    r = measured(res, "resources")
    if not r:
        return MISSING
    return _process_threads(r["idle_threads"]) if "idle_threads" in r else _threads(r["daemon_idle_threads"])


def block_threads_100hz(res: dict) -> str:
    r = measured(res, "resources")
    if not r:
        return MISSING
    run = r["runs"][0]
    return _process_threads(run["threads"]) if "threads" in run else _threads(run["daemon_threads"])
