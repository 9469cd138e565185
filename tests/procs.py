"""Real processes for tests: the daemon, the CLI, a Zenoh router. Each is
ended by its own PID when the test is done."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import sys
from pathlib import Path

from harness import endpoint, free_port, open_session, query, unique_prefix

HERE = Path(__file__).resolve().parent


async def spawn(*args: str, stdin=None, env=None) -> asyncio.subprocess.Process:
    return await asyncio.create_subprocess_exec(
        *args,
        stdin=stdin,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env={**os.environ, **(env or {})},
    )


async def reap(proc: asyncio.subprocess.Process, timeout: float = 10.0) -> int:
    """Wait for exit; SIGKILL it (by its PID) if it does not go."""
    try:
        return await asyncio.wait_for(proc.wait(), timeout)
    except asyncio.TimeoutError:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGKILL)
        return await proc.wait()


class Daemon:
    """`python -m mcu_bridge run ...` as a child process."""

    def __init__(self, *extra: str, port: str | None = None, prefix: str | None = None, zport: int | None = None, env=None):
        self.prefix = prefix or unique_prefix("proc")
        self.zport = zport or free_port()
        self.args = [sys.executable, "-m", "mcu_bridge", "run"]
        if "MCU_BRIDGE_PREFIX" not in (env or {}):
            self.args += ["--prefix", self.prefix]
        if port is not None:
            self.args += ["--port", str(port)]
        if "--connect" not in extra and "--mode" not in extra:
            self.args += ["--listen", endpoint(self.zport)]
        self.args += list(extra)
        self.env = env
        self.proc: asyncio.subprocess.Process | None = None
        self.session = None

    async def __aenter__(self) -> Daemon:
        self.proc = await spawn(*self.args, env=self.env)
        return self

    async def connect(self, port: int | None = None, timeout: float = 15.0):
        """A client session, once the daemon answers its status query."""
        deadline = asyncio.get_running_loop().time() + timeout
        while self.session is None:
            try:
                self.session = await open_session(port or self.zport)
            except Exception:  # client mode fails at once while nothing listens yet
                if self.proc.returncode is not None or asyncio.get_running_loop().time() > deadline:
                    raise
                await asyncio.sleep(0.1)
        while True:
            try:
                ok, status = await query(self.session, f"{self.prefix}/status", timeout=1.0)
                if ok:
                    return status
            except (AssertionError, ValueError):
                pass  # no reply yet, or Zenoh's own timeout error reply (not JSON) on a loaded machine
            if self.proc.returncode is not None or asyncio.get_running_loop().time() > deadline:
                err = await self.proc.stderr.read() if self.proc.returncode is not None else b""
                raise AssertionError(f"daemon not answering: {err.decode()[-2000:]}")
            await asyncio.sleep(0.1)

    async def wait_state(self, state: str, timeout: float = 10.0):
        deadline = asyncio.get_running_loop().time() + timeout
        while True:
            ok, status = await query(self.session, f"{self.prefix}/status", timeout=2.0)
            if status.get("state") == state and status.get("last_frame_age_s") is not None:
                return status
            assert asyncio.get_running_loop().time() < deadline, status
            await asyncio.sleep(0.05)

    def signal(self, sig: int) -> None:
        os.kill(self.proc.pid, sig)

    async def __aexit__(self, *exc) -> None:
        if self.session is not None:
            await asyncio.to_thread(self.session.close)
        if self.proc is not None and self.proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                self.signal(signal.SIGTERM)
        if self.proc is not None:
            await reap(self.proc)


class Router:
    """A Zenoh router process on a free loopback port."""

    def __init__(self, zport: int | None = None) -> None:
        self.zport = zport or free_port()
        self.proc = None

    async def __aenter__(self) -> Router:
        self.proc = await spawn(
            sys.executable, str(HERE / "zenoh_router.py"), endpoint(self.zport), stdin=asyncio.subprocess.PIPE
        )
        line = await asyncio.wait_for(self.proc.stdout.readline(), 15)
        assert line.strip() == b"ready", line
        return self

    async def __aexit__(self, *exc) -> None:
        self.proc.stdin.close()
        await reap(self.proc)


async def run_cli(*args: str, timeout: float = 30.0) -> tuple[int, str, str]:
    proc = await spawn(sys.executable, "-m", "mcu_bridge", *args)
    try:
        out, err = await asyncio.wait_for(proc.communicate(), timeout)
    finally:
        await reap(proc, 1)
    return proc.returncode, out.decode(), err.decode()
