"""The before/after section of RESULTS.md: the daemon of `run.py --before
REF` against this run's, measured in the same run.
"""

from __future__ import annotations

from .formatting import MISSING, fmt, md_table, measured, pct


def block_before_after(res: dict) -> str:
    """The daemon of `run.py --before REF` against the current one, measured
    in the same run (resources: at once, interleaved; query: one after the other)."""
    r, q = measured(res, "resources"), measured(res, "query")
    if not r and not q:
        return MISSING
    ref = (r or {}).get("before_ref") or (q or {}).get("before_ref")
    if not ref:
        return "(this results file has no `--before` run)"
    rows = []
    if r and r.get("before_ref"):
        idle = r["idle_cpu_pct"]
        rows.append(["CPU idle, % of one core", pct(idle.get("bridge_before")), pct(idle["bridge"]),
                     f"relay: {pct(idle.get('relay'))}"])
        for i, x in enumerate(r["runs"], 1):
            rows.append([f"CPU at 100 Hz, run {i}", pct(x.get("before_cpu_pct")), pct(x["daemon_cpu_pct"]),
                         f"relay: {pct(x['relay_cpu_pct'])}"])
        fc, fb = r.get("frame_costs"), r.get("frame_costs_before")
        if fc and fb:
            rows.append(["one frame's CPU on the event-loop thread, p50 µs", fmt(fb[-1]["p50_us"]), fmt(fc[-1]["p50_us"]), ""])
    if q and q.get("before_ref"):
        bb, b, z = q["bridge_before"], q["bridge"], q["bare"]
        rows.append(["command p50, get → bytes at the pty, µs", fmt(bb["deliver"]["p50_us"]), fmt(b["deliver"]["p50_us"]),
                     f"bare get → callback: {fmt(z['deliver']['p50_us'])}"])
        rows.append(["command p50, get → reply, µs", fmt(bb["reply"]["p50_us"]), fmt(b["reply"]["p50_us"]),
                     f"bare get → reply: {fmt(z['reply']['p50_us'])}"])
    commit = res.get("meta", {}).get("before_commit")
    ref = f"{ref}` ({commit[:10]})" if commit else f"{ref}`"
    return f"Before = the daemon of `{ref}, after = the daemon of this run's commit, in the same run.\n\n" + md_table(
        ["figure", "before", "after", "baseline (same run)"], rows, "lrrl")
