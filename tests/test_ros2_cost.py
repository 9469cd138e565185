"""A ROS topic nobody reads costs nothing: the bridge (on the simulator, on
a real pty) keeps every topic in the ROS graph but converts and puts a
frame only on the topics a subscriber matches, from the next frame after
one appears until it goes away.

The ROS side is a plain Zenoh session on loopback with multicast scouting
off, either a client of the bridge itself or behind a Zenoh router in its
own process (as ROS nodes sit behind rmw_zenohd). It uses nothing but
rmw_zenoh's data keys and liveliness tokens, built here from the wire
format, not from the bridge's own planning code.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import random
import time
from typing import Self

import pytest
from harness import RunningBridge, endpoint, open_session, query
from procs import Router

from mcu_bridge.ros2 import messages as m
from mcu_bridge.ros2.attachment import decode_attachment
from mcu_bridge.sim import VirtualMcu

pytestmark = pytest.mark.timeout(90)

TS = m.typestore()
#: What the bridge publishes with 2026-02 frames and publish_tf, by fully qualified topic.
TOPICS = {
    "/agent/odom": m.ODOM,
    "/joint_states": m.JOINT_STATES,
    "/agent/system": m.SYSTEM,
    "/tf": m.TF,
    "/agent/imu": m.IMU,
    "/agent/mag": m.MAG,
}
#: How soon a new subscriber must get frames, and a gone one stop costing:
#: generous for a loaded machine (the frames come at 100 Hz).
BOUND_S = 2.0


def data_key(domain: int, topic: str) -> str:
    """rmw_zenoh's data key of a topic, spelled out: domain / topic / DDS type / hash."""
    t = TOPICS[topic]
    pkg, kind, name = t.type_name.split("/")
    return f"{domain}/{topic.strip('/')}/{pkg}::{kind}::dds_::{name}_/{m.type_hash(t.type_name)}"


async def status(session, prefix: str) -> dict:
    """The bridge status, retried: on a loaded machine a query can end in
    Zenoh's own timeout error reply instead of the bridge's answer."""
    for _ in range(20):
        with contextlib.suppress(AssertionError, ValueError):
            ok, st = await query(session, f"{prefix}/status")
            if ok:
                return st
        await asyncio.sleep(0.1)
    raise AssertionError(f"no status from {prefix}")


async def wait_for(pred, timeout: float, what: str, step: float = 0.05):
    deadline = time.monotonic() + timeout
    while True:
        got = await pred()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s")
        await asyncio.sleep(step)


class Reader:
    """A subscription on one ROS topic's data key: every sample's attachment
    sequence number and payload, recorded on Zenoh's thread."""

    def __init__(self, session, key: str) -> None:
        self.samples: list[tuple[int, bytes]] = []
        self.declared_at = time.monotonic()
        self.first_at: float | None = None
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample) -> None:
        if self.first_at is None:
            self.first_at = time.monotonic()
        seq = decode_attachment(sample.attachment.to_bytes()).sequence_number
        self.samples.append((seq, sample.payload.to_bytes()))

    def close(self) -> None:
        self._sub.undeclare()


class Setup:
    """The bridge on a 2026-02 simulator with publish_tf, and the ROS side's session."""

    def __init__(self, topology: str) -> None:
        self.topology = topology
        self.domain = random.Random().randrange(1, 200)
        self._stack = contextlib.AsyncExitStack()

    async def __aenter__(self) -> Self:
        s = self._stack
        options = {"ros2__enabled": True, "ros2__domain_id": self.domain, "ros2__publish_tf": True}
        if self.topology == "router":
            router = await s.enter_async_context(Router())
            self.ros = await open_session(router.zport)
            s.push_async_callback(asyncio.to_thread, self.ros.close)
            options["zenoh__connect"] = [endpoint(router.zport)]
        # boot_delay 0: the 2026-02 boot window (test_sim_rows) would only add
        # 6 s of silence before the first frame, to every test here.
        self.mcu = await s.enter_async_context(VirtualMcu(revision="2026-02", seed=11, boot_delay=0))
        self._options = options
        return self

    async def start_bridge(self) -> RunningBridge:
        self.rb = await self._stack.enter_async_context(RunningBridge(self.mcu.path, **self._options))
        if self.topology == "direct":
            self.ros = await open_session(self.rb.zport)
            self._stack.push_async_callback(asyncio.to_thread, self.ros.close)
        await self.rb.wait_connected()
        return self.rb

    async def status(self) -> dict:
        return await status(self.rb.session, self.rb.prefix)

    async def __aexit__(self, *exc) -> None:
        await self._stack.aclose()


async def declared(setup: Setup, frames: int = 50) -> dict:
    """The status once the IMU's publishers are declared (with the first
    2026-02 frame) and `frames` more McuData frames went through."""

    async def imu_declared():
        st = await setup.status()
        return st if "/agent/imu" in st["ros2"]["published"] else None

    first = await wait_for(imu_declared, 15, "the IMU publishers declared")
    start = first["frames"].get("D", 0)

    async def later():
        st = await setup.status()
        return st if st["frames"].get("D", 0) >= start + frames else None

    return await wait_for(later, 15, f"{frames} more frames")


