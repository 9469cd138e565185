"""The Zenoh shell of the ROS 2 side: rmw_zenoh publishers, subscriptions and
graph tokens on the bridge's own session.

Frames come in from the bridge on its serial reader thread (`on_data`),
which alone converts and puts them; subscribed samples come in on Zenoh
threads and are only handed to the loop. Every
command goes through the bridge's CommandRouter, like a Zenoh query: the
same validation (the protocol's `parse_command`), read-only mode and motion
watchdog apply.

A topic nobody subscribes to costs next to nothing: each publisher has a
Zenoh matching listener, and while it says no subscriber matches, the frame
is neither converted nor put (its graph token stays, so `ros2 topic list`
still shows it). The listener runs on a Zenoh thread and only sets a flag;
the reader thread reads it per frame, so the first subscriber gets the
next frame.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

import zenoh

from ..common.requests import RequestError
from ..common.status import Ros2Status
from ..protocol import CommandError, McuData
from . import messages as m
from .attachment import GID_SIZE, AttachmentError, check_gid, decode_attachment, pack_attachment
from .encoders import NS_PER_S, McuDataEncoders
from .graph import Entity, entity_plan, identity
from .names import PUBLISHER, SUBSCRIPTION, entity_gid

log = logging.getLogger(__name__)


class _Publisher:
    """One rmw_zenoh publisher: its Zenoh entities, whether anyone reads it,
    and its counters. `seq` counts the frames meant for the topic, put or
    not (as the native keys count them); `count` the samples put."""

    __slots__ = ("count", "encode", "gid", "listener", "matching", "pub", "put", "seq", "token", "topic")

    def __init__(self, entity: Entity, encode) -> None:
        self.topic = entity.topic
        self.gid = check_gid(entity_gid(entity.token))
        self.seq = 0
        self.count = 0
        self.encode = encode
        self.matching = False
        self.pub = None
        self.put = None  # pub.put, bound once: the per-frame path calls it
        self.token = None
        self.listener = None

    def on_matching(self, status) -> None:
        # On a Zenoh thread: one attribute store, read by the reader thread per frame.
        self.matching = status.matching


class Ros2Adapter:
    def __init__(self, session: zenoh.Session, opts, router, *, loop: asyncio.AbstractEventLoop) -> None:
        self._session = session
        self._router = router
        self._loop = loop
        self._opts = opts
        self._zid = str(session.info.zid())
        self.identity = identity(opts, self._zid)
        self._encoders = McuDataEncoders(frame_odom=opts.frame_odom, frame_base=opts.frame_base)
        self._tokens: list = []
        self._subscribers: list = []
        self._publishers: dict[str, _Publisher] = {}
        self.received: dict[str, int] = {}
        self.invalid = 0
        self.refused_read_only = 0
        self.commands_failed = 0
        self.publish_errors = 0
        self._warned: set[str] = set()
        # Per subscribed topic ("cmd_vel", "estop"), one command in flight
        # (its drainer) and the newest waiting, with when it came.
        self._pending: dict[str, tuple] = {}  # topic -> (cmd, monotonic)
        self._drainers: dict[str, asyncio.Task] = {}
        self._tasks: set[asyncio.Task] = set()
        self._closed = False

        handlers = {m.ESTOP.type_name: self._on_estop}
        handlers[m.CMD_VEL.type_name] = handlers[m.CMD_VEL_STAMPED.type_name] = self._on_cmd_vel
        for e in entity_plan(opts, self._zid, imu=False):
            if e.kind == PUBLISHER:
                self._declare_publisher(e)
            elif e.kind == SUBSCRIPTION:
                self._subscribe(e, handlers[e.type_name])
            else:
                self._tokens.append(session.liveliness().declare_token(e.token))
        # Odometry, joint states, system and (with publish_tf) /tf: every frame.
        self._per_frame = list(self._publishers.values())
        # The IMU and magnetometer exist on 2026-02 firmware only: declared
        # (and shown in the graph) when the first frame with an IMU block comes.
        self._imu_pair: list[_Publisher] = []

    # --- declarations -----------------------------------------------------

    def _declare_publisher(self, e: Entity) -> _Publisher:
        p = _Publisher(e, self._encoders.by_type[e.type_name])
        # As rmw_zenoh declares a reliable keep-last publisher: drop under congestion.
        p.pub = self._session.declare_publisher(
            e.key, congestion_control=zenoh.CongestionControl.DROP, reliability=zenoh.Reliability.RELIABLE
        )
        p.put = p.pub.put
        p.token = self._session.liveliness().declare_token(e.token)
        # The status now, then the listener: it reports each change after it
        # (and the status once more if a subscriber matches already). The
        # other order could leave a stale "no one" after a newer "someone".
        p.matching = p.pub.matching_status.matching
        p.listener = p.pub.declare_matching_listener(p.on_matching)
        # A new dict, not a change in place: the loop may be reading it (the
        # status) while the reader thread declares the IMU's publishers.
        self._publishers = {**self._publishers, e.topic: p}
        return p

    def _declare_imu(self) -> None:
        late = entity_plan(self._opts, self._zid, imu=True)[-2:]
        self._imu_pair = [self._declare_publisher(e) for e in late]
        if self._closed:  # close() ran meanwhile on the loop and missed these
            for p in self._imu_pair:
                for ent in (p.listener, p.token, p.pub):
                    with contextlib.suppress(Exception):
                        ent.undeclare()

    @property
    def published(self) -> dict[str, int]:
        """Samples put per topic, in declaration order."""
        return {topic: p.count for topic, p in self._publishers.items()}

    def _subscribe(self, e: Entity, handler) -> None:
        loop = self._loop

        def callback(sample: zenoh.Sample) -> None:
            # On a Zenoh thread: hand over and return.
            try:
                loop.call_soon_threadsafe(handler, sample)
            except RuntimeError:
                pass  # the loop is closed: shutting down

        self._subscribers.append(self._session.declare_subscriber(e.key, callback))
        self._tokens.append(self._session.liveliness().declare_token(e.token))
        self.received[e.topic] = 0

    # --- publishing (on the bridge's serial reader thread) ----------------

    def on_data(self, d: McuData, rx_ns: int) -> None:
        if self._closed:
            return
        try:
            self._publish(d, rx_ns)
        except Exception as e:  # never let the ROS side break the native path
            self.publish_errors += 1
            self._warn_once(f"publish:{type(e).__name__}", f"ROS 2 publishing failed: {type(e).__name__}: {e}")

    def _publish(self, d: McuData, rx_ns: int) -> None:
        # The joint positions integrate every frame, whether read or not.
        self._encoders.joint_states.integrate(d)
        self._put_matching(self._per_frame, d, rx_ns)
        if d.imu is not None:
            if not self._imu_pair:
                self._declare_imu()
            self._put_matching(self._imu_pair, d, rx_ns)

    def _put_matching(self, publishers: list[_Publisher], d: McuData, rx_ns: int) -> None:
        """The frame on each of these topics that a subscriber reads.

        At 100 Hz each frame finds this code cold (an encode or a put
        costs several times what it does in a tight loop), so every Python
        step per topic counts: one flat loop, the put bound once, the
        attachment packed with no check (the GIDs are checked when made)."""
        now = 0
        for p in publishers:
            p.seq += 1
            if not p.matching:
                continue
            if not now:
                now = time.time_ns()
                sec, nsec = divmod(rx_ns, NS_PER_S)
            payload = p.encode(d, sec, nsec)
            try:
                p.put(payload, attachment=pack_attachment(p.seq, now, GID_SIZE, p.gid))
            except Exception as e:  # a closing session must not kill the reader
                log.debug("ros2 put on %s failed: %s", p.topic, e)
                continue
            p.count += 1

    # --- subscriptions (on the loop) ------------------------------------

    def _take(self, sample: zenoh.Sample) -> bytes | None:
        """The payload of a sample an rmw_zenoh subscription would accept."""
        topic = self._topic_of(sample)
        att = sample.attachment
        try:
            if att is None:
                raise AttachmentError("no attachment")
            decode_attachment(att.to_bytes())
        except AttachmentError as e:
            self._refuse(f"attachment:{topic}", f"{topic}: sample without a valid rmw_zenoh attachment ({e}); dropped, as rmw_zenoh does")
            return None
        self.received[topic] = self.received.get(topic, 0) + 1
        return sample.payload.to_bytes()

    def _topic_of(self, sample: zenoh.Sample) -> str:
        # <domain>/<topic...>/<type>/<hash> -> /<topic...>
        return "/" + "/".join(str(sample.key_expr).split("/")[1:-2])

    def _refuse(self, kind: str, why: str) -> None:
        self.invalid += 1
        self._warn_once(kind, why)

    def _warn_once(self, kind: str, text: str) -> None:
        if kind not in self._warned:
            self._warned.add(kind)
            log.warning("%s (logged once)", text)

    def _on_cmd_vel(self, sample: zenoh.Sample) -> None:
        if self._closed:
            return
        payload = self._take(sample)
        if payload is None:
            return
        try:
            cmd = m.twist_command(payload, stamped=self._opts.cmd_vel_stamped)
        except (m.MessageError, CommandError) as e:
            self._refuse("cmd_vel", f"cmd_vel: {e}")
            return
        # Newest wins: a velocity queued behind a slow write is stale.
        self._queue("cmd_vel", cmd)

    def _queue(self, topic: str, cmd) -> None:
        """One command of a topic in flight, the newest waiting behind it:
        a flood of samples must not become a task and a queued write each
        (queries are bounded by `busy`), and what was asked last is what
        the MCU ends up with."""
        self._pending[topic] = (cmd, time.monotonic())
        if topic not in self._drainers:
            self._drainers[topic] = self._spawn(self._drain(topic), f"ros2-{topic}")

    async def _drain(self, topic: str) -> None:
        try:
            while not self._closed and (item := self._pending.pop(topic, None)) is not None:
                cmd, came = item
                if topic == "cmd_vel" and self._stale(cmd, came):
                    continue
                # (Stale motion_timeout after it came, in the link's queue too.)
                await self._execute(cmd, since=came)
        finally:
            del self._drainers[topic]

    def _stale(self, cmd, came: float) -> bool:
        """A moving Twist that waited longer than motion_timeout behind a
        slow write is dropped, as a query's command is (the router's clock
        starts when it gets a command): sent now, it would move the robot
        after its source may have gone quiet, and re-arm the watchdog."""
        timeout = self._router.motion_timeout
        if not (timeout > 0 and (cmd.x or cmd.y or cmd.rotation) and time.monotonic() - came > timeout):
            return False
        self._router.motion_refused += 1  # the status's count of moving commands dropped unwritten
        self._warn_once("stale:cmd_vel", f"ROS 2 cmd_vel dropped: it waited longer than motion_timeout ({timeout:g} s)")
        return True

    def _on_estop(self, sample: zenoh.Sample) -> None:
        if self._closed:
            return
        payload = self._take(sample)
        if payload is None:
            return
        try:
            cmd = m.estop_command(payload)
        except (m.MessageError, CommandError) as e:
            self._refuse("estop", f"software_emergency_stop: {e}")
            return
        self._queue("estop", cmd)

    async def _execute(self, cmd, since: float | None = None) -> None:
        try:
            await self._router.execute(cmd, since=since)
        except RequestError as e:
            if e.code == "read_only":
                self.refused_read_only += 1
                self._warn_once(f"read_only:{cmd.name}", f"ROS 2 {cmd.name} refused: {e.message}")
            else:
                self.commands_failed += 1
                self._warn_once(f"{e.code}:{cmd.name}", f"ROS 2 {cmd.name} failed: {e.code}: {e.message}")
        except asyncio.CancelledError:
            raise
        except Exception:
            self.commands_failed += 1
            log.exception("ROS 2 %s failed", cmd.name)

    def _spawn(self, coro, name: str) -> asyncio.Task:
        task = self._loop.create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return task

    # --- status and shutdown --------------------------------------------

    def status(self) -> Ros2Status:
        ns = self.identity.namespace
        return Ros2Status(
            domain_id=self.identity.domain_id,
            node=(ns.rstrip("/") + "/" + self.identity.name),
            published=self.published,
            received=dict(self.received),
            invalid=self.invalid,
            refused_read_only=self.refused_read_only,
            commands_failed=self.commands_failed,
            publish_errors=self.publish_errors,
        )

    async def close(self) -> None:
        """Stop taking commands first, then leave the graph."""
        self._closed = True
        for sub in self._subscribers:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self._subscribers.clear()
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.wait(self._tasks, timeout=1.0)
        for p in self._publishers.values():
            for ent in (p.listener, p.token, p.pub):
                with contextlib.suppress(Exception):
                    ent.undeclare()
        for token in self._tokens:
            with contextlib.suppress(Exception):
                token.undeclare()
        self._tokens.clear()
