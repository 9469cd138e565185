"""The ROS 2 section of RESULTS.md and the ROS 2 table of docs/benchmarks.md:
what `--ros2` costs against `run` beside it, per firmware scenario
(benchmarks/ros2.py).
"""

from __future__ import annotations

from .formatting import MISSING, fmt, md_table, measured, pct, verdict


def _ros2_scenarios(r: dict) -> list[tuple[str, dict]]:
    """(name, figures) of each firmware scenario `ros2.py` ran: 2025-11
    frames at the top level, 2026-02 frames with publish_tf under imu_tf."""
    out = [("2025-11", r)]
    if isinstance(r.get("imu_tf"), dict):
        out.append(("2026-02 +tf", r["imu_tf"]))
    return out


def _topics(x: dict) -> str:
    published = (x.get("ros2_odom") or {}).get("published")
    return fmt(len(published)) if published else "–"


def _target(x: dict, target_key: str, met_key: str) -> str:
    """"at most 2x: met" when the run recorded its threshold, else just
    whether it was met (older results files hold only the flag)."""
    t = x.get(target_key)
    return (f"at most {t:g}x: " if t is not None else "") + verdict(x.get(met_key))


def _lat(x: dict, path: str, q: str = "p50_us"):
    return ((x.get(path) or {}).get("latency") or {}).get(q)


def _cpu(x: dict, path: str):
    return (x.get(path) or {}).get("cpu_pct")


def _ros2_run(r: dict) -> str:
    rate = f"at {fmt(r['rate_hz'], 0)} Hz, " if r.get("rate_hz") else ""
    return f"{rate}{fmt(r.get('frames'))} frames over {fmt(r.get('seconds'))} s per scenario, one run each"


def ros2_cpu_split(r: dict) -> dict | None:
    """What `--ros2` adds to the daemon's CPU with 2025-11 frames, and how
    much of it the in-process conversion cost accounts for at the frame
    rate of the run (µs per frame x frames/s = µs of CPU per second)."""
    c = r.get("cdr_cost") or {}
    plain, ros2 = _cpu(r, "plain"), _cpu(r, "ros2_native")
    if None in (plain, ros2, c.get("ours_us")) or not r.get("seconds") or not r.get("frames"):
        return None
    added = ros2 - plain
    fps = r["frames"] / r["seconds"]
    conversion = c["ours_us"] * fps / 1e4  # % of one core
    return {"added_pct": added, "conversion_pct": conversion, "share": conversion / added if added > 0 else None}


