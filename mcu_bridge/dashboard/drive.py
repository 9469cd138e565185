"""The drive pad's logic, apart from its buttons: while any direction is held
it sends `inverse_kinematics` at 10 Hz through the bridge (so the bridge's
motion watchdog sees a live source); when the last one is released, or the
page goes away, it sends one stop.

No UI here; the page maps pointer and key events to press()/release()."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable, Callable

log = logging.getLogger("mcu_bridge.dashboard")

RATE_HZ = 10.0

#: direction -> (x, y, rotation) unit vector: forward is +x, left is +y,
#: counter-clockwise rotation is +rotation (ROS REP 103, as the firmware).
DIRECTIONS: dict[str, tuple[float, float, float]] = {
    "forward": (1.0, 0.0, 0.0),
    "back": (-1.0, 0.0, 0.0),
    "left": (0.0, 1.0, 0.0),
    "right": (0.0, -1.0, 0.0),
    "rotate_left": (0.0, 0.0, 1.0),
    "rotate_right": (0.0, 0.0, -1.0),
}

Send = Callable[[float, float, float], Awaitable[None]]


class DrivePad:
    """`send(x, y, rotation)` is the bridge query; `on_error(exc)` is told of
    a failed one (the hold then ends: repeating a refused command ten times a
    second helps nobody)."""

    def __init__(
        self,
        send: Send,
        on_error: Callable[[Exception], None],
        *,
        speed: float = 0.2,
        turn: float = 1.0,
        hold_timeout: float | None = None,
    ) -> None:
        """With `hold_timeout`, a hold also needs heartbeat() at least that
        often: the page confirms that it is still held. Without them (a
        browser frozen, a network gone quiet, before any socket timeout
        notices) the pad sends one stop and nothing more until they resume."""
        self._send = send
        self._on_error = on_error
        self.speed = speed
        self.turn = turn
        self.hold_timeout = hold_timeout
        self.held: set[str] = set()
        self._task: asyncio.Task | None = None
        self._last_beat = 0.0
        self.sent = 0  # motion commands sent (for tests and the page)
        self.stops = 0
        self.lapses = 0  # holds paused because the heartbeats stopped

    def heartbeat(self) -> None:
        self._last_beat = asyncio.get_running_loop().time()

    def vector(self) -> tuple[float, float, float]:
        x = y = r = 0.0
        for d in self.held:
            dx, dy, dr = DIRECTIONS[d]
            x, y, r = x + dx, y + dy, r + dr
        clamp = lambda v: max(-1.0, min(1.0, v))  # noqa: E731
        return clamp(x) * self.speed, clamp(y) * self.speed, clamp(r) * self.turn

    @property
    def moving(self) -> bool:
        return self._task is not None and not self._task.done()

    def press(self, direction: str) -> None:
        if direction not in DIRECTIONS:
            raise ValueError(f"unknown direction {direction!r}")
        self.held.add(direction)
        self.heartbeat()
        if not self.moving:
            self._task = asyncio.create_task(self._repeat(), name="drive pad")

    async def release(self, direction: str | None = None) -> None:
        """Release one direction, or all (None). Stops when nothing is held."""
        if direction is None:
            self.held.clear()
        else:
            self.held.discard(direction)
        if not self.held:
            await self.stop()

    async def stop(self) -> None:
        """End any hold and send one stop (even when not moving: cheap, and a
        stop that is sent twice is better than one that is missed)."""
        self.held.clear()
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(BaseException):
                await task
        try:
            await self._send(0.0, 0.0, 0.0)
            self.stops += 1
        except Exception as e:
            self._on_error(e)

    async def _repeat(self) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / RATE_HZ
        next_at = loop.time()
        lapsed = False
        while self.held:
            try:
                if self.hold_timeout is not None and loop.time() - self._last_beat > self.hold_timeout:
                    if not lapsed:  # one stop; the hold resumes if the heartbeats do
                        lapsed = True
                        self.lapses += 1
                        log.warning("drive pad: the page stopped confirming the hold; stopping")
                        await self._send(0.0, 0.0, 0.0)
                        self.stops += 1
                else:
                    lapsed = False
                    await self._send(*self.vector())
                    self.sent += 1
            except asyncio.CancelledError:
                raise
            except Exception as e:
                self.held.clear()
                self._on_error(e)
                return
            next_at += period
            # On a late tick, send now rather than bunching up to catch up.
            next_at = max(next_at, loop.time())
            await asyncio.sleep(next_at - loop.time())
