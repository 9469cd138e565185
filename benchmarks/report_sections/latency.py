"""Section 2 of RESULTS.md: serial → subscriber latency of the bridge, the
relay, the pty floor and a bare publisher (benchmarks/latency.py).
"""

from __future__ import annotations

from .formatting import MISSING, fmt, md_table, measured


def block_latency(res: dict) -> str:
    lat = measured(res, "latency")
    if not lat:
        return MISSING
    rows = []
    for name, v in lat.items():
        hz = name.replace("hz", " Hz")
        for kind in ("bridge", "relay", "pty_floor", "bare"):
            x = v.get(kind)
            if not x:
                continue
            L = x["latency"]
            pty = kind != "bare"
            rows.append([f"{hz} {kind}", x["sent"], x["lost"], L["p50_us"], L["p99_us"],
                         x["to_rx"]["p50_us"] if pty else None, x["from_rx"]["p50_us"] if pty else None])
        rows.append([f"**{hz} bridge/bare**", "", "", f"**{fmt(v['p50_ratio'])}**", fmt(v["p99_ratio"]), "", ""])
        if "bridge_vs_relay_p50" in v:
            rows.append([f"{hz} bridge/relay", "", "", fmt(v["bridge_vs_relay_p50"]), fmt(v["bridge_vs_relay_p99"]), "", ""])
        rows.append([f"{hz} pty_floor/bare", "", "", fmt(v["floor_p50_ratio"]), fmt(v["floor_p99_ratio"]), "", ""])
    return md_table(["scenario", "frames", "lost", "p50", "p99", "pty→read p50", "read→sub p50"], rows)
