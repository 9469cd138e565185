"""mcu-bridge benchmarks: every figure is a comparison measured side by side
in the same run (absolute times drift on a shared machine; ratios hold).

    python benchmarks/run.py [--quick] [--only NAME ...] [--frames N] [--json FILE] [--before REF]

Measures (NAME): codec, latency, query, resources, throughput, fleet, ros2.
--quick runs in under two minutes here (shorter runs, fleet of 1 and 4);
--frames N caps the frame/query counts of the latency, query, resources
measures and of the fan-out (for smoke tests; the figures are then rough).
Prints a table per measure as it completes, a summary of the targets,
and, last, one JSON line with every figure. Progress goes to stderr.
--json FILE also writes that JSON, indented, to FILE: the date, the
machine (CPU model, cores, memory, kernel, load average before and after),
the versions (Python, Zenoh, msgspec, pyserial, the bridge and its git
commit) and every figure of every measure. `benchmarks/report.py` renders
RESULTS.md's tables and docs/benchmarks.md's tables from such a file.
--before REF also runs the daemon of git REF (git archive into a temporary
directory) beside the current one in `resources` and `query`, so a change
is measured before/after in the same run.
Exit status 1 if a measure failed (its JSON entry then holds "error").
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import codec  # noqa: E402
import fleet  # noqa: E402
import latency  # noqa: E402
import query  # noqa: E402
import resources  # noqa: E402
import ros2  # noqa: E402
import throughput  # noqa: E402
from _common import log, table  # noqa: E402


def _version(dist: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _dirty() -> bool | None:
    """Whether the measured code differs from the commit (None: git could
    not say). The results files are a run's output, not its input."""
    out = _git("status", "--porcelain", "--untracked-files=no", "--", ":(top)",
               ":(top,exclude)benchmarks/results.json", ":(top,exclude)benchmarks/dashboard-results.json")
    return None if out is None else bool(out)


