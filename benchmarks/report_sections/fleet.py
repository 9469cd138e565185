"""Sections 6 and 7 of RESULTS.md: a fleet of bridges behind one router
(benchmarks/fleet.py), and the model of what one router carries built on
the fleets that kept up.
"""

from __future__ import annotations

from .formatting import MISSING, fmt, md_table, measured, span


def block_fleet(res: dict) -> str:
    fl = measured(res, "fleet")
    if not fl:
        return MISSING
    rows = []
    for n, v in fl.items():
        for kind in ("bridge", "bare"):
            x = v[kind]
            if "error" in x:
                rows.append([f"N={n} {kind}", 100 * int(n), "", f"failed: {x['error'][:80]}", "", "", "", "", "", "", "", ""])
                continue
            sims = x.get("simulators")
            rows.append([f"N={n} {kind}", x["expected_fps"], x.get("published_fps"), x["received_fps"], x["lost"],
                         f"{x['per_robot_fps_min']:.0f}–{x['per_robot_fps_max']:.0f}", x["latency"]["p50_us"],
                         x["latency"]["p99_us"], x["senders_cpu_pct"], x["router_cpu_pct"], x.get("simulators_cpu_pct"),
                         f"{sims['frames_dropped']} / {sims['ticks_skipped']}" if sims else None])
    return md_table(["fleet", "expected/s", "decoded/s (daemons)", "received/s", "lost", "per robot/s", "p50 µs", "p99 µs",
                     "senders % core", "router % core", "simulators % core", "simulators: dropped / skipped"], rows)


def kept_up(x: dict) -> bool:
    """A fleet size the bridges carried: nothing lost and (nearly) every
    frame of the window received. Frames delivered late are not lost, but
    a fleet that receives less than it should is behind, not fine."""
    return ("error" not in x and x.get("lost", 1) == 0 and bool(x.get("received_fps"))
            and x["received_fps"] >= 0.99 * x["expected_fps"])


def fleet_model(res: dict) -> dict | None:
    """What one router carries, from the measured fleet: payload size,
    messages/s and bytes/s at 100 Hz x N robots, and the router's CPU per
    message: measured in every fleet of 16 or more (bridges or bare
    publishers) that kept up (`kept_up`), and planned with the highest."""
    fl = measured(res, "fleet")
    if not fl:
        return None
    payload = (measured(res, "codec") or {}).get("payload_bytes")
    points = []
    for n, v in fl.items():
        if not n.isdigit() or not isinstance(v, dict):
            continue
        for kind in ("bridge", "bare"):
            x = v.get(kind)
            if isinstance(x, dict) and int(n) >= 16 and kept_up(x) and (u := _router_us_per_msg(x)):
                points.append((u, int(n), kind, x))
    if not points:
        return None
    u, n, kind, x = max(points, key=lambda p: p[0])
    return {"robots": n, "kind": kind, "received_fps": x["received_fps"], "router_cpu_pct": x["router_cpu_pct"],
            "router_us_per_msg": u, "payload": payload, "spread": [p[0] for p in points]}


def _router_us_per_msg(x: dict) -> float | None:
    return 1e6 * (x["router_cpu_pct"] / 100) / x["received_fps"] if x.get("received_fps") else None


def block_fleet_model(res: dict) -> str:
    m = fleet_model(res)
    if m is None:
        return MISSING
    p = m["payload"]
    mean = p["mean"] if p else None
    lines = []
    if p:
        lines.append(f"- payload: {p['min']}–{p['max']} bytes of JSON (mean {mean:.0f}), measured over the "
                     f"{p['frames']} template frames, plus an attachment of about {p['attachment']} bytes")
    if len(m["spread"]) > 1:
        lines.append(f"- router CPU per message in every fleet of 16 or more, bridges or bare publishers, that kept up: "
                     f"{span(m['spread'], 1)} µs")
    who = "bridges" if m["kind"] == "bridge" else "bare publishers"
    lines.append(f"- planned with the highest of them: {m['robots']} {who}, {fmt(m['received_fps'])} messages/s through "
                 f"the router at {fmt(m['router_cpu_pct'])} % of one core: {fmt(m['router_us_per_msg'])} µs of router CPU "
                 "per message (one publisher in, one subscriber out)")
    if m["router_us_per_msg"]:
        per_core = 1e6 / m["router_us_per_msg"]
        lines.append(f"- at that cost one router core forwards about {per_core:,.0f} messages/s: "
                     f"{per_core / 100:,.0f} robots at 100 Hz with one subscriber each")
    if mean:
        rows = []
        for n in (1, 16, 64, 256, 1000):
            msgs = 100 * n
            mbit = msgs * (mean + (p["attachment"] if p else 0)) * 8 / 1e6
            cpu = msgs * m["router_us_per_msg"] / 1e4 if m["router_us_per_msg"] else None
            rows.append([n, msgs, f"{mbit:,.1f}", f"{cpu:,.0f} %" if cpu is not None else "–"])
        lines.append("")
        lines.append(md_table(["robots at 100 Hz", "messages/s into the router", "Mbit/s of payload",
                               "router CPU at the measured cost (% of one core)"], rows))
    return "\n".join(lines)
