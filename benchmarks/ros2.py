"""What `--ros2` costs: CPU of the daemon and serial -> subscriber latency
at 100 Hz, with ROS 2 on against without, side by side in one run.

    python benchmarks/ros2.py [--quick] [--frames N]

Three daemons run at once on their own ptys, fed the same frames at 100 Hz,
interleaved (a third of a period apart), so noise on the machine hits all
alike: `plain` (`run`), `ros2` (`run --ros2` with every ROS topic read: on
each McuData it also publishes agent/odom, joint_states and agent/system as
CDR with rmw_zenoh attachments) and `idle` (`run --ros2` with no ROS reader:
its topics are in the graph, but a topic nobody subscribes to is neither
converted nor put). One subscriber process (client mode, connected to the
three daemons) records the three <p>/data keys and every rmw_zenoh topic
key of `ros2`. Twice: with 2025-11 frames (three ROS topics per frame, the
issue's case) and with 2026-02 frames and publish_tf (six: also agent/imu,
agent/mag, /tf).

Latency = CLOCK_MONOTONIC in the subscriber's callback minus CLOCK_MONOTONIC
just before the frame was written to the pty master. A ROS sample carries
no sequence number of the frame: an agent/odom sample is matched through
its attachment's sequence number (the bridge counts McuData frames the same
way for <p>/data and for each ROS topic) to the native sample of the same
frame from the same daemon, and its stamp is checked against that sample's
rx_ns. CPU: every live thread's /proc/<pid>/task/*/schedstat run time over
the run (ns resolution; utime+stime count 10 ms ticks, a coarse grain for
a few percent of a core over a quick run's seconds), % of one core.

Also, in this process: the per-frame cost of the ROS conversion and CDR
serialization as the bridge does it (precompiled layouts, encoders.py),
against rosbags templates filled in place into reused buffers, against
rosbags' own `serialize_cdr` (a fresh buffer per message) and against the
native path's msgspec JSON encode of the same McuData.

Targets: with every ROS topic read `--ros2` costs at most 1.4x the CPU of
`run` (ros2/plain <= 1.4), with no ROS reader at most 1.1x (idle/plain),
and the ROS p50 is within 1.5x of the native <p>/data p50.
"""

from __future__ import annotations

import random
import sys
import threading
import time

from _common import (
    Procs,
    cpu_ns,
    json,
    lat_stats,
    log,
    module_main,
    ratio,
    script,
    table,
)
from _pty import Pty
from _pubsub import BridgeSource

RATE = 100.0
FIRST = 1000
# The targets, recorded with each result so the report states the
# threshold a figure was held to instead of typing it in.
TARGET_CPU_RATIO = 1.4  # every ROS topic read
TARGET_NO_READER_CPU_RATIO = 1.1
TARGET_P50_RATIO = 1.5


