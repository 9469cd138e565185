"""CommandRouter: validated commands -> the serial link, replies -> callers.

It applies the bridge's policies between a request and the wire: read-only
mode, the motion watchdog, gets that wait for their reply frame with retries
(shared by concurrent callers), and the counters the status reports.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

from .protocol import Command, InverseKinematics, Motor, SetMotorMaximumSpeed, SoftwareEmergencyStop
from .requests import RequestError
from .serial_link import NotConnected, WriteTimeout

log = logging.getLogger(__name__)

STOP = InverseKinematics(x=0.0, y=0.0, rotation=0.0)


def _engages_estop(cmd: Command) -> bool:
    # Anyone allowed to watch may stop the robot (CONTRACT, second release).
    return isinstance(cmd, SoftwareEmergencyStop) and cmd.enabled is True


class CommandRouter:
    def __init__(
        self,
        send: Callable,  # async (bytes) -> None, raising NotConnected / WriteTimeout
        *,
        motion_timeout: float = 0.5,
        get_attempts: int = 3,
        get_interval: float = 0.25,
        read_only: bool = False,
        is_connected: Callable[[], bool] = lambda: True,
        on_change: Callable[[], None] = lambda: None,
    ) -> None:
        self._send = send
        self.motion_timeout = motion_timeout
        self.get_attempts = get_attempts
        self.get_interval = get_interval
        self.read_only = read_only
        self._is_connected = is_connected
        self._on_change = on_change
        # One in-flight request per reply type; every concurrent caller awaits it.
        self._pending: dict[type, asyncio.Future] = {}
        self._waiters: dict[type, list[asyncio.Future]] = {}
        # Watchdog: which wheels were last commanded to move.
        self._moving = [False] * 4
        self._watchdog: asyncio.TimerHandle | None = None
        self._stop_pending = False
        self.watchdog_stops = 0
        self.commands_ok: dict[str, int] = {}
        self.commands_failed: dict[str, int] = {}
        self.gets_retried = 0

    # --- replies from the MCU --------------------------------------------

    def on_frame(self, frame) -> None:
        waiters = self._waiters.get(type(frame))
        if waiters:
            for fut in waiters:
                if not fut.done():
                    fut.set_result(frame)
            waiters.clear()

    # --- executing ------------------------------------------------------

    async def execute(self, cmd: Command):
        """Run one validated command: None for plain commands, the reply frame
        for gets. Raises RequestError with the contract's codes."""
        name = cmd.name
        try:
            if self.read_only and cmd.kind != "get" and not _engages_estop(cmd):
                raise RequestError("read_only", f"{name} refused: the bridge runs in read-only mode")
            if not self._is_connected():
                raise RequestError("not_connected", f"{name}: serial link to the MCU is down")
            if cmd.reply is not None:
                result = await self._get(cmd)
            else:
                await self._write(cmd)
                self._after_motion(cmd)
                result = None
        except RequestError:
            self.commands_failed[name] = self.commands_failed.get(name, 0) + 1
            raise
        self.commands_ok[name] = self.commands_ok.get(name, 0) + 1
        return result

    async def _write(self, cmd: Command) -> None:
        try:
            await self._send(cmd._pack())
        except NotConnected as e:
            raise RequestError("not_connected", f"{cmd.name}: {e}") from None
        except WriteTimeout as e:
            raise RequestError("timeout", f"{cmd.name}: {e}") from None

    async def _get(self, cmd: Command):
        kind = cmd.reply
        pending = self._pending.get(kind)
        if pending is None:
            pending = asyncio.ensure_future(self._request(cmd))
            self._pending[kind] = pending
            pending.add_done_callback(lambda f, k=kind: self._request_done(k, f))
        # shield: one caller going away must not cancel the others' request.
        return await asyncio.shield(pending)

    def _request_done(self, kind: type, fut: asyncio.Future) -> None:
        if self._pending.get(kind) is fut:
            del self._pending[kind]
        if not fut.cancelled():
            fut.exception()  # retrieved here, so a request nobody awaits any more is not logged as lost

    async def _request(self, cmd: Command):
        loop = asyncio.get_running_loop()
        kind = cmd.reply
        fut = loop.create_future()
        # Registered before the first write: a reply can only be to this request
        # or a later one, never a frame from before it was asked for.
        self._waiters.setdefault(kind, []).append(fut)
        try:
            for attempt in range(self.get_attempts):
                if attempt:
                    self.gets_retried += 1
                await self._write(cmd)
                done, _ = await asyncio.wait({fut}, timeout=self.get_interval)
                if done:
                    return fut.result()
            raise RequestError(
                "timeout",
                f"{cmd.name}: the MCU did not answer after {self.get_attempts} attempts "
                f"{self.get_interval:g} s apart",
            )
        finally:
            waiters = self._waiters.get(kind)
            if waiters and fut in waiters:
                waiters.remove(fut)
            fut.cancel()

    # --- motion watchdog ------------------------------------------------

    def _after_motion(self, cmd: Command) -> None:
        if isinstance(cmd, InverseKinematics):
            moving = cmd.x != 0.0 or cmd.y != 0.0 or cmd.rotation != 0.0
            self._moving = [moving] * 4
        elif isinstance(cmd, Motor):
            self._moving[cmd.motor] = cmd.velocity != 0.0
        elif isinstance(cmd, SetMotorMaximumSpeed):
            self._moving = [False] * 4  # the firmware zeroes the targets
        else:
            return
        self._stop_pending = False
        self._rearm()

    def _rearm(self) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None
        if any(self._moving) and self.motion_timeout > 0:
            loop = asyncio.get_running_loop()
            self._watchdog = loop.call_later(self.motion_timeout, self._watchdog_fired)

    @property
    def watchdog_armed(self) -> bool:
        return self._watchdog is not None

    def _watchdog_fired(self) -> None:
        self._watchdog = None
        self._moving = [False] * 4
        self.watchdog_stops += 1
        log.warning("motion watchdog: no motion command for %.2f s, stopping the robot", self.motion_timeout)
        if self._is_connected():
            asyncio.ensure_future(self._send_stop("watchdog"))
        else:
            # Send it as soon as the link is back: the MCU keeps its last target.
            self._stop_pending = True
        self._on_change()

    async def _send_stop(self, why: str) -> bool:
        try:
            await self._send(STOP._pack())
            return True
        except (NotConnected, WriteTimeout) as e:
            log.warning("could not send the %s stop: %s", why, e)
            self._stop_pending = True
            return False

    async def on_connected(self) -> None:
        """Called after each (re)connect."""
        if self._stop_pending:
            self._stop_pending = False
            await self._send_stop("pending watchdog")

    async def stop_robot(self) -> bool:
        """Shutdown: send inverse_kinematics 0,0,0 if the link is up."""
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None
        self._moving = [False] * 4
        if not self._is_connected():
            return False
        return await self._send_stop("shutdown")

    def close(self) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None
        for fut in self._pending.values():
            fut.cancel()
