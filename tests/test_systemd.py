"""`run` under systemd (Type=notify), with the test playing systemd: it owns
the NOTIFY_SOCKET datagram socket and reads what the daemon says there
(READY=1, STATUS=, WATCHDOG=1, EXTEND_TIMEOUT_USEC=, STOPPING=1), stops and
continues it, and restarts a SIGKILLed bridge at once, as `Restart=always`
does, to see how soon the robot is stopped."""

from __future__ import annotations

import asyncio
import contextlib
import signal
import socket
import statistics
import time
import uuid

import pytest
from harness import until
from procs import Daemon, Router

from mcu_bridge.protocol import InverseKinematics
from mcu_bridge.sim import VirtualMcu

pytestmark = pytest.mark.timeout(120)


class NotifySocket:
    """systemd's end: an abstract-namespace datagram socket (the '@' form,
    as systemd itself hands it out) and every message with its arrival time."""

    def __init__(self) -> None:
        self.name = f"@mcub-notify-{uuid.uuid4().hex[:12]}"
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + self.name[1:])
        self.sock.setblocking(False)
        self.messages: list[tuple[float, str]] = []
        self._reader: asyncio.Task | None = None

    async def __aenter__(self) -> NotifySocket:
        self._reader = asyncio.create_task(self._read())
        return self

    async def __aexit__(self, *exc) -> None:
        self._reader.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._reader
        self.sock.close()

    async def _read(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            data = await loop.sock_recv(self.sock, 4096)
            now = time.monotonic()
            self.messages.extend((now, line) for line in data.decode().split("\n") if line)

    def lines(self, start: str, since: float = 0.0) -> list[tuple[float, str]]:
        return [(t, m) for t, m in self.messages if m.startswith(start) and t >= since]

    async def wait_for(self, start: str, since: float = 0.0, count: int = 1, timeout: float = 20.0) -> list[tuple[float, str]]:
        await until(lambda: len(self.lines(start, since)) >= count, timeout=timeout, what=f"{count} x {start}")
        return self.lines(start, since)


def env_for(ns: NotifySocket, watchdog_usec: int | None = None) -> dict[str, str]:
    env = {"NOTIFY_SOCKET": ns.name}
    if watchdog_usec is not None:
        env["WATCHDOG_USEC"] = str(watchdog_usec)
    return env


async def test_ready_status_watchdog_pings_and_stopping():
    async with NotifySocket() as ns, Daemon("--simulate", env=env_for(ns, 1_000_000)) as d:
        (t_ready, _), = await ns.wait_for("READY=1")
        # READY means Zenoh serves and the port was tried: the status answers now.
        status = await d.connect(timeout=5)
        assert status["prefix"] == d.prefix
        await ns.wait_for("STATUS=connected to the MCU", timeout=10)

        # WATCHDOG_USEC=1 s: a ping every half of it, from the event loop.
        pings = await ns.wait_for("WATCHDOG=1", since=t_ready, count=8, timeout=20)
        gaps = [b - a for (a, _), (b, _) in zip(pings, pings[1:])]
        assert 0.35 <= statistics.median(gaps) <= 0.7, gaps  # half the period, not the period

        # A stopped daemon (a hung loop, for systemd) pings no more...
        d.signal(signal.SIGSTOP)
        stopped_at = time.monotonic()
        try:
            await asyncio.sleep(1.5)  # three periods of silence is what systemd would see
        finally:
            d.signal(signal.SIGCONT)
        resumed_at = time.monotonic()
        # ...and pings again once it runs: the marker that the socket still worked.
        await ns.wait_for("WATCHDOG=1", since=resumed_at, timeout=10)
        silent = [t for t, _ in ns.lines("WATCHDOG=1", since=stopped_at + 0.2) if t < resumed_at]
        assert silent == [], silent

        t_term = time.monotonic()
        d.signal(signal.SIGTERM)
        await ns.wait_for("STOPPING=1", since=t_term, timeout=10)
        assert await asyncio.wait_for(d.proc.wait(), 15) == 0


async def test_ready_waits_for_zenoh_and_the_start_is_extended_meanwhile():
    # A client-mode bridge whose router is not up yet: no READY, but the start
    # timeout is extended while it waits; READY once the router answers.
    router = Router()
    async with NotifySocket() as ns, Daemon("--simulate", "--mode", "client", "--connect", f"tcp/127.0.0.1:{router.zport}", env=env_for(ns)) as d:
        await ns.wait_for("EXTEND_TIMEOUT_USEC=", count=2, timeout=20)
        assert ns.lines("READY=1") == []
        status_lines = [m for _, m in ns.lines("STATUS=")]
        assert status_lines and status_lines[0].startswith("STATUS=starting"), status_lines
        async with router:
            await ns.wait_for("READY=1", timeout=30)
            d.zport = router.zport
            await d.connect(timeout=15)


def _is_stop(cmd) -> bool:
    return isinstance(cmd, InverseKinematics) and (cmd.x, cmd.y, cmd.rotation) == (0, 0, 0)


async def test_a_killed_bridge_restarted_at_once_stops_the_robot():
    """Restart=always with the unit's RestartSec: the new bridge's connect
    stop halts the robot the dead one left moving. Here the restart is
    immediate; docs/deployment.md gives the figure and adds RestartSec."""
    async with VirtualMcu(seed=91) as mcu:
        first = Daemon(port=mcu.path, env={"MCU_BRIDGE_MOTION_TIMEOUT": "0"})  # nothing but the restart may stop it
        async with first:
            await first.connect()
            await first.wait_state("connected")
            ok, reply = await _call(first, "inverse_kinematics", {"x": 0.3, "y": 0.0, "rotation": 0.0})
            assert ok, reply
            await until(lambda: any(v != 0 for v in mcu.model.motors_target_velocity), what="the robot moving")
            killed_at = time.monotonic()
            first.signal(signal.SIGKILL)
            assert await asyncio.wait_for(first.proc.wait(), 10) == -signal.SIGKILL
            async with Daemon(port=mcu.path, prefix=first.prefix):
                await until(lambda: any(t >= killed_at and _is_stop(c) for t, c in mcu.commands), timeout=15, what="the restarted bridge's stop")
                stopped_at = min(t for t, c in mcu.commands if t >= killed_at and _is_stop(c))
                print(f"SIGKILL -> stop written by the restarted bridge: {stopped_at - killed_at:.3f} s")
                await until(lambda: all(v == 0 for v in mcu.model.motors_target_velocity), what="the wheels' targets at 0")
            first.proc = None  # reaped above


async def _call(d: Daemon, name: str, args: dict):
    from harness import query

    return await query(d.session, f"{d.prefix}/cmd/{name}", args)
