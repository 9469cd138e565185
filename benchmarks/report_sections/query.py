"""Section 3 of RESULTS.md: query → serial latency of `inverse_kinematics`
against the command relay and a bare queryable, and where a command's
time goes inside the daemon (benchmarks/query.py).
"""

from __future__ import annotations

from .formatting import MISSING, fmt, md_table, measured


def block_query(res: dict) -> str:
    q = measured(res, "query")
    if not q:
        return MISSING
    b, z, rl, ll = q["bridge"], q["bare"], q.get("relay"), q.get("loop_relay")
    rows = [
        ["bridge: get → bytes at the pty master", b["queries"], b["errors"], b["deliver"]["p50_us"], b["deliver"]["p99_us"]],
        ["bridge: get → reply", "", "", b["reply"]["p50_us"], b["reply"]["p99_us"]],
    ]
    if rl:
        rows += [
            ["command relay: get → bytes at the pty master", rl["queries"], rl["errors"], rl["deliver"]["p50_us"], rl["deliver"]["p99_us"]],
            ["command relay: get → reply", "", "", rl["reply"]["p50_us"], rl["reply"]["p99_us"]],
        ]
    if ll:
        rows += [
            ["loop relay: get → bytes at the pty master", ll["queries"], ll["errors"], ll["deliver"]["p50_us"], ll["deliver"]["p99_us"]],
            ["loop relay: get → reply", "", "", ll["reply"]["p50_us"], ll["reply"]["p99_us"]],
        ]
    rows += [
        ["bare: get → queryable callback", z["queries"], z["errors"], z["deliver"]["p50_us"], z["deliver"]["p99_us"]],
        ["bare: get → reply", "", "", z["reply"]["p50_us"], z["reply"]["p99_us"]],
        ["**bridge/bare, delivery / reply**", "", "",
         f"**{fmt(q['deliver_p50_ratio'])} / {fmt(q['reply_p50_ratio'])}**",
         f"{fmt(q['deliver_p99_ratio'])} / {fmt(q['reply_p99_ratio'])}"],
    ]
    if rl:
        rows += [
            ["bridge/command relay, delivery / reply", "", "",
             f"{fmt(q['vs_relay_deliver_p50_ratio'])} / {fmt(q['vs_relay_reply_p50_ratio'])}", ""],
            ["command relay/bare, delivery", "", "", fmt(q["relay_vs_bare_deliver_p50_ratio"]), ""],
        ]
    if ll:
        for name, label in (("loop_relay_vs_relay", "loop relay/command relay: what the threading rules cost"),
                            ("vs_loop_relay", "bridge/loop relay: what the daemon's own code costs")):
            rows.append([f"{label}, delivery / reply", "", "",
                         f"{fmt(q[f'{name}_deliver_p50_ratio'])} / {fmt(q[f'{name}_reply_p50_ratio'])}",
                         f"{fmt(q[f'{name}_deliver_p99_ratio'])} / {fmt(q[f'{name}_reply_p99_ratio'])}"])
    return md_table(["path", "queries", "errors", "p50", "p99"], rows)


def block_query_profile(res: dict) -> str:
    q = measured(res, "query")
    if not q or "stamped" not in q:
        return MISSING
    if "stamped_before" in q:
        before = {x["span"]: x for x in q["stamped_before"]["profile"]}
        rows = [[x["span"], x["n"], x["p50_us"], x["p90_us"], before.get(x["span"], {}).get("p50_us")]
                for x in q["stamped"]["profile"]]
        return md_table(["span", "queries", "p50 µs", "p90 µs", f"p50 µs, daemon of `{q['before_ref']}`"], rows)
    rows = [[x["span"], x["n"], x["p50_us"], x["p90_us"]] for x in q["stamped"]["profile"]]
    return md_table(["span", "queries", "p50 µs", "p90 µs"], rows)