def _git(*args: str) -> str | None:
    import subprocess

    try:
        out = subprocess.run(["git", *args], cwd=Path(__file__).resolve().parent, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def steal_seconds() -> float | None:
    """CPU time the hypervisor gave to others while this VM wanted it, all
    CPUs together, so far (/proc/stat "steal"): on a shared host it is what
    makes every pipeline of a run slower at once."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def machine_facts() -> dict:
    """Date, machine and versions: what a figure needs to be read later."""
    cpu_model = None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu_model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem_mb = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    mem_mb = int(line.split()[1]) // 1024
    except OSError:
        pass
    import mcu_bridge

    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": {
            "cpu_model": cpu_model,
            "cpus": os.cpu_count(),
            "mem_total_mb": mem_mb,
            "kernel": platform.release(),
            "platform": platform.platform(),
            "load_avg_start": [round(x, 2) for x in os.getloadavg()],
        },
        "versions": {
            "python": platform.python_version(),
            "eclipse-zenoh": _version("eclipse-zenoh"),
            "msgspec": _version("msgspec"),
            "pyserial": _version("pyserial"),
            "pyserial-asyncio": _version("pyserial-asyncio"),
            "mcu-bridge": mcu_bridge.__version__,
            "git_commit": _git("rev-parse", "HEAD"),
            # Changes to the code measured; the results files are this run's output, not its input.
            "git_dirty": _dirty(),
        },
    }


def codec_measure(quick: bool, frames: int | None) -> dict:
    count = frames or (50_000 if quick else 200_000)
    r = codec.measure(count, 3 if quick else 5)
    r["decode_json_vs_unpack"] = round(r["struct_unpack_fps"] / r["decode_json_fps"], 2)
    return r


def codec_render(r: dict) -> str:
    rows = [
        ["FrameDecoder.feed (4 KiB chunks)", r["decode_fps"], r["decode_vs_unpack"]],
        ["decode + msgspec JSON encode", r["decode_json_fps"], r["decode_json_vs_unpack"]],
        ["struct.unpack_from loop (floor)", r["struct_unpack_fps"], 1.0],
    ]
    return table(f"1. codec, {r['frames']:,} McuData frames (best of runs)", ["what", "frames/s", "x slower than floor"], rows)


#: In the order they run. The CPU ratios (resources, ros2) come before the
#: rate sweep and the fleet, which load the machine (64 bridges: a 1-minute
#: load average of 14) and leave it busy for a while after they end.
MEASURES = {
    "codec": (codec_measure, codec_render),
    "latency": (latency.measure, latency.render),
    "query": (query.measure, query.render),
    "resources": (resources.measure, resources.render),
    "ros2": (ros2.measure, ros2.render),
    "throughput": (throughput.measure, throughput.render),
    "fleet": (fleet.measure, fleet.render),
}


#: Issue #23's command target: delivery and reply, p50 and p99, against the command relay.
COMMAND_VS_RELAY = 1.15


def _target(value, met, detail: str | None = None, *, not_measured: str | None = None) -> dict:
    """`not_measured`: why this run cannot compare (its baseline had
    nothing to compare with); a target without a value and without it is
    missed (the bridge's own figure is what is missing)."""
    t = {"value": value, "met": bool(met) and value is not None}
    if detail:
        t["detail"] = detail
    if not_measured:
        t["not_measured"] = not_measured
    return t


def _ros2_targets(r2: dict) -> dict:
    """The two ROS 2 cost targets, each against `run` beside it: the worst
    of the firmware scenarios ros2.py ran (2025-11, and 2026-02 with its
    IMU and /tf), met only if every scenario met it."""
    scenarios = [r2] + ([r2["imu_tf"]] if isinstance(r2.get("imu_tf"), dict) else [])
    t = {}
    for key, met_key, limit, what in (
        ("no_reader_cpu_ratio", "no_reader_cpu_target_met", ros2.TARGET_NO_READER_CPU_RATIO, "no_reader"),
        ("cpu_ratio", "cpu_target_met", ros2.TARGET_CPU_RATIO, "all_read"),
    ):
        values = [x.get(key) for x in scenarios]
        worst = None if None in values else max(values)
        detail = ", ".join(f"{name} {v}x" for name, v in zip(("2025-11", "2026-02 +tf"), values))
        t[f"ros2_{what}_cpu_le_{limit:g}x_run"] = _target(
            worst, worst is not None and all(x.get(met_key) for x in scenarios), detail)
    return t


def targets(res: dict) -> dict:
    """Issue #23's targets, each a ratio against its baseline measured in
    the same run; a target whose measure did not run is left out."""
    from _common import ratio

    t = {}
    r2 = res.get("ros2")
    if r2 and "error" not in r2:
        t.update(_ros2_targets(r2))
    r = res.get("resources")
    if r and "error" not in r:
        runs = ", ".join(f"{x['vs_relay']}x" for x in r["runs"])
        t[f"data_cpu_100hz_le_{resources.TARGET_VS_RELAY:g}x_relay_every_run"] = _target(
            r["vs_relay_max"], r["vs_relay_target_met"], f"daemon/relay per run: {runs}")
    th = res.get("throughput")
    if th and "error" not in th:
        ours = th["sweeps"]["bridge_dropping"]["max_zero_loss_fps_first"]
        relay = th["sweeps"]["relay_dropping"]["max_zero_loss_fps_first"]
        t["loss_free_dropping_writer_ge_relay"] = _target(
            ratio(ours, relay), ours >= relay, f"{ours:,} vs the relay's {relay:,} frames/s (first attempt)",
            not_measured=None if relay else "the relay lost frames at its lowest rate: nothing to compare with")
    q = res.get("query")
    if q and "error" not in q:
        for what in ("deliver", "reply"):
            for p in ("p50", "p99"):
                # The command path's own key where query.py gives one, else
                # the same ratio from its figures.
                x = q.get(f"vs_relay_{what}_{p}_ratio")
                if x is None:
                    x = ratio(q["bridge"][what][f"{p}_us"], q["relay"][what][f"{p}_us"])
                t[f"command_{what}_{p}_le_{COMMAND_VS_RELAY:g}x_relay"] = _target(
                    x, x is not None and x <= COMMAND_VS_RELAY,
                    f"{q['bridge'][what][f'{p}_us']} vs the relay's {q['relay'][what][f'{p}_us']} µs")
    return t


def targets_render(t: dict) -> str:
    from report_sections.run import target_result

    rows = [[k, v["value"], target_result(v).upper() if target_result(v) == "missed" else target_result(v),
             "; ".join(x for x in (v.get("detail"), v.get("not_measured")) if x)] for k, v in t.items()]
    return table("targets (issue #23: each against its baseline in this run)", ["target", "value", "result", "measured"], rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a run under two minutes (shorter runs, fleet of 1 and 4)")
    ap.add_argument("--only", nargs="+", action="extend", choices=list(MEASURES), metavar="NAME",
                    help=f"run only these ({', '.join(MEASURES)})")
    ap.add_argument("--frames", type=int, help="cap frame/query counts (smoke tests)")
    ap.add_argument("--before", metavar="REF", help="also run the daemon of git REF beside the current one "
                    "(resources, query): before/after in the same run")
    ap.add_argument("--json", metavar="FILE", help="also write every figure, with date, machine and versions, to FILE")
    args = ap.parse_args(argv)
    names = [n for n in MEASURES if not args.only or n in args.only]
    if args.before:
        import _common

        _common.BEFORE_REF = args.before

    started = time.monotonic()
    results: dict = {"meta": {**machine_facts(), "quick": args.quick, "frames": args.frames, "measures": names,
                              "before_ref": args.before,
                              "before_commit": _git("rev-parse", args.before) if args.before else None}}
    failed = False
    steal: dict[str, float | None] = {}
    load_at: dict[str, float] = {}
    for name in names:
        fn, render = MEASURES[name]
        log(f"{name} ...")
        load_at[name] = round(os.getloadavg()[0], 2)
        t0 = time.monotonic()
        st0 = steal_seconds()
        try:
            r = fn(args.quick, args.frames)
            print(render(r), flush=True)
        except Exception as e:
            failed = True
            traceback.print_exc()
            r = {"error": f"{type(e).__name__}: {e}"}
            print(f"\n== {name}: FAILED: {r['error']} ==", flush=True)
        results[name] = r
        st1 = steal_seconds()
        steal[name] = round(st1 - st0, 2) if st0 is not None and st1 is not None else None
        log(f"{name} done in {time.monotonic() - t0:.1f} s")
    t = targets(results)
    results["targets"] = t  # (empty when no measure with a target ran)
    if t:
        print(targets_render(t))
    results["meta"]["machine"]["load_avg_end"] = [round(x, 2) for x in os.getloadavg()]
    results["meta"]["machine"]["steal_s"] = steal
    results["meta"]["machine"]["load_avg_1m_at_start_of"] = load_at
    results["meta"]["seconds"] = round(time.monotonic() - started, 1)
    print(f"\n(total {results['meta']['seconds']} s)")
    print(json.dumps(results, separators=(",", ":")), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1) + "\n")
        log(f"results written to {args.json}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
