"""CommandRouter: validated commands -> the serial link, replies -> callers.

It applies the bridge's policies between a request and the wire: read-only
mode, the motion watchdog, gets that wait for their reply frame with retries
(shared by concurrent callers), the closing state, and the counters the
status reports.

It is the one path to the wire: every command is validated and encoded here
(`Command.encode`), whoever built it, so a Struct made by hand with an
out-of-range motor or a NaN never becomes bytes.

Closing (as wsproto refuses to send after a CloseConnection): from the first
moment of shutdown every command is refused with `shutting_down` (a get's
retry included), the moving commands already queued are dropped unwritten,
and the stop, queued behind whatever else was already waiting, is the last
command written.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable

from ..common.requests import RequestError
from ..protocol import (
    Command,
    CommandError,
    InverseKinematics,
    Motor,
    SavePid,
    SetMotorMaximumSpeed,
    SoftwareEmergencyStop,
)
from .serial_link import MotionRefused, NotConnected, WriteTimeout

log = logging.getLogger(__name__)

STOP = InverseKinematics(x=0.0, y=0.0, rotation=0.0)
#: After `save_pid` the MCU erases and programs flash inside its USB
#: interrupt: no telemetry, no replies, no commands for about 1 s (2 s at the
#: chip's worst-case erase). Gets wait this long after it before asking.
FLASH_WRITE_HOLD = 2.5


def moves(cmd: Command) -> bool:
    """Whether a command sets a non-zero wheel target (a stop does not)."""
    if isinstance(cmd, InverseKinematics):
        return cmd.x != 0.0 or cmd.y != 0.0 or cmd.rotation != 0.0
    if isinstance(cmd, Motor):
        return cmd.velocity != 0.0
    return False


def allowed_read_only(cmd: Command) -> bool:
    """Read-only mode still lets anyone who may watch the robot stop it."""
    return cmd.kind == "get" or (isinstance(cmd, SoftwareEmergencyStop) and cmd.enabled)


class CommandRouter:
    def __init__(
        self,
        send: Callable,  # async (bytes, *, moves, deadline) -> None, raising NotConnected / WriteTimeout / MotionRefused
        *,
        submit: Callable | None = None,  # send without the await: (bytes, *, moves, deadline) -> Future | None (done)
        close_motion: Callable[[], None] = lambda: None,
        motion_timeout: float = 0.5,
        get_attempts: int = 3,
        get_interval: float = 0.25,
        read_only: bool = False,
        is_connected: Callable[[], bool] = lambda: True,
        on_change: Callable[[], None] = lambda: None,
        has_telemetry: Callable[[], bool] = lambda: True,
        on_flash_write: Callable[[float], None] = lambda seconds: None,
    ) -> None:
        self._send = send
        self._submit = submit
        self._close_motion = close_motion
        self.closing = False
        self.motion_timeout = motion_timeout
        self.get_attempts = get_attempts
        self.get_interval = get_interval
        self.read_only = read_only
        self._is_connected = is_connected
        self._on_change = on_change
        self._has_telemetry = has_telemetry
        self._on_flash_write = on_flash_write
        self._flash_busy_until = 0.0  # monotonic
        # One in-flight request per reply type; every concurrent caller awaits it.
        self._pending: dict[type, asyncio.Future] = {}
        self._waiters: dict[type, list[asyncio.Future]] = {}
        # Watchdog: which wheels were last commanded to move.
        self._moving = [False] * 4
        # Moving commands handed to the link and not yet written or dropped:
        # the wheels may be about to move although _moving does not say so yet.
        self._moving_in_flight = 0
        self._watchdog: asyncio.TimerHandle | None = None  # due at or before _due
        self._due = 0.0  # loop time the watchdog fires at, while armed
        self.watchdog_stops = 0
        self.motion_refused = 0  # refused or dropped: shutting down, or stale in the queue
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

    async def execute(self, cmd: Command, *, since: float | None = None):
        """Run one command: None for plain commands, the reply frame for
        gets. Raises RequestError with the contract's codes. `since`
        (monotonic): when the command came, if it waited before it got
        here (a ROS topic's queue): a moving one is stale motion_timeout
        after that, not after now."""
        name = cmd.name
        try:
            self._admit(cmd)
            if cmd.reply is not None:
                result = await self._get(cmd)
            else:
                await self._write(cmd, since)
                self._written(cmd)
                result = None
        except RequestError:
            self.commands_failed[name] = self.commands_failed.get(name, 0) + 1
            raise
        self.commands_ok[name] = self.commands_ok.get(name, 0) + 1
        return result

    def start(self, cmd: Command, written: Callable[[], None] | None = None) -> asyncio.Future | None:
        """`execute` without a task where it can be: for a plain command the
        checks, the validation and the hand-over to the link happen now, and
        when the link wrote it at once (its writer idle: the usual case) the
        command is done here: `written()` is called as soon as its bytes are
        out (the caller's reply leaves while the router does what follows
        from the command, before anything else runs on the loop), and start
        returns None. Otherwise it returns a future of what `execute`
        returns (a get, or a command waiting for the port), and `written` is
        not called. Raises RequestError at once for a command refused before
        the wire. The rules are `execute`'s, in the same order."""
        if cmd.reply is not None or self._submit is None:
            return asyncio.ensure_future(self.execute(cmd))
        name = cmd.name
        try:
            self._admit(cmd)
            data, mv, deadline = self._encode(cmd)
            try:
                fut = self._submit(data, moves=mv, deadline=deadline)
            except (NotConnected, WriteTimeout, MotionRefused) as e:
                raise self._refusal(cmd, e) from None
        except RequestError:
            self.commands_failed[name] = self.commands_failed.get(name, 0) + 1
            raise
        if fut is not None:
            task = asyncio.ensure_future(self._complete(cmd, fut))
            if mv:  # counted from now (not from the task's start) until it ends, however it ends
                self._moving_in_flight += 1
                task.add_done_callback(self._moving_landed)
            return task
        try:
            if written is not None:
                written()
        finally:  # the bytes are out: the watchdog must know, whatever the caller did
            self._written(cmd)
            self.commands_ok[name] = self.commands_ok.get(name, 0) + 1
        return None

    def _moving_landed(self, _task) -> None:
        self._moving_in_flight -= 1

    async def _complete(self, cmd: Command, fut: asyncio.Future) -> None:
        name = cmd.name
        try:
            try:
                await fut
            except (NotConnected, WriteTimeout, MotionRefused) as e:
                raise self._refusal(cmd, e) from None
        except RequestError:
            self.commands_failed[name] = self.commands_failed.get(name, 0) + 1
            raise
        self._written(cmd)
        self.commands_ok[name] = self.commands_ok.get(name, 0) + 1

    def _admit(self, cmd: Command) -> None:
        name = cmd.name
        if self.closing:
            self.motion_refused += cmd.kind == "motion"
            raise RequestError("shutting_down", f"{name} refused: the bridge is shutting down")
        if self.read_only and not allowed_read_only(cmd):
            raise RequestError("read_only", f"{name} refused: the bridge runs in read-only mode")
        if not self._is_connected():
            raise RequestError("not_connected", f"{name}: serial link to the MCU is down")
        if isinstance(cmd, SavePid):
            self._check_save_pid()

    def _written(self, cmd: Command) -> None:
        """A plain command reached the wire: what follows from it."""
        if isinstance(cmd, SavePid):
            self._flash_busy_until = time.monotonic() + FLASH_WRITE_HOLD
            self._on_flash_write(FLASH_WRITE_HOLD)
        self._after_motion(cmd)

    def _encode(self, cmd: Command, since: float | None = None) -> tuple[bytes, bool, float | None]:
        try:
            data = cmd.encode()  # validates: the only way a command becomes bytes
        except CommandError as e:
            raise RequestError("invalid_request", str(e)) from None
        mv = moves(cmd)
        # A moving command that waits longer than the watchdog's timeout in
        # the queue would be a stale velocity: it is dropped unwritten.
        deadline = (time.monotonic() if since is None else since) + self.motion_timeout if mv and self.motion_timeout > 0 else None
        return data, mv, deadline

    def _refusal(self, cmd: Command, e: Exception) -> RequestError:
        """The contract's error for what the link raised."""
        if isinstance(e, NotConnected):
            return RequestError("not_connected", f"{cmd.name}: {e}")
        if isinstance(e, WriteTimeout):
            return RequestError("timeout", f"{cmd.name}: {e}")
        self.motion_refused += 1
        if e.reason == "closing":
            return RequestError("shutting_down", f"{cmd.name} refused: the bridge is shutting down")
        return RequestError(
            "timeout", f"{cmd.name}: not written within motion_timeout ({self.motion_timeout:g} s); dropped as stale"
        )

    async def write_setting(self, cmd: Command) -> None:
        """An operator's setting the daemon itself sends (reset_transform_on_
        connect), not a user's command: through the same encoder and the same
        closing check, but not refused in read-only mode and not counted as a
        client's command."""
        await self._write(cmd)

    async def _write(self, cmd: Command, since: float | None = None) -> None:
        if self.closing:  # a get's retry, or a command that raced the shutdown
            raise RequestError("shutting_down", f"{cmd.name} refused: the bridge is shutting down")
        data, mv, deadline = self._encode(cmd, since)
        self._moving_in_flight += mv
        try:
            await self._send(data, moves=mv, deadline=deadline)
        except (NotConnected, WriteTimeout, MotionRefused) as e:
            raise self._refusal(cmd, e) from None
        finally:
            self._moving_in_flight -= mv

    def _check_save_pid(self) -> None:
        # While the flash is written the control loop stops: the wheels keep
        # their last PWM and no stop (watchdog, e-stop) is taken until it
        # ends. So never while moving.
        if any(self._moving) or self._moving_in_flight:  # moving, or a moving command still on its way
            raise RequestError(
                "invalid_request",
                "save_pid refused while the robot moves: the MCU pauses its control loop for about 1 s "
                "while it writes flash; stop it first (inverse_kinematics 0,0,0)",
            )
        # The 2026-02 firmware loads the stored PID after its ~6 s boot: a
        # save before the first telemetry frame would store the defaults.
        if not self._has_telemetry():
            raise RequestError(
                "invalid_request",
                "save_pid refused: no telemetry since the MCU connected (it is still booting), "
                "and a save now would store its compile-time defaults",
            )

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
            wait = self._flash_busy_until - time.monotonic()
            if wait > 0:  # the MCU cannot answer while it writes flash
                await asyncio.sleep(min(wait, FLASH_WRITE_HOLD))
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
            self._moving = [moves(cmd)] * 4
        elif isinstance(cmd, Motor):
            self._moving[cmd.motor] = moves(cmd)
        elif isinstance(cmd, SetMotorMaximumSpeed):
            self._moving = [False] * 4  # the firmware zeroes the targets
        else:
            return
        self._rearm()

    def _rearm(self) -> None:
        """The watchdog is due motion_timeout from now. A command stream
        (100 Hz teleop) re-arms it on every command: that only moves the
        due time, and the one timer, when it comes, waits out the rest
        (`_watchdog_due`), so a command does not cancel a timer and make
        another on the loop, where every command waits its turn."""
        if not (any(self._moving) and self.motion_timeout > 0 and not self.closing):
            self._cancel_watchdog()
            return
        loop = asyncio.get_running_loop()
        due = self._due = loop.time() + self.motion_timeout
        timer = self._watchdog
        if timer is None or timer.when() > due:  # (the timer is later: motion_timeout was made shorter)
            if timer is not None:
                timer.cancel()
            self._watchdog = loop.call_at(due, self._watchdog_due)

    def _watchdog_due(self) -> None:
        loop = asyncio.get_running_loop()
        if self._due > loop.time():  # re-armed since this timer was set: wait out the rest
            self._watchdog = loop.call_at(self._due, self._watchdog_due)
            return
        self._watchdog_fired()

    def _cancel_watchdog(self) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None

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
        # else: the link writes a stop first on every (re)connect.
        self._on_change()

    async def _send_stop(self, why: str) -> bool:
        try:
            # must: written even if whoever waits for it gives up first.
            await self._send(STOP.encode(), moves=False, deadline=None, must=True)
            return True
        except (NotConnected, WriteTimeout) as e:
            log.warning("could not send the %s stop: %s", why, e)
            return False

    def on_link_up(self) -> None:
        """The link has just (re)opened; it writes a stop before anything else."""
        self._moving = [False] * 4
        self._cancel_watchdog()
        self._on_change()

    def begin_close(self) -> None:
        """Enter the closing state: refuse every command from now on and drop
        queued moving commands. Idempotent."""
        if not self.closing:
            self.closing = True
            self._cancel_watchdog()
            self._close_motion()
            self._on_change()

    async def stop_robot(self) -> bool:
        """Shutdown: close, then send inverse_kinematics 0,0,0 if the link is
        up. Since nothing moving can be queued after `begin_close`, the stop
        is the last command that moves (or stops) the robot."""
        self.begin_close()
        self._moving = [False] * 4
        if not self._is_connected():
            return False
        return await self._send_stop("shutdown")

    def close(self) -> None:
        self.begin_close()
        for fut in self._pending.values():
            fut.cancel()
