"""The test plumbing itself: ports handed out by test processes side by
side never overlap (each holds its own block), and a process that asks for
no port holds no block."""

from __future__ import annotations

import os
import select
import subprocess
import sys

_SHOW_BLOCK = (
    "import sys, harness\n"
    "assert harness._PORTS is None, 'a block before the first free_port()'\n"
    "port = harness.free_port(); b = harness._PORTS\n"
    "assert port in b\n"
    "print(b.start, b.stop, flush=True)\n"
    "sys.stdin.read()\n"
)


def _line(proc: subprocess.Popen, timeout: float = 30.0) -> str:
    ready, _, _ = select.select([proc.stdout], [], [], timeout)
    assert ready, "the child printed no block within 30 s"
    return proc.stdout.readline()


def test_processes_of_the_same_worker_name_get_disjoint_port_blocks():
    here = os.path.dirname(__file__)
    env = dict(os.environ, PYTEST_XDIST_WORKER="gw1", PYTHONPATH=here + os.pathsep + os.environ.get("PYTHONPATH", ""))
    procs = [
        subprocess.Popen([sys.executable, "-c", _SHOW_BLOCK], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env)  # fmt: skip
        for _ in range(3)
    ]
    try:
        lines = [_line(p) for p in procs]  # all three hold their blocks at once
    finally:
        outs = [p.communicate("", timeout=30) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], [err[-2000:] for _, err in outs]
    blocks = [tuple(map(int, line.split())) for line in lines]
    ranges = [set(range(a, b)) for a, b in blocks]
    assert all(ranges), blocks
    assert not (ranges[0] & ranges[1]) and not (ranges[0] & ranges[2]) and not (ranges[1] & ranges[2]), blocks
    assert all(b <= 32768 for _, b in blocks), "below the kernel's ephemeral range"
