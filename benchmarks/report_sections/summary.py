"""The summary table of docs/benchmarks.md: each measure of mcu-bridge
beside its baseline in the same run, one row per measure.
"""

from __future__ import annotations

from .fleet import kept_up
from .formatting import MISSING, fmt, md_table, measured, pct, span


def block_readme(res: dict) -> str:
    rows = []
    c = measured(res, "codec")
    if c:
        rows.append(["decode, 116-byte frames", f"{c['decode_fps']:,} frames/s; {c['decode_json_fps']:,} with JSON",
                     f"`struct.unpack_from` loop: {c['struct_unpack_fps']:,}/s"])
    lat = measured(res, "latency")
    if lat and {"100hz", "1000hz"} <= set(lat):
        a, b = lat["100hz"], lat["1000hz"]
        rows.append(["serial → subscriber p50, 100 Hz / 1 kHz",
                     f"{fmt(a['p50_ratio'])}x / {fmt(b['p50_ratio'])}x a bare Zenoh publisher",
                     f"like-for-like relay: {fmt(a.get('relay_p50_ratio'))}x / {fmt(b.get('relay_p50_ratio'))}x a bare publisher; "
                     f"mcu-bridge / relay: {fmt(a.get('bridge_vs_relay_p50'))}x / {fmt(b.get('bridge_vs_relay_p50'))}x"])
    r = measured(res, "resources")
    if r:
        runs = r["runs"]
        rows.append([f"CPU at 100 Hz, {len(runs)} runs", span([x["daemon_cpu_pct"] for x in runs], unit=" %") + " of one core",
                     f"relay: {span([x['relay_cpu_pct'] for x in runs], unit=' %')} "
                     f"(mcu-bridge / relay: {span([x['vs_relay'] for x in runs], unit='x')}); bare publisher: "
                     f"{span([x['bare_cpu_pct'] for x in runs], unit=' %')}"])
        idle = r["idle_cpu_pct"]
        rows.append(["CPU idle (connected, no frames)", pct(idle["bridge"]),
                     f"relay: {pct(idle.get('relay'))}; bare publisher: {pct(idle.get('bare'))}"])
        rows.append(["memory", f"{fmt(r['daemon_peak_rss_mb'])} MB peak RSS", f"bare publisher: {fmt(r['bare_peak_rss_mb'])} MB"])
    th = measured(res, "throughput")
    if th:
        sw = th["sweeps"]
        rows.append(["loss-free rate, blocking pty writer (first attempt): the daemon never loses what it read", f"{sw['bridge']['max_zero_loss_fps_first']:,} frames/s",
                     f"relay: {sw['relay']['max_zero_loss_fps_first']:,}/s; bare publisher: {sw['bare']['max_zero_loss_fps_first']:,}/s"])
        if "bridge_dropping" in sw:
            rows.append(["loss-free rate, dropping (firmware-like) writer (first attempt)",
                         f"{sw['bridge_dropping']['max_zero_loss_fps_first']:,} frames/s",
                         f"relay: {sw['relay_dropping']['max_zero_loss_fps_first']:,}/s"
                         + ("" if sw["relay_dropping"]["max_zero_loss_fps_first"] else
                            " (it lost frames at its lowest rate: this run does not compare them)")])
    q = measured(res, "query")
    if q:
        rows.append(["command p50: get → bytes at the MCU / → reply",
                     f"{fmt(q['bridge']['deliver']['p50_us'])} / {fmt(q['bridge']['reply']['p50_us'])} µs "
                     f"({fmt(q['deliver_p50_ratio'])}x / {fmt(q['reply_p50_ratio'])}x)",
                     f"bare get → queryable: {fmt(q['bare']['deliver']['p50_us'])} / {fmt(q['bare']['reply']['p50_us'])} µs"
                     + (f"; command relay: {fmt(q['relay']['deliver']['p50_us'])} / {fmt(q['relay']['reply']['p50_us'])} µs"
                        if q.get("relay") else "")
                     + (f"; loop relay (the command relay under the daemon's threading rules): "
                        f"{fmt(q['loop_relay']['deliver']['p50_us'])} / {fmt(q['loop_relay']['reply']['p50_us'])} µs"
                        if q.get("loop_relay") else "")])
    fl = measured(res, "fleet")
    if fl:
        ran = [n for n in fl if n.isdigit() and "error" not in fl[n]["bridge"]]
        clean = [n for n in ran if kept_up(fl[n]["bridge"])]
        for n in sorted({max(clean, key=int, default=None), max(ran, key=int, default=None)} - {None}, key=int):
            b, z = fl[n]["bridge"], fl[n]["bare"]
            zs = (f"{fmt(z['received_fps'])} received, {z['lost']} lost on the way, p50 {fmt(z['latency']['p50_us'])} µs"
                  if "error" not in z else "failed")
            if n in clean:
                label = (" (the largest size run; every size kept up)" if set(clean) == set(ran)
                         else " (the largest fleet that kept up)")
            else:
                label = ""
            rows.append([f"{n} bridges behind one router" + label,
                         f"{fmt(b['received_fps'])} of {b['expected_fps']:,} frames/s received"
                         + ("" if n in clean else " (behind: it did not keep up)")
                         + f", {b['lost']} lost on the way, p50 {fmt(b['latency']['p50_us'])} µs",
                         f"{n} bare publishers: {zs}"])
    if not rows:
        return MISSING
    m = res["meta"]
    table = md_table(["measure", "mcu-bridge", "baseline in the same run"], rows, "lll")
    return table + f"\n\n(Generated by `benchmarks/report.py` from `benchmarks/results.json`: the run of {m['date']}.)"
