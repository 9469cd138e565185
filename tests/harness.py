"""Shared test plumbing: free loopback ports, unique key prefixes, Zenoh
sessions with multicast scouting off, and a bridge running in-process on a
real pty with the simulator behind it.

The bridge helper hides nothing: leaving its block re-raises what ended
the bridge's task, and a shutdown that does not finish within
`SHUTDOWN_WITHIN` fails the test."""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import inspect
import itertools
import json
import os
import random
import socket
import tempfile
import threading
import time
import tty
import uuid

import msgspec
import zenoh

from mcu_bridge.common.config import build_config
from mcu_bridge.common.session import zenoh_config
from mcu_bridge.common.zenoh_async import Subscription, get_replies
from mcu_bridge.daemon.bridge import Bridge
from mcu_bridge.daemon.serial_link import SerialLink
from mcu_bridge.protocol import GetMagCalibration, GetSerialNumber

#: Seconds a bridge has to shut down once told to. Its own steps are bounded
#: (a final stop, queries in flight, the session close), and an idle bridge
#: on the simulator takes well under a second; 5 s holds on a loaded machine.
SHUTDOWN_WITHIN = 5.0


async def until(pred, timeout: float = 5.0, what: str = "condition") -> None:
    """Wait for `pred()` to hold (polling every 10 ms); AssertionError after `timeout`."""
    deadline = time.monotonic() + timeout
    while not truth(pred()):
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not met within {timeout} s")
        await asyncio.sleep(0.01)


def truth(value):
    """`value`, refused if it is an awaitable: a predicate that returns a
    coroutine (a lambda around an async check) would always look true."""
    if inspect.isawaitable(value):
        if inspect.iscoroutine(value):
            value.close()
        raise TypeError("the predicate returned an awaitable: await it, or pass a sync predicate")
    return value


#: Ports 20000-31999 (below the kernel's ephemeral range, so no outgoing
#: connection takes one between `free_port` and its bind), in blocks.
_PORT_BASE, _BLOCK, _BLOCKS = 20000, 500, 24
#: How long a process waits for a block when every one is held.
_BLOCK_WAIT_S = 60.0


