"""The bridge status document (`<prefix>/status`) and the rate meter behind it."""

from __future__ import annotations

import collections
from typing import Literal

import msgspec


# The `ros2` block, present while `run --ros2` is on (no docstring: it would
# become the schema's description).
class Ros2Status(msgspec.Struct, kw_only=True):
    domain_id: int
    node: str  # fully qualified node name
    #: Samples put on the rmw_zenoh topics, per topic.
    published: dict[str, int]
    #: Samples taken from the subscribed topics, per topic.
    received: dict[str, int]
    #: Samples dropped before becoming a command: no or a malformed rmw_zenoh
    #: attachment, not the topic's type, or a value the protocol refuses.
    invalid: int
    #: Commands the router refused with `read_only`.
    refused_read_only: int
    #: Commands that failed otherwise (not_connected, timeout...).
    commands_failed: int
    #: Frames the ROS side could not publish (logged once per kind; the
    #: native keys are published regardless).
    publish_errors: int = 0


class BridgeStatus(msgspec.Struct, kw_only=True):
    state: Literal["connected", "disconnected"]
    port: str
    device: str | None
    serial_number: str | None
    firmware_revision: str | None
    frames: dict[str, int]
    bytes_discarded: int
    resyncs: int
    data_rate_hz: float
    reconnects: int
    watchdog_stops: int
    watchdog_armed: bool
    uptime_s: float
    last_frame_age_s: float | None
    stalled: bool
    read_only: bool
    motion_timeout: float
    commands_ok: dict[str, int]
    commands_failed: dict[str, int]
    invalid_requests: int
    gets_retried: int
    frames_published: int
    #: Frames not published because "block" puts were stuck (see MAX_PENDING_PUTS).
    publishes_dropped: int
    last_error: str | None
    #: This bridge's Zenoh session id.
    zid: str | None = None
    #: Zenoh ids of the other bridges serving this prefix now (their
    #: `<prefix>/bridges/<zid>` tokens are live): two robots answering one
    #: prefix. Empty when all is well.
    conflict: list[str] = []
    #: False while a client-mode bridge (or a peer with connect endpoints)
    #: has no Zenoh link; it serves as soon as one comes back.
    zenoh_connected: bool = True
    #: The bridge is shutting down: motion and configuration are refused.
    closing: bool = False
    #: Moving commands refused or dropped unwritten (shutting down, or stale in the queue).
    motion_refused: int = 0
    #: Queries answered `busy` because too many were in flight.
    queries_busy: int = 0
    #: Queries left unanswered because replies were stuck behind congested queriers.
    replies_dropped: int = 0
    #: asyncio tasks and open file descriptors of the daemon: flat over time, or a leak.
    tasks: int
    open_fds: int
    prefix: str
    version: str
    #: The ROS 2 side's counters; null unless the bridge runs with --ros2.
    ros2: Ros2Status | None = None
    #: The recording this status is replayed from (`mcu-bridge replay`): no
    #: robot is behind it. Null from a live bridge.
    replay: str | None = None


class RateMeter:
    """Events per second over the last `window` seconds, from periodic samples
    of a running count (cheap: nothing is done per event)."""

    def __init__(self, window: float = 2.0) -> None:
        self.window = window
        self._samples: collections.deque[tuple[float, int]] = collections.deque()

    def sample(self, now: float, count: int) -> None:
        self._samples.append((now, count))
        while len(self._samples) > 2 and now - self._samples[1][0] >= self.window:
            self._samples.popleft()

    def rate(self) -> float:
        if len(self._samples) < 2:
            return 0.0
        (t0, c0), (t1, c1) = self._samples[0], self._samples[-1]
        if t1 <= t0 or c1 < c0:
            return 0.0
        return (c1 - c0) / (t1 - t0)

    def reset(self) -> None:
        self._samples.clear()
