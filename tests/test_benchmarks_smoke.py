"""Smoke test of benchmarks/run.py: the scripts still run end to end and the
last line is the JSON summary with the expected keys. No timing is asserted
(the figures of a tiny run on a shared machine mean nothing)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

RUN = Path(__file__).resolve().parent.parent / "benchmarks" / "run.py"


def run_bench(*args: str, timeout: float) -> dict:
    proc = subprocess.run(
        [sys.executable, str(RUN), "--quick", *args], capture_output=True, text=True, timeout=timeout
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    lines = proc.stdout.strip().splitlines()
    assert lines, proc.stderr[-3000:]
    return json.loads(lines[-1])


def test_codec_json_line():
    r = run_bench("--only", "codec", "--frames", "5000", timeout=60)
    assert set(r) >= {"meta", "codec"}
    c = r["codec"]
    for key in ("frames", "decode_fps", "decode_json_fps", "struct_unpack_fps", "decode_vs_unpack"):
        assert key in c, c
    assert c["frames"] == 5000 and c["decode_fps"] > 0


@pytest.mark.timeout(90)
def test_latency_scenario_json_line():
    """One real daemon on a pty and its bare-Zenoh baseline, a few frames."""
    r = run_bench("--only", "latency", "--frames", "30", timeout=80)
    lat = r["latency"]
    assert set(lat) == {"100hz", "1000hz"}, lat
    for v in lat.values():
        for kind in ("bridge", "bare"):
            x = v[kind]
            assert x["sent"] == 30, x
            assert set(x["latency"]) == {"n", "p50_us", "p99_us", "max_us"}
            assert x["received"] > 0, x
        assert "p50_ratio" in v and "p99_ratio" in v
    assert "targets" in r


def test_json_file_holds_the_run_and_renders(tmp_path):
    """--json FILE writes every figure with the date, machine and versions,
    and report.py renders tables from that file (the measure not run shows
    as missing rather than as someone else's figures)."""
    out = tmp_path / "results.json"
    printed = run_bench("--only", "codec", "--frames", "5000", "--json", str(out), timeout=60)
    saved = json.loads(out.read_text())
    assert saved == printed
    meta = saved["meta"]
    assert meta["date"] and meta["quick"] is True and meta["measures"] == ["codec"]
    assert meta["machine"]["cpus"] >= 1 and meta["machine"]["load_avg_end"]
    assert list(meta["machine"]["load_avg_1m_at_start_of"]) == ["codec"]  # the load each measure started under
    assert meta["versions"]["eclipse-zenoh"] and meta["versions"]["msgspec"]
    sizes = saved["codec"]["payload_bytes"]
    assert 0 < sizes["min"] <= sizes["mean"] <= sizes["max"]
    sys.path.insert(0, str(RUN.parent))
    import report
    from report_sections.formatting import MISSING

    text = "<!-- report:codec -->\n<!-- /report:codec -->\n<!-- report:latency -->\n<!-- /report:latency -->\n"
    rendered = report.render_text(text, saved)
    assert f"{saved['codec']['decode_fps']:,}" in rendered
    assert MISSING in rendered  # latency was not run


@pytest.mark.timeout(120)
def test_fleet_bridges_run_on_simulators_of_their_own():
    """Two bridges on ptys served by `_simfarm.py`, behind one router: every
    frame of both robots arrives, the simulators' CPU is reported apart
    from the bridges', and the window the frames are counted over is the
    subscriber's own (so received/s cannot exceed what was sent)."""
    sys.path.insert(0, str(RUN.parent))
    import fleet

    r = fleet.fleet("bridge", 2, 1.5)
    assert r["lost"] == 0, r
    assert r["received"] > 0 and r["per_robot_fps_min"] > 0, r
    assert "simulators_cpu_pct" in r and r["simulators_cpu_pct"] > 0, r
    # The simulators' own counters over the window: they sent about what was
    # received. Not exactly: the window counts frames by their bridge's read
    # stamp, so a frame written just before it opened and read just after
    # is received in it but was not sent in it. Allow 250 ms of read lag at
    # that edge: a loaded machine showed 1 to 4 frames, and a full suite run
    # 22 (110 ms a robot). A window that also counted the half second after
    # it, while the last frames arrive, gets 100 frames a robot more: beyond this.
    edge = round(0.25 * 100 * r["robots"])
    assert r["simulators"]["frames_sent"] + edge >= r["received"] > 0, r
    # A published rate in the daemons' status means they read the farm's ptys.
    assert r["published_fps"] and r["published_fps"] > 150, r
    assert r["received_fps"] <= 1.05 * r["expected_fps"], r


def test_the_cpu_ratios_are_measured_before_the_measures_that_load_the_machine():
    """The rate sweep and the fleet (64 bridges) leave the machine busy
    after they end; a CPU ratio measured then is the load's, not the code's."""
    sys.path.insert(0, str(RUN.parent))
    import run as bench_run

    order = list(bench_run.MEASURES)
    for cpu_ratio in ("resources", "ros2"):
        assert order.index(cpu_ratio) < min(order.index("throughput"), order.index("fleet")), order



def test_a_results_file_left_from_an_earlier_run_is_not_a_change_to_the_code(tmp_path):
    """`git_dirty` in a results file says the measured code was not the
    commit's. The results files are what a run writes, so one left modified
    by an earlier run must not make the next run say so; any other change
    must."""
    root = RUN.parent.parent
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "--quiet", str(root), str(clone)], check=True, timeout=60)

    def dirty() -> bool:
        code = "import run, json; print(json.dumps(run.machine_facts()['versions']['git_dirty']))"
        out = subprocess.run([sys.executable, "-c", code], cwd=clone / "benchmarks", capture_output=True, text=True,
                             timeout=60, env={**os.environ, "PYTHONPATH": str(clone / "benchmarks")})
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    assert dirty() is False
    (clone / "benchmarks" / "results.json").write_text("{}\n")
    assert dirty() is False
    with open(clone / "mcu_bridge" / "daemon" / "router.py", "a") as f:
        f.write("# a change\n")
    assert dirty() is True
