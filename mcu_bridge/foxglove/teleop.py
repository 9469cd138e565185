"""Driving from Foxglove's Teleop panel: a client that publishes a
`geometry_msgs/Twist` (JSON) on `<robot>/cmd_vel` drives that robot, with
`inverse_kinematics` x = linear.x, y = linear.y, rotation = angular.z.

When that client's channel goes away (it unadvertises it, or it
disconnects, cleanly or not), the robot is sent a stop at once: a closed
browser tab does not leave the robot driving until the bridge's watchdog
notices. Each command is the robot's `McuClient` call, as for a service,
so the bridge's validation, read-only mode and watchdog apply.

The SDK calls the listener on its own threads; each callback only hands
the velocity (or the stop) to the loop. On the loop, one command per robot
is in flight and the newest velocity wins, so a slow bridge never queues
stale motion, and one older than STALE_AFTER when its turn comes is dropped.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable

import msgspec

from ..client import McuClient, McuError

log = logging.getLogger("mcu_bridge.foxglove")

TOPIC_SUFFIX = "/cmd_vel"
STOP = (0.0, 0.0, 0.0)
#: A velocity older than this when its turn comes (it waited behind a slow
#: reply) is dropped, never sent: the bridge's default motion_timeout, the
#: age at which the bridge drops a queued command of its own. A stop is
#: always sent.
STALE_AFTER = 0.5


class _Vector3(msgspec.Struct):
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


class Twist(msgspec.Struct):
    """geometry_msgs/Twist: what the Teleop panel publishes."""

    linear: _Vector3 = msgspec.field(default_factory=_Vector3)
    angular: _Vector3 = msgspec.field(default_factory=_Vector3)


_twist = msgspec.json.Decoder(Twist)


def velocity_of(data: bytes) -> tuple[float, float, float] | None:
    """(x, y, rotation) of a Twist; None for anything else."""
    try:
        t = _twist.decode(data)
    except msgspec.DecodeError:
        return None
    return (t.linear.x, t.linear.y, t.angular.z)


class Teleop:
    """A foxglove ServerListener (the methods the SDK calls by name)."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._robot_client: Callable[[str], McuClient | None] = lambda robot: None
        #: (client id, client channel id) -> robot, for the accepted channels.
        self._channels: dict[tuple[int, int], str] = {}
        self._pending: dict[str, tuple[tuple[float, float, float], float]] = {}  # robot -> (velocity, monotonic)
        self._senders: dict[str, asyncio.Task] = {}
        self._warned: set[tuple[str, str]] = set()  # (robot, error code): said once, not at the panel's rate
        self._closed = False

    def attach(self, robot_client: Callable[[str], McuClient | None]) -> None:
        """Where a robot's client comes from (None: not a robot this server serves)."""
        self._robot_client = robot_client

    # --- on the SDK's threads -------------------------------------------------

    def on_client_advertise(self, client, channel) -> None:
        if channel.topic.endswith(TOPIC_SUFFIX) and channel.encoding == "json":
            self._hand(self._advertised, (client.id, channel.id), channel.topic[: -len(TOPIC_SUFFIX)])

    def on_message_data(self, client, client_channel_id: int, data: bytes) -> None:
        velocity = velocity_of(data)
        if velocity is not None:
            self._hand(self._drive, (client.id, client_channel_id), velocity)

    def on_client_unadvertise(self, client, client_channel_id: int) -> None:
        # Also called for each of a client's channels when it disconnects.
        self._hand(self._gone, (client.id, client_channel_id))

    # The SDK calls these for every listener, whatever it serves: a missing
    # one is an ERROR line in the log at each subscription.
    def on_subscribe(self, client, channel) -> None:
        pass

    def on_unsubscribe(self, client, channel) -> None:
        pass

    def _hand(self, fn, *args) -> None:
        try:
            self._loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:
            pass  # the loop has closed: the server is ending (and stops what it drove)

    # --- on the loop ------------------------------------------------------------

    def _advertised(self, key: tuple[int, int], robot: str) -> None:
        if self._robot_client(robot) is None:
            log.warning("teleop on %s%s ignored: no robot %r is served here", robot, TOPIC_SUFFIX, robot)
            return
        self._channels[key] = robot
        log.info("teleop of %s by Foxglove client %d", robot, key[0])

    def _drive(self, key: tuple[int, int], velocity: tuple[float, float, float]) -> None:
        robot = self._channels.get(key)
        if robot is not None and not self._closed:
            self._send(robot, velocity)

    def _gone(self, key: tuple[int, int]) -> None:
        robot = self._channels.pop(key, None)
        if robot is not None:
            log.info("teleop of %s by Foxglove client %d ended: stopping it", robot, key[0])
            self._send(robot, STOP)

    def _send(self, robot: str, velocity: tuple[float, float, float]) -> None:
        self._pending[robot] = (velocity, time.monotonic())
        task = self._senders.get(robot)
        if task is None or task.done():
            self._senders[robot] = asyncio.create_task(self._sender(robot), name=f"teleop {robot}")

    async def _sender(self, robot: str) -> None:
        while (pending := self._pending.pop(robot, None)) is not None:
            velocity, came = pending
            if velocity != STOP and time.monotonic() - came > STALE_AFTER:
                first = (robot, "stale") not in self._warned
                self._warned.add((robot, "stale"))
                log.log(logging.WARNING if first else logging.DEBUG,
                        "teleop of %s: a velocity %.2f s old dropped (a slow reply held it)", robot, time.monotonic() - came)
                continue
            client = self._robot_client(robot)
            if client is None:
                return
            x, y, rotation = velocity
            try:
                await client.inverse_kinematics(x, y, rotation)
            except McuError as e:
                # The bridge refused it (read-only, out of range) or did not
                # answer; a refused stop leaves its watchdog to stop the robot.
                first = (robot, e.code) not in self._warned
                self._warned.add((robot, e.code))
                log.log(logging.WARNING if first else logging.DEBUG, "teleop of %s: %s", robot, e)

    async def close(self) -> None:
        """Drive no more; let the commands already handed over (a last stop) go out."""
        self._closed = True
        await asyncio.sleep(0)  # the callbacks the SDK handed over before it stopped
        tasks = [t for t in self._senders.values() if not t.done()]
        if tasks:
            await asyncio.wait(tasks, timeout=5.0)