async def publisher_tokens(session, domain: int) -> set[str]:
    """The topics of the publisher tokens (MP) in the domain's ROS graph."""
    replies = await asyncio.to_thread(lambda: list(session.liveliness().get(f"@ros2_lv/{domain}/**", timeout=10)))
    topics = set()
    for r in replies:
        if r.ok is None:
            continue
        # @ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<ns>/<node>/<topic>/<type>/<hash>/<qos>
        parts = str(r.ok.key_expr).split("/")
        if parts[5] == "MP":
            topics.add(parts[9].replace("%", "/"))
    return topics


@pytest.fixture(params=["direct", "router"])
def topology(request):
    return request.param


async def test_unread_topics_are_in_the_graph_and_never_put(topology):
    async with Setup(topology) as setup:
        await setup.start_bridge()
        st = await declared(setup)
        assert st["frames"].get("D", 0) >= 50
        # `ros2 topic list` would show every topic...
        assert await publisher_tokens(setup.ros, setup.domain) == set(TOPICS)
        # ...yet none was put: no subscriber ever matched.
        assert st["ros2"]["published"] == {topic: 0 for topic in TOPICS}
        assert st["ros2"]["publish_errors"] == 0


async def test_a_reader_gets_the_next_frames_and_stops_costing_when_gone(topology):
    async with Setup(topology) as setup:
        rb = await setup.start_bridge()
        native = rb.subscribe("data")  # <p>/data: the frame each ROS sample came with
        try:
            await declared(setup)
            # One reader, on odometry only: only odometry is put.
            odom = Reader(setup.ros, data_key(setup.domain, "/agent/odom"))

            async def odom_came():
                return odom.first_at is not None

            await wait_for(odom_came, BOUND_S, "the first odometry sample", step=0.01)
            assert odom.first_at - odom.declared_at <= BOUND_S
            st = await setup.status()
            assert st["ros2"]["published"]["/agent/odom"] >= 1
            assert {t: n for t, n in st["ros2"]["published"].items() if t != "/agent/odom"} == {
                t: 0 for t in TOPICS if t != "/agent/odom"
            }

            # Then every topic: each gets frames within the bound, and every counter moves.
            readers = {t: Reader(setup.ros, data_key(setup.domain, t)) for t in TOPICS if t != "/agent/odom"}
            readers["/agent/odom"] = odom

            async def all_came():
                return all(len(r.samples) >= 5 for r in readers.values())

            await wait_for(all_came, BOUND_S + 1.0, "samples on every topic", step=0.01)
            assert all(r.first_at - r.declared_at <= BOUND_S for r in readers.values())
            before = (await setup.status())["ros2"]["published"]
            await asyncio.sleep(0.3)
            moving = (await setup.status())["ros2"]["published"]
            assert all(moving[t] > before[t] > 0 for t in TOPICS), (before, moving)

            # Gone: within the bound, nothing more is put, while frames keep coming.
            for r in readers.values():
                r.close()

            async def stopped():
                a = await setup.status()
                await asyncio.sleep(0.3)
                b = await setup.status()
                frames_moved = b["frames"].get("D", 0) > a["frames"].get("D", 0)
                return (a, b) if frames_moved and a["ros2"]["published"] == b["ros2"]["published"] else None

            _, b = await wait_for(stopped, BOUND_S + 1.0, "publishing stopped")
            assert b["ros2"]["publish_errors"] == 0
            # The counters count what was put: no more than the readers could have got.
            for t, r in readers.items():
                assert len(r.samples) <= b["ros2"]["published"][t], t

            # Frames kept their place in the count while unread: each topic's
            # sequence numbers are consecutive, and name the native sample
            # whose receive time the message carries.
            frames: dict[int, int] = {}
            while max(frames, default=0) < odom.samples[-1][0]:
                meta = json.loads((await native.next(5)).attachment.to_bytes())
                frames[meta["seq"]] = meta["rx_ns"]
        finally:
            native.close()

    for t, r in readers.items():
        seqs = [seq for seq, _ in r.samples]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), t
        assert seqs[0] > 50, t  # the frames before the reader were counted, not put
    checked = 0
    for seq, payload in odom.samples:
        if seq in frames:
            o = TS.deserialize_cdr(payload, m.ODOM.type_name)
            assert o.header.stamp.sec * 10**9 + o.header.stamp.nanosec == frames[seq]
            checked += 1
    assert checked >= 5


async def test_a_reader_there_before_the_bridge_gets_its_first_frames():
    # A ROS node up before the bridge (re)starts: the publisher matches at once.
    async with Setup("router") as setup:
        odom = Reader(setup.ros, data_key(setup.domain, "/agent/odom"))
        try:
            await setup.start_bridge()

            async def came():
                return odom.first_at is not None

            # Frames come from the bridge's first read on (no boot window here).
            await wait_for(came, 15, "odometry from a new bridge", step=0.01)
            # From (nearly) the bridge's first frame: within the bound's worth at 100 Hz.
            assert odom.samples[0][0] <= 100 * BOUND_S
            st = await setup.status()
            assert st["ros2"]["published"]["/agent/odom"] >= 1
            assert st["ros2"]["published"]["/agent/system"] == 0
        finally:
            odom.close()
