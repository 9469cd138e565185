"""Smoke test of the ROS 2 benchmark through benchmarks/run.py: both daemons
run, every path is received and matched, the JSON line has its figures. No
timing is asserted."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

RUN = Path(__file__).resolve().parent.parent / "benchmarks" / "run.py"


@pytest.mark.timeout(120)
def test_ros2_benchmark_json_line():
    proc = subprocess.run(
        [sys.executable, str(RUN), "--quick", "--only", "ros2", "--frames", "30"], capture_output=True, text=True, timeout=110
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])["ros2"]
    assert r["frames"] == 30
    for path in ("plain", "ros2_native", "ros2_odom"):
        assert r[path]["latency"]["n"] > 0, r
    # Every odom sample was matched to its frame through the native sample.
    assert r["ros2_odom"]["unmatched"] == 0 and r["ros2_odom"]["stamp_mismatch"] == 0
    assert r["ros2_odom"]["published"]["/agent/odom"] >= 30
    assert "cpu_ratio" in r  # None when a 0.3 s run is below /proc's 10 ms CPU resolution
    for key in ("odom_vs_native_p50", "cdr_cost"):
        assert r[key] is not None
    x = r["imu_tf"]  # 2026-02 frames with publish_tf: six topics
    assert x["ros2_odom"]["unmatched"] == 0 and x["ros2_odom"]["stamp_mismatch"] == 0
    assert set(x["ros2_odom"]["published"]) == {"/agent/odom", "/joint_states", "/agent/system", "/tf", "/agent/imu", "/agent/mag"}