def block_ros2(res: dict) -> str:
    r = measured(res, "ros2")
    if not r:
        return MISSING
    cpu, lat = [], []
    # Results files since the no-reader daemon ran beside the other two have its column.
    no_reader = any("no_reader_cpu_ratio" in x for _, x in _ros2_scenarios(r))
    for tag, x in _ros2_scenarios(r):
        row = [tag, _topics(x), pct(_cpu(x, "plain")), pct(_cpu(x, "ros2_native")), fmt(x.get("cpu_ratio")),
               _target(x, "cpu_ratio_target", "cpu_target_met")]
        if no_reader:
            row += [pct(_cpu(x, "ros2_no_reader")), fmt(x.get("no_reader_cpu_ratio")),
                    _target(x, "no_reader_cpu_ratio_target", "no_reader_cpu_target_met")]
        cpu.append(row)
        odom = x.get("ros2_odom") or {}
        lat.append([tag, *(f"{fmt(_lat(x, p))} / {fmt(_lat(x, p, 'p99_us'))}" for p in ("plain", "ros2_native", "ros2_odom")),
                    fmt(x.get("odom_vs_native_p50")), _target(x, "latency_ratio_target", "latency_target_met"),
                    f"{fmt(odom.get('unmatched'))} / {fmt(odom.get('stamp_mismatch'))}"])
    parts = [f"Daemon CPU, {_ros2_run(r)}:", "",
             md_table(["scenario", "ROS topics", "CPU `run`", "CPU `run --ros2`", "`--ros2` / `run`", "target"]
                      + (["CPU `run --ros2`, no ROS reader", "no reader / `run`", "target"] if no_reader else []), cpu,
                      "lrrrrl" + ("rrl" if no_reader else "")),
             "", "Serial → subscriber latency, µs:", "",
             md_table(["scenario", "p50 / p99 `run` data", "p50 / p99 `--ros2` data", "p50 / p99 odom",
                       "odom / same daemon's data, p50", "target", "odom samples unmatched / stamp mismatches"], lat,
                      "lrrrrll")]
    c = r.get("cdr_cost")
    if c:
        # The bridge's own encoding: precompiled layouts since the run that
        # also timed the templates (`templates_us`); before it, the templates.
        if "templates_us" in c:
            ours = [["odom + joint_states + system, precompiled layouts (the bridge)", fmt(c.get("ours_us"))],
                    ["the same with rosbags templates + reused buffers", fmt(c.get("templates_us"))]]
        else:
            ours = [["odom + joint_states + system, templates + reused buffers", fmt(c.get("ours_us"))]]
        parts += ["", md_table([f"per-frame conversion cost, {fmt(c.get('frames'))} frames in-process", "µs per frame"], [
            *ours,
            ["the same with rosbags serialize_cdr (fresh buffers)", fmt(c.get("serialize_cdr_us"))],
            ["native path: msgspec JSON encode of the McuData", fmt(c.get("json_us"))],
        ])]
    split = ros2_cpu_split(r)
    if split:
        share = f" ({100 * split['share']:.0f} % of it)" if split["share"] is not None else ""
        parts += ["", f"With 2025-11 frames `--ros2` adds {split['added_pct']:.2f} points of a core; the conversion, "
                  f"at its in-process cost per frame and this run's frame rate, accounts for "
                  f"{split['conversion_pct']:.2f} points{share}; the rest is the other work of the ROS path "
                  "(the extra samples' puts and their transmission)."]
    return "\n".join(parts)


def block_readme_ros2(res: dict) -> str:
    """The ROS 2 table of docs/benchmarks.md: what `run --ros2` costs
    against `run` beside it, per scenario, with the targets it was held to."""
    r = measured(res, "ros2")
    if not r:
        return MISSING
    sc = _ros2_scenarios(r)
    names = {"2025-11": "2025-11 frames", "2026-02 +tf": "2026-02 frames and `publish_tf`"}

    def each(render) -> str:
        return "; ".join(f"{render(x)} with {names[tag]} ({_topics(x)} ROS topics)" for tag, x in sc)

    def targets(target_key: str, met_key: str) -> str:
        t = next((x.get(target_key) for _, x in sc if x.get(target_key) is not None), None)
        return (f"at most {t:g}x — " if t is not None else "") + "; ".join(f"{tag}: {verdict(x.get(met_key))}" for tag, x in sc)

    def times(v) -> str:
        return "–" if v is None else f"{fmt(v)}x"

    rows = [
        ["daemon CPU, against `run` beside it",
         each(lambda x: f"{times(x.get('cpu_ratio'))} ({pct(_cpu(x, 'ros2_native'))} vs {pct(_cpu(x, 'plain'))} of a core)"),
         targets("cpu_ratio_target", "cpu_target_met")],
        ["serial → subscriber p50 of `agent/odom`, against the same daemon's `<p>/data`",
         each(lambda x: f"{times(x.get('odom_vs_native_p50'))} ({fmt(_lat(x, 'ros2_odom'))} vs {fmt(_lat(x, 'ros2_native'))} µs; "
                        f"`run` beside it: {fmt(_lat(x, 'plain'))} µs)"),
         targets("latency_ratio_target", "latency_target_met")],
    ]
    c = r.get("cdr_cost")
    if c:
        rows.append(["conversion + CDR per frame (odom, joint_states, system)",
                     f"{fmt(c.get('ours_us'))} µs (rosbags' `serialize_cdr` with fresh buffers: {fmt(c.get('serialize_cdr_us'))} µs; "
                     f"the native JSON encode: {fmt(c.get('json_us'))} µs)", ""])
    return md_table([_ros2_run(r), "`run --ros2`", "target"], rows, "lll") + (
        f"\n\n(Generated by `benchmarks/report.py` from `benchmarks/results.json`: the run of {res['meta']['date']}.)")
