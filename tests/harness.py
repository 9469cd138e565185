"""Shared test plumbing: free loopback ports, unique key prefixes, Zenoh
sessions with multicast scouting off, and a bridge running in-process on a
real pty with the simulator behind it."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import time
import tty
import uuid

import msgspec
import zenoh

from mcu_bridge.common.config import build_config
from mcu_bridge.common.session import zenoh_config
from mcu_bridge.common.zenoh_async import Subscription, get_replies
from mcu_bridge.daemon.bridge import Bridge


async def until(pred, timeout: float = 5.0, what: str = "condition") -> None:
    """Wait for `pred()` to hold (polling every 10 ms); AssertionError after `timeout`."""
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not met within {timeout} s")
        await asyncio.sleep(0.01)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
    """A Bridge in this event loop, listening on a free loopback port."""

    def __init__(self, port_path: str, *, prefix: str | None = None, zport: int | None = None, **options):
        self.prefix = prefix or unique_prefix()
        self.zport = zport or free_port()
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

    async def __aenter__(self) -> RunningBridge:
        self.task = asyncio.create_task(self.bridge.run(self.stop))
        # Wait for the Zenoh side to be up before connecting a client to it.
        ready = asyncio.ensure_future(self.bridge.ready.wait())
        await asyncio.wait({ready, self.task}, timeout=10, return_when=asyncio.FIRST_COMPLETED)
        if self.task.done():
            ready.cancel()
            self.task.result()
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

    async def __aexit__(self, *exc) -> None:
        self.stop.set()
        if self.task is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.task, 10)
        if self.session is not None:
            await asyncio.to_thread(self.session.close)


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
