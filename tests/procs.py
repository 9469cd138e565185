"""Real processes for tests: the daemon, the CLI, a Zenoh router. Each is
ended by its own PID when the test is done.

A child's stderr is read from the moment it starts to its end by a task of
its own (`Output`), so a chatty child never blocks on a full pipe, a test
can wait for a line in it, and when a test fails its tail is shown in the
report (conftest.py). The daemon and the router must end as the test
expects: `Daemon` and `Router` fail the test on any other exit code, or
when they do not end within `SHUTDOWN_WITHIN` of their SIGTERM."""

from __future__ import annotations

import asyncio
import contextlib
import os
import shlex
import signal
import sys
from pathlib import Path

from harness import endpoint, free_port, open_session, query, unique_prefix

HERE = Path(__file__).resolve().parent

#: Seconds a daemon or router has to exit after SIGTERM (the bridge's own
#: shutdown steps are bounded well below this); then it is killed and fails.
SHUTDOWN_WITHIN = 10.0
#: Lines of a child's output shown when a test fails.
TAIL_LINES = 60

#: The children spawned during the current test, for the failure report.
CHILDREN: list[asyncio.subprocess.Process] = []


class Output:
    """One pipe of a child, read to its end by a task of its own and kept as
    lines: `text()`, `tail()`, and `expect()` to wait for a line."""

    def __init__(self, stream: asyncio.StreamReader, name: str) -> None:
        self.name = name
        self.lines: list[str] = []
        self.eof = False
        self._cursor = 0  # expect() looks at the lines after its last match
        self._changed = asyncio.Event()
        self._task = asyncio.create_task(self._drain(stream))

    async def _drain(self, stream: asyncio.StreamReader) -> None:
        rest = b""
        try:
            while chunk := await stream.read(65536):
                *whole, rest = (rest + chunk).split(b"\n")
                self.lines += [line.decode(errors="replace") + "\n" for line in whole]
                self._changed.set()
        finally:
            if rest:
                self.lines.append(rest.decode(errors="replace"))
            self.eof = True
            self._changed.set()

    def text(self) -> str:
        return "".join(self.lines)

    def tail(self, n: int = TAIL_LINES) -> str:
        return "".join(self.lines[-n:])

    async def closed(self, timeout: float = 5.0) -> str:
        """All of it, once the child closed the pipe (it exited)."""
        await asyncio.wait_for(asyncio.shield(self._task), timeout)
        return self.text()

    async def expect(self, needle: str, timeout: float = 20.0) -> str:
        """The lines up to and including the next one containing `needle`
        (after the last line an `expect` matched, as reading a stream would)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while True:
            for i in range(self._cursor, len(self.lines)):
                if needle in self.lines[i]:
                    seen = "".join(self.lines[self._cursor : i + 1])
                    self._cursor = i + 1
                    return seen
            if self.eof:
                raise AssertionError(f"{self.name} ended without {needle!r}; its tail:\n{self.tail()}")
            left = deadline - loop.time()
            if left <= 0:
                raise AssertionError(f"{needle!r} not in {self.name} within {timeout:g} s; its tail:\n{self.tail()}")
            self._changed.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._changed.wait(), left)


def describe(args) -> str:
    words = [Path(a).name if a == sys.executable else str(a) for a in args]
    return shlex.join(words)[:160]


async def spawn(*args: str, stdin=None, env=None, cwd=None) -> asyncio.subprocess.Process:
    """A child with stdout piped (for the test to read) and stderr drained
    into `proc.log` (`proc.stderr` is None: the drain is its only reader)."""
    proc = await asyncio.create_subprocess_exec(
        *args,
        stdin=stdin,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
        env={**os.environ, **(env or {})},
        cwd=cwd,
    )
    proc.args = args
    proc.log = Output(proc.stderr, f"the stderr of {describe(args)}")
    proc.stderr = None
    CHILDREN.append(proc)
    return proc


async def reap(proc: asyncio.subprocess.Process, timeout: float = 10.0) -> int:
    """Wait for exit; SIGKILL it (by its PID) if it does not go."""
    try:
        return await asyncio.wait_for(proc.wait(), timeout)
    except asyncio.TimeoutError:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGKILL)
        return await proc.wait()


async def end(proc: asyncio.subprocess.Process, expect_exit: int, what: str, *, terminate: bool = True) -> None:
    """SIGTERM the child if it still runs (unless `terminate` is False: the
    test signalled it already, and a second SIGTERM, which systemd never
    sends, would only race its exit); AssertionError (with its stderr's
    tail) unless it exits with `expect_exit` within SHUTDOWN_WITHIN."""
    if proc.returncode is None and terminate:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGTERM)
    try:
        code = await asyncio.wait_for(proc.wait(), SHUTDOWN_WITHIN)
    except asyncio.TimeoutError:
        await reap(proc, 0)
        await _settled(proc)
        raise AssertionError(
            f"{what} still ran {SHUTDOWN_WITHIN:g} s after SIGTERM (killed); its stderr's tail:\n{proc.log.tail()}"
        ) from None
    await _settled(proc)
    assert code == expect_exit, f"{what} exited {code}, expected {expect_exit}; its stderr's tail:\n{proc.log.tail()}"


async def _settled(proc) -> None:
    with contextlib.suppress(asyncio.TimeoutError):
        await proc.log.closed(5.0)


class Daemon:
    """`python -m mcu_bridge run ...` as a child process.

    Leaving the block sends SIGTERM (if it still runs) and fails the test
    unless it exits with `expect_exit` (0, a clean stop, unless the test
    says otherwise: -9 after its own SIGKILL, say) within SHUTDOWN_WITHIN.
    The test's own failure, if any, is the one reported."""

    def __init__(self, *extra: str, port: str | None = None, prefix: str | None = None, zport: int | None = None,
                 env=None, expect_exit: int = 0):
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
        self.expect_exit = expect_exit
        self.proc: asyncio.subprocess.Process | None = None
        self.out: Output | None = None
        self.session = None
        self.signalled = False  # the test sent a signal itself: leaving the block sends none

    @property
    def log(self) -> Output:
        """The daemon's stderr (its log)."""
        return self.proc.log

    async def __aenter__(self) -> Daemon:
        self.proc = await spawn(*self.args, env=self.env)
        # It prints nothing there; drained all the same, so it never could block.
        self.out = Output(self.proc.stdout, "the stdout of mcu-bridge run")
        self.proc.stdout = None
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
                raise AssertionError(f"daemon not answering (exit code {self.proc.returncode}): {self.log.tail()}")
            await asyncio.sleep(0.1)

    async def wait_state(self, state: str, timeout: float = 10.0):
        deadline = asyncio.get_running_loop().time() + timeout
        while True:
            ok, status = await query(self.session, f"{self.prefix}/status", timeout=2.0)
            if status.get("state") == state and status.get("last_frame_age_s") is not None:
                return status
            assert asyncio.get_running_loop().time() < deadline, status
            await asyncio.sleep(0.05)

    async def wait_serial_number(self, timeout: float = 10.0) -> str:
        """Until the status has the MCU's serial number: the request the
        bridge makes after each connect has been answered."""
        deadline = asyncio.get_running_loop().time() + timeout
        while True:
            ok, status = await query(self.session, f"{self.prefix}/status", timeout=2.0)
            if ok and status.get("serial_number"):
                return status["serial_number"]
            assert asyncio.get_running_loop().time() < deadline, status
            await asyncio.sleep(0.05)

    async def stop(self, sig: int = signal.SIGTERM) -> int:
        """Send `sig` and wait for the exit (SHUTDOWN_WITHIN at most): its code."""
        self.signal(sig)
        try:
            return await asyncio.wait_for(self.proc.wait(), SHUTDOWN_WITHIN)
        except asyncio.TimeoutError:
            raise AssertionError(f"mcu-bridge run still ran {SHUTDOWN_WITHIN:g} s after signal {sig}: {self.log.tail()}") from None

    def signal(self, sig: int) -> None:
        # A stop and a continue end nothing: leaving the block still sends SIGTERM.
        if sig not in (signal.SIGSTOP, signal.SIGCONT, signal.SIGTSTP):
            self.signalled = True
        os.kill(self.proc.pid, sig)

    async def __aexit__(self, exc_type, exc, tb) -> None:
        if self.session is not None:
            await asyncio.to_thread(self.session.close)
        if self.proc is None:
            return
        try:
            await end(self.proc, self.expect_exit, "mcu-bridge run", terminate=not self.signalled)
        except AssertionError as e:
            if exc is None:
                raise
            exc.add_note(str(e))  # the test's own failure first


