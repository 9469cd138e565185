"""Section 5 of RESULTS.md: the rate sweep, the loss-free rates and the
fan-out at 1,000 Hz (benchmarks/throughput.py).
"""

from __future__ import annotations

from .formatting import MISSING, md_table, measured


def block_sweep(res: dict) -> str:
    th = measured(res, "throughput")
    if not th:
        return MISSING
    rows = []
    for name, sw in th["sweeps"].items():
        for s in sw["steps"]:
            for k, a in enumerate(s["attempts"]):
                rows.append([f"{name} {s['target_fps']:,}/s" + (" (2nd attempt)" if k else ""), sw["writer"], a["written"],
                             a["dropped"] if sw["writer"] == "dropping" else None, a["decoded"], a["received"], a["lost"],
                             a["p50_us"], a["sender_cpu_pct"]])
        f = sw.get("flat_out")
        if f:
            rows.append([f"{name} flat out ({f['write_fps']:,}/s written)", sw["writer"], f["written"], None, f["decoded"],
                         f["received"], f["lost"], None, f["sender_cpu_pct"]])
    return md_table(["step", "pty writer", "written", "dropped at the pty", "decoded", "received", "lost", "p50 µs",
                     "sender % core"], rows, "llrrrrrrr")


def block_loss_free(res: dict) -> str:
    th = measured(res, "throughput")
    if not th:
        return MISSING
    rows = [[name, sw["writer"], sw["max_zero_loss_fps_first"], sw["max_zero_loss_fps"]] for name, sw in th["sweeps"].items()]
    return md_table(["sender", "pty writer", "first attempt", "with one retry"], rows, "llrr")


def block_fanout(res: dict) -> str:
    th = measured(res, "throughput")
    if not th:
        return MISSING
    rows = []
    for n, v in th["fanout_1000hz"].items():
        b, z = v["bridge"], v["bare"]
        rows.append([n, b["latency"]["p50_us"], z["latency"]["p50_us"], v["p50_ratio"], v["bridge_p50_vs_1_sub"],
                     f"{b['lost']} / {z['lost']}", b["cpu_pct"]])
    return md_table(["subscribers", "bridge p50", "bare p50", "p50 ratio", "bridge p50 vs 1 subscriber",
                     "lost (bridge / bare)", "daemon % core"], rows)
