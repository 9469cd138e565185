"""The run itself and the targets it was held to: the head of RESULTS.md
(when, on what machine, under what load, with which versions).
"""

from __future__ import annotations

from .formatting import MISSING, fmt, md_table


def target_result(t: dict) -> str:
    """met, missed, or not measured: its baseline had nothing to compare
    with (`not_measured` says why). A target whose own figure is missing is
    missed."""
    return "met" if t["met"] else ("not measured" if t.get("not_measured") else "missed")


def block_run(res: dict) -> str:
    m = res["meta"]
    mach, ver = m.get("machine", {}), m.get("versions", {})
    load = f"{fmt(mach.get('load_avg_start', [None])[0])} at the start, {fmt((mach.get('load_avg_end') or [None])[0])} at the end"
    kind = "quick" if m.get("quick") else "full"
    commit = (ver.get("git_commit") or "?")[:10] + (" (with uncommitted changes)" if ver.get("git_dirty") else "")
    return "\n".join([
        f"- run: `benchmarks/run.py` ({kind}), {m['date']}, {fmt(m.get('seconds'))} s, commit {commit}",
        f"- machine: {mach.get('cpus')} × {mach.get('cpu_model')}, {fmt(mach.get('mem_total_mb'))} MB, Linux {mach.get('kernel')}",
        f"- load: 1-minute load average {load} (the run's own sweeps and fleet load the machine; other work may have shared it)",
        *(["- 1-minute load average as each measure started: "
           + ", ".join(f"{k} {fmt(v)}" for k, v in mach["load_avg_1m_at_start_of"].items())]
          if mach.get("load_avg_1m_at_start_of") else []),
        *(["- CPU time the hypervisor gave to other machines while this one wanted it (steal), per measure: "
           + ", ".join(f"{k} {fmt(v)} s" for k, v in mach["steal_s"].items())] if mach.get("steal_s") else []),
        "- versions: " + ", ".join(f"{k} {v}" for k, v in ver.items() if k not in ("git_commit", "git_dirty") and v),
    ])


def block_targets(res: dict) -> str:
    t = res.get("targets")
    if not t:
        return MISSING
    result = {"met": "met", "missed": "**missed**", "not measured": "not measured"}
    rows = [[f"`{k}`", fmt(v["value"]), result[target_result(v)]] for k, v in t.items()]
    if any("detail" in v for v in t.values()):  # what each ratio was made of (results files since the #23 targets)
        rows = [row + ["; ".join(x for x in (v.get("detail"), v.get("not_measured")) if x)]
                for row, v in zip(rows, t.values())]
        return md_table(["target", "this run", "result", "measured in this run"], rows, "lrll")
    return md_table(["target", "this run", "result"], rows, "lrl")