def _port_block() -> range:
    """The block of ports this process hands out, held with a file lock for
    the life of the process: two xdist workers, or the workers of two pytest
    runs side by side, never hand out the same port. Taken at the first
    `free_port()`, so a process that never asks for one holds none."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    first = int(worker[2:]) if worker.startswith("gw") and worker[2:].isdigit() else 0
    folder = os.path.join(tempfile.gettempdir(), "mcub-test-ports")
    os.makedirs(folder, exist_ok=True)
    deadline = time.monotonic() + _BLOCK_WAIT_S
    while True:
        for i in range(_BLOCKS):
            n = (first + i) % _BLOCKS
            fd = os.open(os.path.join(folder, f"{n}.lock"), os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                continue
            _HELD.append(fd)  # the lock lasts as long as this fd stays open
            base = _PORT_BASE + n * _BLOCK
            return range(base, base + _BLOCK)
        if time.monotonic() > deadline:
            raise RuntimeError(f"all {_BLOCKS} test port blocks stayed held by other test processes for {_BLOCK_WAIT_S:g} s")
        time.sleep(0.2)


_HELD: list[int] = []
_PORTS: range | None = None
_next_port = itertools.count(random.randrange(_BLOCK))


def free_port() -> int:
    """A loopback TCP port nobody listens on (nor lingers on, in TIME_WAIT)."""
    global _PORTS
    if _PORTS is None:
        _PORTS = _port_block()
    for _ in range(len(_PORTS)):
        port = _PORTS[next(_next_port) % len(_PORTS)]
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError(f"no free port in {_PORTS}")


def unique_prefix(tag: str = "t") -> str:
    return f"mcub-test/{tag}-{uuid.uuid4().hex[:10]}"


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def client_config(port: int, mode: str = "client") -> zenoh.Config:
    # Explicit loopback endpoint, no multicast scouting: tests never see
    # another session's traffic and never leave the machine.
    return zenoh_config(mode=mode, connect=[endpoint(port)], listen=[], multicast_scouting=False)


async def open_session(port: int, mode: str = "client") -> zenoh.Session:
    return await asyncio.to_thread(zenoh.open, client_config(port, mode))


async def query(session, selector: str, payload: bytes | dict | None = None, timeout: float = 5.0):
    """(ok, body) of the single reply: ok True for a reply, False for reply_err."""
    if isinstance(payload, dict):
        payload = msgspec.json.encode(payload)
    replies = await get_replies(session, selector, payload=payload, timeout=timeout)
    assert len(replies) == 1, f"expected one reply to {selector}, got {len(replies)}"
    r = replies[0]
    if r.ok is not None:
        return True, json.loads(r.ok.payload.to_bytes())
    return False, json.loads(r.err.payload.to_bytes())


class RunningBridge:
    """A Bridge in this event loop, listening on a free loopback port.

    `async with` starts it and waits until it serves; leaving the block stops
    it and fails the test if the shutdown takes longer than `shutdown_within`
    or if `Bridge.run` raised (unless `expect_failure` said which exception
    is the point of the test, and then it must be that one)."""

    def __init__(self, port_path: str, *, prefix: str | None = None, zport: int | None = None,
                 shutdown_within: float = SHUTDOWN_WITHIN, **options):
        self.prefix = prefix or unique_prefix()
        self.zport = zport or free_port()
        self.shutdown_within = shutdown_within
        values = {
            "port": str(port_path),
            "prefix": self.prefix,
            "zenoh.mode": "peer",
            "zenoh.listen": [endpoint(self.zport)],
            "zenoh.connect": [],
            "zenoh.multicast_scouting": False,
        }
        values.update({k.replace("__", "."): v for k, v in options.items()})
        self.cfg = build_config(values)
        self.bridge = Bridge(self.cfg)
        self.stop = asyncio.Event()
        self.task: asyncio.Task | None = None
        self.session: zenoh.Session | None = None
        self._expected: type[BaseException] | None = None

    def expect_failure(self, exc_type: type[BaseException]) -> None:
        """This bridge is meant to end with `exc_type`: leaving the block then
        checks that it did, instead of failing because it did."""
        self._expected = exc_type

    async def __aenter__(self) -> RunningBridge:
        self.task = asyncio.create_task(self.bridge.run(self.stop))
        # Wait for the Zenoh side to be up before connecting a client to it.
        ready = asyncio.ensure_future(self.bridge.ready.wait())
        await asyncio.wait({ready, self.task}, timeout=10, return_when=asyncio.FIRST_COMPLETED)
        ready.cancel()
        if self.task.done():
            self.task.result()  # raises what ended it
            raise AssertionError("Bridge.run returned before it served")
        if not self.bridge.ready.is_set():
            self.stop.set()
            await asyncio.wait({self.task}, timeout=self.shutdown_within)
            raise AssertionError("the bridge did not serve within 10 s")
        self.session = await open_session(self.zport)
        return self

    async def wait_connected(self, timeout: float = 5.0) -> None:
        def settled() -> bool:
            link = self.bridge.link
            up = link is not None and link.connected and link.last_frame_time is not None
            # The serial-number request sent after each connect is done too, so
            # tests that count commands at the MCU count only their own.
            return up and not any(t.get_name() == "after-connect" for t in self.bridge._tasks)

        async def poll():
            while not settled():
                await asyncio.sleep(0.01)

        await asyncio.wait_for(poll(), timeout)

    async def call(self, name: str, payload=None, params: str = "", timeout: float = 5.0):
        sel = f"{self.prefix}/cmd/{name}" + (f"?{params}" if params else "")
        return await query(self.session, sel, payload, timeout)

    def subscribe(self, key: str, **kw) -> Subscription:
        return Subscription(self.session, f"{self.prefix}/{key}", **kw)

    async def finish(self) -> BaseException | None:
        """Stop the bridge and wait for `run` to end: what it raised, or None.
        AssertionError if it does not end within `shutdown_within`."""
        self.stop.set()
        done, _ = await asyncio.wait({self.task}, timeout=self.shutdown_within)
        if not done:
            self.task.cancel()
            await asyncio.wait({self.task}, timeout=self.shutdown_within)
            raise AssertionError(f"the bridge's shutdown hung: still running {self.shutdown_within:g} s after the stop")
        return None if self.task.cancelled() else self.task.exception()

    async def __aexit__(self, exc_type, exc, tb) -> None:
        try:
            if self.task is None:
                return
            if exc is not None:
                # The test failed already: its error is the one to see; what
                # the bridge did on the way out goes along with it.
                try:
                    ended = await self.finish()
                except AssertionError as hung:
                    exc.add_note(str(hung))
                else:
                    if ended is not None and not isinstance(ended, self._expected or ()):
                        exc.add_note(f"and Bridge.run raised {type(ended).__name__}: {ended}")
                return
            ended = await self.finish()
            if self._expected is not None:
                assert isinstance(ended, self._expected), (
                    f"Bridge.run was expected to raise {self._expected.__name__}, but "
                    + (f"raised {type(ended).__name__}: {ended}" if ended is not None else "it ended cleanly")
                )
            elif ended is not None:
                raise ended
        finally:
            if self.session is not None:
                await asyncio.to_thread(self.session.close)


#: The command `written_so_far` writes: no reply on 2025-11 firmware, no state.
MARKER = GetMagCalibration()


async def written_so_far(mcu, timeout: float = 5.0) -> int:
    """How many commands the simulator had received before a marker written
    now to its port from a file descriptor of our own; the marker is left
    out. The pty keeps the order of writes, so `mcu.commands[:n]` holds all
    that any process wrote to the port before this call, however late the
    simulator reads it: a "nothing more was written" check waits for this
    positive marker instead of sleeping and hoping. (For a writer that has
    ended: a live bridge may write more at any time; see `via_bridge`.)"""
    start = len(mcu.commands)
    fd = os.open(mcu.path, os.O_WRONLY | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        os.write(fd, MARKER.encode())
    finally:
        os.close(fd)
    deadline = time.monotonic() + timeout
    while True:
        for i in range(start, len(mcu.commands)):
            if mcu.commands[i][1] == MARKER:
                return i
        if time.monotonic() > deadline:
            raise AssertionError(f"the marker written to {mcu.path} did not reach the simulator within {timeout} s")
        await asyncio.sleep(0.005)


async def via_bridge(rb: RunningBridge, mcu, since: int) -> list:
    """The commands the simulator received from index `since` on, up to (not
    including) a get_serial_number sent through the bridge now and answered:
    the bridge writes in order, so whatever it was going to write before
    that is in the list. The positive marker a "nothing reached the MCU"
    check waits for."""
    ok, body = await rb.call("get_serial_number")
    assert ok, body
    marker = max(i for i, (_, c) in enumerate(mcu.commands) if isinstance(c, GetSerialNumber))
    assert marker >= since
    cmds = [c for _, c in mcu.commands[since:marker]]
    # On a loaded machine the bridge retries this very request (its answer
    # came later than the retry timeout): those retries are not the test's.
    while cmds and isinstance(cmds[-1], GetSerialNumber):
        cmds.pop()
    return cmds


async def fill_pty(fd: int) -> None:
    """Fill a pty from its slave side until not one more byte fits, so the
    next write to it cannot drain until the master is read. The kernel moves
    bytes between its pty buffers a moment after a write, so fill again
    until a round 50 ms later takes nothing."""
    os.set_blocking(fd, False)
    while True:
        wrote, size = 0, 4096
        while size:
            try:
                wrote += os.write(fd, b"\0" * size)
            except BlockingIOError:
                size //= 2
        if not wrote:
            return
        await asyncio.sleep(0.05)


def raw_pty() -> tuple[int, int, str]:
    """A raw pty: (master, slave, the slave's path), the master non-blocking."""
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


@contextlib.asynccontextmanager
async def running_link(on_up=None, **kw):
    """A SerialLink on a raw pty, open: (link, master, slave); `on_up(link)`
    runs in its on_state(True). Closed, its task ended and the pty closed after."""
    master, slave, path = raw_pty()

    def on_state(up: bool) -> None:
        if up and on_up is not None:
            on_up(link)

    kw.setdefault("min_backoff", 0.01)
    link = SerialLink(path, on_frames=lambda f, t: None, on_state=on_state, **kw)
    task = asyncio.create_task(link.run())
    try:
        await until(lambda: link.connected, 5, "open")
        yield link, master, slave
    finally:
        await link.close()
        with contextlib.suppress(Exception, asyncio.CancelledError):
            await asyncio.wait_for(task, 5)  # (run() ends once closed; else it is cancelled)
        os.close(master)
        os.close(slave)


class QueryableBridge:
    """A stand-in bridge of Zenoh queryables on `session`: it answers every
    `<prefix>/cmd/<name>` with ok, after `delay(name, args)` seconds (0: at
    once), and notes each command as (name, args) in `got`. For a client's
    behaviour around slow or late replies, which a real bridge rarely gives."""

    def __init__(self, session: zenoh.Session, prefix: str, delay=lambda name, args: 0.0) -> None:
        self.got: list[tuple[str, dict]] = []
        self._delay = delay
        self._queryable = session.declare_queryable(f"{prefix}/cmd/**", self._on_query)

    def _on_query(self, q) -> None:
        name = str(q.key_expr).rsplit("/", 1)[-1]
        args = json.loads(q.payload.to_bytes()) if q.payload is not None else {}
        self.got.append((name, args))

        def answer() -> None:
            q.reply(q.key_expr, b'{"ok": true}')
            q.drop()

        delay = self._delay(name, args)
        if delay:
            threading.Timer(delay, answer).start()
        else:
            answer()

    def close(self) -> None:
        self._queryable.undeclare()