def _cdr_cost(n: int) -> dict:
    import msgspec

    from mcu_bridge.ros2 import messages as m
    from mcu_bridge.ros2.encoders import McuDataEncoders, stamp
    from mcu_bridge.sim.random_frames import random_data

    rng = random.Random(1)
    frames = [random_data(rng, 10) for _ in range(256)]
    msgs = m.McuDataMessages()
    writers = [(m.CdrWriter(t.type_name), getattr(msgs, f"fill_{k}")) for t, k in
               ((m.ODOM, "odom"), (m.JOINT_STATES, "joint_states"), (m.SYSTEM, "system"))]
    encoders = McuDataEncoders()
    joints = encoders.joint_states
    ts = m.typestore()
    names = [m.ODOM.type_name, m.JOINT_STATES.type_name, m.SYSTEM.type_name]
    enc = msgspec.json.Encoder()

    # Short rounds, the four interleaved, best of each: a shared machine's
    # noise hits all alike and the minimum is what the code itself costs.
    rounds = 10
    per = max(1, n // rounds)

    def ours():
        odom, system = encoders.odom.encode, encoders.system.encode
        for i in range(per):
            d = frames[i & 255]
            sec, nsec = stamp(i)
            joints.integrate(d)
            odom(d, sec, nsec)
            joints.encode(d, sec, nsec)
            system(d, sec, nsec)

    def templates():
        for i in range(per):
            d = frames[i & 255]
            for w, fill in writers:
                w.serialize(fill(d, i))

    def library():
        for i in range(per):
            d = frames[i & 255]
            for (_, fill), name in zip(writers, names):
                ts.serialize_cdr(fill(d, i), name)

    def native():
        for i in range(per):
            enc.encode(frames[i & 255])

    fns = {"ours": ours, "templates": templates, "library": library, "native": native}
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(rounds):
        for key, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            best[key] = min(best[key], (time.perf_counter() - t0) / per * 1e6)

    return {"frames": per * rounds, "ours_us": round(best["ours"], 2), "templates_us": round(best["templates"], 1),
            "serialize_cdr_us": round(best["library"], 1), "json_us": round(best["native"], 1)}


def _match_ros(sent: dict[int, int], native: dict, ros: dict) -> tuple[list[int], int, int]:
    """Latencies of the ROS samples. The bridge counts McuData frames in the
    attachment of <p>/data and of each ROS topic alike, so a ROS sample's
    attachment seq names the native sample, hence the frame, it came with;
    its stamp must then be that sample's rx_ns (checked, counted)."""
    frame_of = {a: (seq, rx) for seq, a, rx in zip(native["seq"], native["aseq"], native["rx_ns"])}
    lat, unmatched, stamp_mismatch = [], 0, 0
    for t, a, rx in zip(ros["mono"], ros["aseq"], ros["rx_ns"]):
        seq, native_rx = frame_of.get(a, (None, None))
        if seq is None or seq not in sent:
            unmatched += 1
            continue
        if rx != native_rx:
            stamp_mismatch += 1
        lat.append(t - sent[seq])
    return lat, unmatched, stamp_mismatch


def imu_frames(n: int = 256) -> list[bytes]:
    """2026-02 McuData frames (188 bytes, with the IMU block), random values."""
    import msgspec

    from mcu_bridge.protocol import McuAxis, McuImuData, encode_frame
    from mcu_bridge.sim.firmware import f32
    from mcu_bridge.sim.random_frames import random_data

    rng = random.Random(2)

    def ax(lo, hi):
        return McuAxis(f32(rng.uniform(lo, hi)), f32(rng.uniform(lo, hi)), f32(rng.uniform(lo, hi)))

    out = []
    for i in range(n):
        imu = McuImuData(ax(-20, 20), ax(0, 1), ax(-5, 5), ax(0, 1), ax(-60, 60), ax(0, 1))
        out.append(encode_frame(msgspec.structs.replace(random_data(rng, i, bound=50.0), imu=imu)))
    return out


def _ros_topics(publish_tf: bool, imu: bool):
    from mcu_bridge.ros2 import messages as m

    return [m.ODOM, m.JOINT_STATES, m.SYSTEM] + ([m.TF] if publish_tf else []) + ([m.IMU, m.MAG] if imu else [])


def _trio(count: int, *, imu: bool, publish_tf: bool, tmp: str) -> dict:
    """`run`, `run --ros2` with every topic read and `run --ros2` with no
    ROS reader side by side on `count` frames at 100 Hz."""
    from mcu_bridge.ros2 import messages as m
    from mcu_bridge.ros2.names import data_keyexpr, fully_qualified

    domain = random.Random().randrange(1, 200)
    ros_keys = [data_keyexpr(domain, fully_qualified("/", t.name), t.type_name, m.type_hash(t.type_name))
                for t in _ros_topics(publish_tf, imu)]
    odom_key = ros_keys[0]
    conf = f"{tmp}/ros2-{domain}.toml"
    with open(conf, "w") as f:
        f.write(f"[ros2]\npublish_tf = {'true' if publish_tf else 'false'}\n")
    # The daemons end before their ptys close: a daemon that outlived its pty
    # would retry /dev/pts/N, which the kernel hands to the next pty made on
    # this machine (a test's simulator), and send it a stop.
    with Pty() as pty_a, Pty() as pty_b, Pty() as pty_c, Procs() as procs:
        if imu:
            pty_a.frames = pty_b.frames = pty_c.frames = imu_frames()
        ros_args = ("--config", conf, "--ros2", "--ros2-domain-id", str(domain))
        plain = BridgeSource(procs, pty_a)
        ros2 = BridgeSource(procs, pty_b, extra=ros_args)
        # Another domain: the reader of `ros2`'s topics is not one of its.
        idle = BridgeSource(procs, pty_c, extra=(*ros_args[:-1], str((domain + 1) % 200)))
        sources = {"plain": plain, "ros2": ros2, "idle": idle}
        try:
            subs = [(plain.zport, plain.key), (ros2.zport, ros2.key), (idle.zport, idle.key)]
            subs += [(ros2.zport, k) for k in ros_keys]
            sub = procs.start("sub", script("_ros2_subscriber.py", *[x for p, k in subs for x in ("--sub", f"{p}={k}")]))
            assert sub.readline(timeout=60) == "ready"
            deadline = time.monotonic() + 30
            while min(json.loads(sub.request("count"))) < 3:  # every subscription has reached its publisher
                for src in sources.values():
                    src.warm()
                time.sleep(0.02)
                if time.monotonic() > deadline:
                    raise TimeoutError(f"subscriber saw too little: {sub.request('count')}")
            time.sleep(0.5)
            sub.request("dump", timeout=60)
            idle_before = ((idle.status() or {}).get("ros2") or {}).get("published")

            pids = {name: src.proc.pid for name, src in sources.items()}
            c0 = {k: cpu_ns(p) for k, p in pids.items()}
            t0 = time.monotonic()
            start = t0 + 0.05
            sent: dict[str, dict[int, int]] = {}

            def feed(name, src, offset):
                sent[name] = src.run(FIRST, count, RATE, start + offset)

            threads = [threading.Thread(target=feed, args=(name, src, i / 3 / RATE))
                       for i, (name, src) in enumerate(sources.items())]
            for th in threads:
                th.start()
            for th in threads:
                th.join()
            elapsed = time.monotonic() - t0
            c1 = {k: cpu_ns(p) for k, p in pids.items()}
            time.sleep(0.5)  # the last samples arrive
            rec = json.loads(sub.request("dump", timeout=60))
            st = ros2.status() or {}
            idle_st = idle.status() or {}
        finally:
            for src in sources.values():
                src.close()

    def native_lat(name: str, key: str) -> list[int]:
        r = rec[key]
        return [t - sent[name][s] for t, s in zip(r["mono"], r["seq"]) if s in sent[name]]

    cpu = {k: round((c1[k] - c0[k]) / 1e9 / elapsed * 100, 2) for k in pids}
    ros_lat, unmatched, mismatch = _match_ros(sent["ros2"], rec[ros2.key], rec[odom_key])
    out = {
        "frames": count,
        "rate_hz": RATE,
        "seconds": round(elapsed, 1),
        "plain": {"cpu_pct": cpu["plain"], "latency": lat_stats(native_lat("plain", plain.key))},
        "ros2_native": {"cpu_pct": cpu["ros2"], "latency": lat_stats(native_lat("ros2", ros2.key))},
        "ros2_odom": {"latency": lat_stats(ros_lat), "unmatched": unmatched, "stamp_mismatch": mismatch,
                      "published": (st.get("ros2") or {}).get("published")},
        "ros2_topics_received": {k.split("/", 1)[1].rsplit("/", 2)[0]: len(rec[k]["mono"]) for k in ros_keys},
        # Counters of the daemon no ROS node reads: all 0 unless matching failed.
        "ros2_no_reader": {"cpu_pct": cpu["idle"], "latency": lat_stats(native_lat("idle", idle.key)),
                           "published_before": idle_before,
                           "published": (idle_st.get("ros2") or {}).get("published")},
    }
    out["cpu_ratio"] = ratio(cpu["ros2"], cpu["plain"])
    out["no_reader_cpu_ratio"] = ratio(cpu["idle"], cpu["plain"])
    out["no_reader_cpu_ratio_target"] = TARGET_NO_READER_CPU_RATIO
    out["no_reader_cpu_target_met"] = out["no_reader_cpu_ratio"] is not None and (
        out["no_reader_cpu_ratio"] <= TARGET_NO_READER_CPU_RATIO)
    out["odom_vs_native_p50"] = ratio(out["ros2_odom"]["latency"]["p50_us"], out["ros2_native"]["latency"]["p50_us"])
    out["odom_vs_plain_p50"] = ratio(out["ros2_odom"]["latency"]["p50_us"], out["plain"]["latency"]["p50_us"])
    out["cpu_ratio_target"] = TARGET_CPU_RATIO
    out["latency_ratio_target"] = TARGET_P50_RATIO
    out["cpu_target_met"] = out["cpu_ratio"] is not None and out["cpu_ratio"] <= TARGET_CPU_RATIO
    out["latency_target_met"] = out["odom_vs_native_p50"] is not None and out["odom_vs_native_p50"] <= TARGET_P50_RATIO
    return out


def measure(quick: bool = False, frames: int | None = None) -> dict:
    """The issue's case at the top level (2025-11 firmware: odom, joint_states,
    system); `imu_tf`: 2026-02 firmware with publish_tf (six topics)."""
    import tempfile

    count = frames or int(RATE * (2 if quick else 10))
    with tempfile.TemporaryDirectory() as tmp:
        out = _trio(count, imu=False, publish_tf=False, tmp=tmp)
        out["imu_tf"] = _trio(count, imu=True, publish_tf=True, tmp=tmp)
    out["cdr_cost"] = _cdr_cost(2000 if quick else 20000)
    return out


def render(r: dict) -> str:
    rows = []
    for tag, x0 in (("2025-11", r), ("2026-02 +tf", r["imu_tf"])):
        for name, label in (("plain", "run: <p>/data"), ("ros2_native", "run --ros2: <p>/data"),
                            ("ros2_odom", "run --ros2: agent/odom (CDR)")):
            x = x0[name]
            L = x["latency"]
            rows.append([f"{tag} {label}", L["n"], L["p50_us"], L["p99_us"], L["max_us"], x.get("cpu_pct")])
        x = x0["ros2_no_reader"]
        L = x["latency"]
        rows.append([f"{tag} run --ros2, no ROS reader: <p>/data", L["n"], L["p50_us"], L["p99_us"], L["max_us"],
                     x["cpu_pct"]])
        rows.append([f"{tag} --ros2 (every topic read) / plain", None, None, None, None, x0["cpu_ratio"]])
        rows.append([f"{tag} --ros2 (no ROS reader) / plain", None, None, None, None, x0["no_reader_cpu_ratio"]])
        rows.append([f"{tag} agent/odom / <p>/data (same daemon)", None, x0["odom_vs_native_p50"], None, None, None])
        met = {k: "met" if x0[k] else "MISSED" for k in ("latency_target_met", "cpu_target_met", "no_reader_cpu_target_met")}
        targets = (f"{tag} targets (cpu <= {TARGET_CPU_RATIO:g}x read, <= {TARGET_NO_READER_CPU_RATIO:g}x unread; "
                   f"p50 <= {TARGET_P50_RATIO:g}x)")
        rows.append([targets, None, met["latency_target_met"], None, None,
                     f"{met['cpu_target_met']}, {met['no_reader_cpu_target_met']}"])
    t1 = table(f"ROS 2: serial -> subscriber at 100 Hz over {r['seconds']} s, side by side",
               ["path", "samples", "p50 us", "p99 us", "max us", "daemon cpu%"], rows)
    c = r["cdr_cost"]
    t2 = table(f"ROS 2: per-frame conversion cost, {c['frames']:,} frames (best of 10 interleaved rounds)", ["what", "us per frame"], [
        ["odom + joint_states + system, precompiled layouts (the bridge)", c["ours_us"]],
        ["the same with rosbags templates + reused buffers", c["templates_us"]],
        ["the same with rosbags serialize_cdr (fresh buffers)", c["serialize_cdr_us"]],
        ["native path: msgspec JSON encode of the McuData", c["json_us"]],
    ])
    return t1 + "\n" + t2


def main() -> None:
    log("ros2 ...")
    module_main("ros2", measure, render, frames=True)


if __name__ == "__main__":
    sys.exit(main())