class Router:
    """A Zenoh router process on a free loopback port; it must exit 0 when
    its stdin closes."""

    def __init__(self, zport: int | None = None) -> None:
        self.zport = zport or free_port()
        self.proc = None

    async def __aenter__(self) -> Router:
        self.proc = await spawn(
            sys.executable, str(HERE / "zenoh_router.py"), endpoint(self.zport), stdin=asyncio.subprocess.PIPE
        )
        line = await asyncio.wait_for(self.proc.stdout.readline(), 15)
        assert line.strip() == b"ready", (line, self.proc.log.tail())
        return self

    async def __aexit__(self, exc_type, exc, tb) -> None:
        self.proc.stdin.close()
        try:
            code = await asyncio.wait_for(self.proc.wait(), SHUTDOWN_WITHIN)
        except asyncio.TimeoutError:
            code = await reap(self.proc, 0)
        await _settled(self.proc)
        if exc is None:
            assert code == 0, f"the router exited {code}: {self.proc.log.tail()}"


async def run(*argv: str, timeout: float = 30.0, env=None, cwd=None) -> tuple[int, str, str]:
    """A program to its end: (exit code, stdout, stderr)."""
    proc = await spawn(*argv, env=env, cwd=cwd)
    try:
        out = await asyncio.wait_for(proc.stdout.read(), timeout)
        await asyncio.wait_for(proc.wait(), 5)
        err = await proc.log.closed()
    finally:
        await reap(proc, 1)
    return proc.returncode, out.decode(), err


async def run_cli(*args: str, timeout: float = 30.0, env=None, cwd=None) -> tuple[int, str, str]:
    """`mcu-bridge ARGS` to its end: (exit code, stdout, stderr)."""
    return await run(sys.executable, "-m", "mcu_bridge", *args, timeout=timeout, env=env, cwd=cwd)
