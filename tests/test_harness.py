"""The test plumbing itself: ports handed out by two test processes side by
side never overlap (each holds its own block)."""

from __future__ import annotations

import os
import subprocess
import sys

_SHOW_BLOCK = (
    "import sys, harness; b = harness._PORTS; print(b.start, b.stop, flush=True); sys.stdin.read()"
)


def test_two_processes_of_the_same_worker_name_get_disjoint_port_blocks():
    here = os.path.dirname(__file__)
    env = dict(os.environ, PYTEST_XDIST_WORKER="gw1", PYTHONPATH=here + os.pathsep + os.environ.get("PYTHONPATH", ""))
    procs = [
        subprocess.Popen([sys.executable, "-c", _SHOW_BLOCK], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        for _ in range(3)
    ]
    try:
        blocks = [tuple(map(int, p.stdout.readline().split())) for p in procs]
    finally:
        for p in procs:
            p.communicate("", timeout=30)
    assert [p.returncode for p in procs] == [0, 0, 0]
    ranges = [set(range(a, b)) for a, b in blocks]
    assert all(len(r) > 0 for r in ranges), blocks
    assert not (ranges[0] & ranges[1]) and not (ranges[0] & ranges[2]) and not (ranges[1] & ranges[2]), blocks
    assert all(b <= 32768 for _, b in blocks), "below the kernel's ephemeral range"
