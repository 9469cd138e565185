"""FramePublisher: decoded MCU frames -> Zenoh samples, reply frames -> the router.

Every frame type has its key (`FRAME_KEY`) under the prefix, and every
sample carries a per-key sequence number and the receive time in its
attachment. Each key's congestion control is a setting: "drop" puts run
right here on the loop (they never block), "block" puts on a thread of
their own, bounded so that a subscriber which blocks for good cannot make
the bridge's memory grow.

Reply frames (everything but McuData) also go to the command router, which
waits for them, from the first frame on: before Zenoh is up too.

This is the hot path: `on_frames` is the serial link's callback, called on
the loop for every chunk read. Nothing on it waits.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging

import msgspec
import zenoh

from ..protocol import FRAME_KEY, McuData, McuSerialNumber
from .zenoh_glue import JSON, attachment

# The bridge's parts log as the bridge: its log lines read as they always have.
log = logging.getLogger(__name__)

_CONGESTION = {"drop": zenoh.CongestionControl.DROP, "block": zenoh.CongestionControl.BLOCK}
#: Puts waiting for a blocked subscriber ("block" congestion) before new ones are dropped.
MAX_PENDING_PUTS = 16384  # about 10 MB of JSON; minutes of replies, 160 s of data at 100 Hz


class FramePublisher:
    def __init__(self, status) -> None:
        #: The CommandRouter, set once it is made (before the link runs): reply frames go to it.
        self.router = None
        #: The ROS 2 side (with --ros2), set once it is made: McuData frames go to it too.
        self.ros2 = None
        self.serial_number: str | None = None
        self.frames_published = 0
        self.publishes_dropped = 0
        self._status = status  # the StatusReporter: its stall flag, its change event
        self._seq: dict[str, int] = {}
        self._encoder = msgspec.json.Encoder()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._blocking: set[str] = set()
        self._pool_pending = 0
        # Puts that may block (congestion control "block") run here, never on the loop.
        self._put_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="zenoh-put")
        self._loop: asyncio.AbstractEventLoop | None = None

    def declare(self, session: zenoh.Session, prefix: str, *, data_congestion: str, reply_congestion: str) -> None:
        """A publisher per frame key: from now on frames are published."""
        self._loop = asyncio.get_running_loop()
        for frame_type, key in FRAME_KEY.items():
            mode = data_congestion if frame_type is McuData else reply_congestion
            self._publishers[key] = session.declare_publisher(
                f"{prefix}/{key}", encoding=JSON, congestion_control=_CONGESTION[mode]
            )
            if mode == "block":
                self._blocking.add(key)

    def on_frames(self, frames: list, rx_ns: int) -> None:
        if not self._publishers:  # Zenoh not up yet: replies still reach the router
            for frame in frames:
                if type(frame) is not McuData:
                    self._on_reply_frame(frame)
            return
        ros2 = self.ros2
        for frame in frames:
            key = FRAME_KEY[type(frame)]
            payload = self._encoder.encode(frame)
            seq = self._seq.get(key, 0) + 1
            self._seq[key] = seq
            pub = self._publishers[key]
            att = attachment(seq, rx_ns)
            if key in self._blocking:
                if self._pool_pending >= MAX_PENDING_PUTS:
                    # A subscriber that blocks "block" puts for good must not
                    # make the bridge's memory grow: beyond the bound, drop.
                    self.publishes_dropped += 1
                    continue
                self._pool_pending += 1
                self._put_pool.submit(self._put_pooled, pub, payload, att)
            else:
                self._put(pub, payload, att)
            self.frames_published += 1
            if ros2 is not None and key == "data":
                ros2.on_data(frame, rx_ns)  # after the native put: its latency stays as it was
            if key != "data":
                self._on_reply_frame(frame)
        status = self._status
        if status.stalled:
            status.frames_resumed()

    def _on_reply_frame(self, frame) -> None:
        self.router.on_frame(frame)
        if isinstance(frame, McuSerialNumber) and frame.serial_number != self.serial_number:
            self.serial_number = frame.serial_number
            self._status.dirty.set()

    def _put_pooled(self, pub, payload: bytes, attachment: bytes) -> None:
        try:
            self._put(pub, payload, attachment)
        finally:
            self._loop.call_soon_threadsafe(self._put_done)

    def _put_done(self) -> None:
        self._pool_pending -= 1

    def _put(self, pub, payload: bytes, attachment: bytes) -> None:
        try:
            pub.put(payload, attachment=attachment)
        except Exception as e:  # a closing session must not kill the reader
            log.debug("put failed: %s", e)

    async def drain(self, timeout: float) -> None:
        """End the put thread (off the loop, bounded: a put stuck on a
        blocking subscriber must not hold the shutdown)."""
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(asyncio.to_thread(self._put_pool.shutdown, wait=True, cancel_futures=True), timeout)

    def undeclare(self) -> None:
        for pub in self._publishers.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._publishers.clear()
