"""The per-test timeout (hang_guard.py) ends every kind of hang: each case
is a small test file run by a pytest of its own, with the suite's plugin,
in four workers as the suite runs."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent

HANGS = '''
import asyncio, contextlib, os, subprocess, sys, time
import pytest

@pytest.mark.timeout(1)
async def test_awaits_forever():
    await asyncio.get_running_loop().create_future()  # WAITS HERE

@pytest.mark.timeout(1)
def test_sleeps_forever():
    time.sleep(600)

@pytest.mark.timeout(1)
async def test_swallows_its_cancellation():
    child = subprocess.Popen(["sleep", "600"])
    with open(os.environ["CHILD_PID_FILE"], "w") as f:
        f.write(str(child.pid))
    while True:
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.sleep(600)

def test_after_them():
    pass
'''


def alive(pid: int) -> bool:
    """Running, not a zombie (its parent, the ended worker, is gone: init reaps it)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def run_pytest(tmp_path: Path, source: str, *args: str, timeout: float) -> tuple[subprocess.CompletedProcess, float]:
    (tmp_path / "test_hangs.py").write_text(source)
    (tmp_path / "conftest.py").write_text("from hang_guard import pytest_timeout_set_timer  # noqa: F401\n")
    env = {**os.environ, "PYTHONPATH": str(HERE), "MCUB_HANG_GRACE_S": "2", "CHILD_PID_FILE": str(tmp_path / "child.pid")}
    argv = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-o", "addopts=", "-o", "asyncio_mode=auto",
            "--basetemp", str(tmp_path / "base"), *args, str(tmp_path / "test_hangs.py")]
    t0 = time.monotonic()
    # A session of its own: if the guard fails and the run hangs, its workers
    # and their children end with it, not left behind.
    with subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path,
                          start_new_session=True) as proc:
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, err = proc.communicate()
            raise AssertionError(f"the run hung: killed after {timeout:g} s\n{(out + err)[-4000:]}") from None
    return subprocess.CompletedProcess(argv, proc.returncode, out, err), time.monotonic() - t0


@pytest.mark.timeout(120)
def test_every_kind_of_hang_fails_its_test_and_the_run_goes_on(tmp_path):
    proc, took = run_pytest(tmp_path, HANGS, "-n", "4", "-rA", timeout=100)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 1, out[-4000:]
    # The awaiting test is cancelled at 1 s and says where it waited.
    assert "FAILED" in out and "test_awaits_forever" in out, out[-4000:]
    assert "WAITS HERE" in out and "CancelledError" in out, out[-4000:]
    # A test without a loop fails at its timeout, as with pytest-timeout.
    assert "test_sleeps_forever - Failed: Timeout" in out, out[-4000:]
    # One that swallows its cancellation ends its worker 2 s later; xdist
    # reports it and goes on, and the child it started is killed.
    assert "test_swallows_its_cancellation" in out and "crashed" in out, out[-4000:]
    assert "PASSED test_hangs.py::test_after_them" in out, out[-4000:]
    assert "3 failed, 1 passed" in out, out[-4000:]
    child = int((tmp_path / "child.pid").read_text())
    assert not alive(child), f"the hung test's child {child} still runs"
    assert took < 60, took  # a bound that tells "ended" from "hung": the hangs are 600 s
