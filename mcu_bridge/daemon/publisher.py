"""FramePublisher: decoded MCU frames -> Zenoh samples, reply frames -> the router.

Every frame type has its key (`FRAME_KEY`) under the prefix, and every
sample carries a per-key sequence number and the receive time in its
attachment. Each key's congestion control is a setting: "drop" puts run
right here (they never block), "block" puts on a thread of their own,
bounded so that a subscriber which blocks for good cannot make the
bridge's memory grow.

Reply frames (everything but McuData) also go to the command router, which
waits for them, from the first frame on: before Zenoh is up too.

This is the hot path: `on_frames` is the serial link's callback, called on
the link's reader thread for every chunk read, not on the event loop.
Nothing on it waits, and it hands the loop only what the loop owns: reply
frames (for the router and the serial number), in one call per chunk that
has any; a McuData frame costs the loop nothing.
Everything it counts has this one writer; the loop only reads.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

import msgspec
import zenoh

from ..protocol import FRAME_KEY, McuData, McuSerialNumber
from .send_threads import SendThreads
from .zenoh_glue import ATTACHMENT, JSON, attachment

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
        self._status = status  # the StatusReporter: its change event
        self._seq: dict[str, int] = {}  # per key, but McuData's: _data_seq
        self._data_seq = 0
        self._encode = msgspec.json.Encoder().encode
        #: The put of <prefix>/data while its puts never block ("drop"): the
        #: usual frame's whole way, with nothing looked up per frame.
        self._data_put = None
        # Replaced whole, never changed in place: the reader thread may be
        # looking at them while the loop declares or undeclares.
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._blocking: frozenset[str] = frozenset()
        # Puts that may block (congestion control "block") run here, never on the reader.
        self._puts = SendThreads(threads=1, name="zenoh-put")
        #: The event loop, where reply frames go: set by the bridge before the link runs.
        self.loop: asyncio.AbstractEventLoop | None = None

    def declare(self, session: zenoh.Session, prefix: str, *, data_congestion: str, reply_congestion: str, ros2=None) -> None:
        """A publisher per frame key (and the ROS 2 side, if any): from now
        on frames are published."""
        publishers, blocking = {}, set()
        for frame_type, key in FRAME_KEY.items():
            mode = data_congestion if frame_type is McuData else reply_congestion
            publishers[key] = session.declare_publisher(
                f"{prefix}/{key}", encoding=JSON, congestion_control=_CONGESTION[mode]
            )
            if mode == "block":
                blocking.add(key)
        self._blocking = frozenset(blocking)
        self.ros2 = ros2  # before the publishers: a frame the reader counts is counted for both
        self._publishers = publishers  # the reader publishes from here on
        if "data" not in blocking:
            self._data_put = publishers["data"].put

    def on_frames(self, frames: list, rx_ns: int) -> None:
        """On the serial reader thread: publish, and hand reply frames to the loop."""
        replies = None
        data_put = self._data_put
        for frame in frames:
            if type(frame) is McuData:
                if data_put is not None:  # the usual frame: a put that never blocks, right here
                    self._data_seq = seq = self._data_seq + 1
                    try:
                        data_put(self._encode(frame), attachment=ATTACHMENT % (seq, rx_ns))
                    except Exception as e:  # a closing session must not kill the reader
                        log.debug("put failed: %s", e)
                    self.frames_published += 1
                elif self._publishers:
                    self._data_seq += 1
                    self._publish(frame, "data", self._data_seq, rx_ns)
                else:
                    continue  # Zenoh not up yet: nothing published, nothing counted
                ros2 = self.ros2
                if ros2 is not None:
                    ros2.on_data(frame, rx_ns)  # after the native put: its latency stays as it was
                continue
            if self._publishers:  # (Zenoh not up yet: replies still reach the router)
                key = FRAME_KEY[type(frame)]
                seq = self._seq[key] = self._seq.get(key, 0) + 1
                self._publish(frame, key, seq, rx_ns)
            if replies is None:
                replies = [frame]
            else:
                replies.append(frame)
        if replies is not None:
            try:
                self.loop.call_soon_threadsafe(self._on_replies, replies)
            except RuntimeError:
                pass  # the loop is closed: shutting down

    def _publish(self, frame, key: str, seq: int, rx_ns: int) -> None:
        """Every frame but the usual one: its key's congestion control decides."""
        pub = self._publishers.get(key)
        if pub is None:  # undeclared meanwhile (the shutdown)
            return
        att = attachment(seq, rx_ns)
        if key in self._blocking:
            # Beyond the bound (a subscriber that blocks "block" puts for
            # good must not make the bridge's memory grow), or after the
            # shutdown's drain (a reader that outlived its wait), drop.
            if self._puts.pending >= MAX_PENDING_PUTS or not self._puts.try_submit(
                    self._put, pub, self._encode(frame), att):
                self.publishes_dropped += 1
                return
        else:
            self._put(pub, self._encode(frame), att)
        self.frames_published += 1

    def _on_replies(self, replies: list) -> None:
        """On the loop: the reply frames of a chunk, to the router."""
        for frame in replies:
            self.router.on_frame(frame)
            if isinstance(frame, McuSerialNumber) and frame.serial_number != self.serial_number:
                self.serial_number = frame.serial_number
                self._status.dirty.set()

    def _put(self, pub, payload: bytes, attachment: bytes) -> None:
        try:
            pub.put(payload, attachment=attachment)
        except Exception as e:  # a closing session must not kill the reader
            log.debug("put failed: %s", e)

    async def drain(self, timeout: float) -> None:
        """End the "block" puts' thread: the queued ones are dropped (a slow
        subscriber's backlog must not stretch the shutdown), the one under
        way is waited for, off the loop and bounded (a put stuck on a
        blocking subscriber must not hold the shutdown, nor, its thread
        being a daemon's, the exit)."""
        dropped = self._puts.close(discard=True)
        if dropped:
            # (The reader, these counters' writer, has ended: the link closed first.)
            self.publishes_dropped += dropped
            self.frames_published -= dropped  # counted when queued
            log.info("shutting down: %d puts queued for a slow subscriber dropped", dropped)
        if not await asyncio.to_thread(self._puts.join, timeout):
            log.warning("a put is still stuck on a blocking subscriber; going on without it")

    def undeclare(self) -> None:
        self._data_put = None  # first: the reader stops publishing
        publishers, self._publishers = self._publishers, {}
        for pub in publishers.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
