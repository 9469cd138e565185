"""End to end: the simulator on a real pty, the bridge with ROS 2 on, a
Zenoh router in its own process (as rmw_zenohd is), and plain Zenoh
sessions behind the router standing in for ROS 2 nodes: they use nothing but
rmw_zenoh's keys, CDR and attachments."""

from __future__ import annotations

import asyncio
import contextlib
import json
import random
import signal
import sys
import time

import pytest
from harness import RunningBridge, endpoint, free_port, open_session, query
from procs import HERE, Daemon, Router, reap, spawn

from mcu_bridge.common.zenoh_async import Subscription
from mcu_bridge.protocol import InverseKinematics, SoftwareEmergencyStop
from mcu_bridge.ros2 import messages as m
from mcu_bridge.ros2.attachment import decode_attachment, encode_attachment
from mcu_bridge.ros2.graph import TF_QOS
from mcu_bridge.ros2.names import (
    AGENT_QOS,
    PUBLISHER,
    SUBSCRIPTION,
    NodeIdentity,
    data_keyexpr,
)
from mcu_bridge.sim import VirtualMcu

pytestmark = pytest.mark.timeout(90)

TS = m.typestore()
GID = bytes(range(16))


async def until(pred, timeout: float = 15.0, step: float = 0.01):
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(step)


def key(domain: int, topic: m.Topic, namespace: str = "") -> str:
    fq = topic.name if topic.name.startswith("/") else f"{namespace}/{topic.name}"
    return data_keyexpr(domain, fq, topic.type_name, m.type_hash(topic.type_name))


async def status_of(session, prefix: str) -> dict:
    """The bridge status, retried: on a loaded machine a query can end in
    Zenoh's own timeout error reply instead of the bridge's answer."""
    for _ in range(20):
        with contextlib.suppress(AssertionError, ValueError):
            ok, st = await query(session, f"{prefix}/status")
            if ok:
                return st
        await asyncio.sleep(0.1)
    raise AssertionError(f"no status from {prefix}")


def twist_cdr(x: float, y: float, rot: float) -> bytes:
    V = TS.types["geometry_msgs/msg/Vector3"]
    t = TS.types["geometry_msgs/msg/Twist"](linear=V(x=x, y=y, z=0.0), angular=V(x=0.0, y=0.0, z=rot))
    return bytes(TS.serialize_cdr(t, m.CMD_VEL.type_name))


def bool_cdr(value: bool) -> bytes:
    return bytes(TS.serialize_cdr(TS.types["std_msgs/msg/Bool"](data=value), m.ESTOP.type_name))


class RosSide:
    """A session behind the router, publishing like an rmw_zenoh node."""

    def __init__(self, session, domain: int) -> None:
        self.session, self.domain = session, domain
        self._seq: dict[str, int] = {}

    def put(self, topic: m.Topic, payload: bytes, *, attachment: bool = True) -> None:
        k = key(self.domain, topic)
        seq = self._seq[k] = self._seq.get(k, 0) + 1
        att = encode_attachment(seq, time.time_ns(), GID) if attachment else None
        self.session.put(k, payload, attachment=att)


@pytest.fixture
async def router():
    async with Router() as r:
        yield r


@pytest.fixture
def domain():
    return random.Random().randrange(1, 200)


def ros_bridge(mcu, router, domain, **options):
    return RunningBridge(
        mcu.path,
        zenoh__connect=[endpoint(router.zport)],
        ros2__enabled=True,
        ros2__domain_id=domain,
        **options,
    )


async def test_every_topic_carries_the_frames_as_cdr(router, domain):
    topics = {t.name: t for t in (m.ODOM, m.SYSTEM, m.JOINT_STATES, m.IMU, m.MAG, m.TF)}
    async with VirtualMcu(revision="2026-02", seed=3) as mcu, ros_bridge(mcu, router, domain, ros2__publish_tf=True) as rb:
        await rb.wait_connected()
        ros = await open_session(router.zport)
        # The native <p>/data samples by sequence number: the bridge counts
        # McuData frames for <p>/data and for each ROS topic alike (frames
        # read in one chunk share a receive time, so that is no key).
        frames: dict[int, tuple[int, dict]] = {}

        async def collect_native(sub):
            async for sample in sub:
                meta = json.loads(sample.attachment.to_bytes())
                frames[meta["seq"]] = (meta["rx_ns"], json.loads(sample.payload.to_bytes()))

        native = rb.subscribe("data")
        collector = asyncio.create_task(collect_native(native))
        subs = {name: Subscription(ros, key(domain, t)) for name, t in topics.items()}
        try:
            got = {name: [await s.next(15) for _ in range(30)] for name, s in subs.items()}
            decoded = {
                name: [TS.deserialize_cdr(x.payload.to_bytes(), topics[name].type_name) for x in samples]
                for name, samples in got.items()
            }
            # Each topic's last sample is a frame the native key carried too.
            last = [decode_attachment(x[-1].attachment.to_bytes()).sequence_number for x in got.values()]
            await until(lambda: all(seq in frames for seq in last))
        finally:
            collector.cancel()
            native.close()
            for sub in subs.values():
                sub.close()
            await asyncio.to_thread(ros.close)

    for name, samples in got.items():
        seqs = []
        checked = 0
        for sample, msg in zip(samples, decoded[name]):
            att = decode_attachment(sample.attachment.to_bytes())
            seqs.append(att.sequence_number)
            assert att.gid != bytes(16) and att.source_timestamp > 0
            assert sample.payload.to_bytes()[:4] == b"\x00\x01\x00\x00"
            if att.sequence_number in frames:  # else sent before the native subscriber was up
                rx_ns, body = frames[att.sequence_number]
                assert _stamp_of(msg) == rx_ns  # stamped with the host receive time
                _check(name, msg, body)
                checked += 1
        assert checked >= 1, name
        # One sample per frame, none lost: consecutive sequence numbers.
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), name
    # Every frame went to every topic: the same sequence numbers on each.
    seqs = {name: {decode_attachment(x.attachment.to_bytes()).sequence_number for x in xs} for name, xs in got.items()}
    assert len(set.intersection(*seqs.values())) >= 20


def _stamp_of(msg) -> int:
    h = msg.transforms[0].header if hasattr(msg, "transforms") else (msg.battery1.header if hasattr(msg, "battery1") else msg.header)
    return h.stamp.sec * 10**9 + h.stamp.nanosec


def _check(name: str, msg, d: dict) -> None:
    if name == "agent/odom":
        assert msg.header.frame_id == "odom" and msg.child_frame_id == "base_link"
        assert msg.pose.pose.position.x == d["transform"]["x"] and msg.pose.pose.position.y == d["transform"]["y"]
        assert msg.twist.twist.linear.x == d["forward_kinematic"]["x"]
        assert msg.twist.twist.angular.z == d["forward_kinematic"]["rotation"]
    elif name == "agent/system":
        # float32 in the firmware and in BatteryState: exact.
        assert msg.battery1.voltage == d["battery1"]["voltage"] and msg.battery2.current == d["battery2"]["current"]
        assert msg.software_emergency_stop_enabled is d["software_emergency_stop_enabled"]
        assert msg.bettery_low_emergency_stop_enabled is d["battery_low_emergency_stop_enabled"]
    elif name == "joint_states":
        assert list(msg.velocity) == d["motors_actual_velocity"]
    elif name == "agent/imu":
        imu = d["imu"]
        assert msg.linear_acceleration.z == imu["accelerometer"]["z"]
        assert msg.angular_velocity.x == imu["gyroscope"]["x"]
        assert msg.angular_velocity_covariance[4] == imu["gyroscope_covariance"]["y"]
    elif name == "agent/mag":
        assert msg.magnetic_field.x == pytest.approx(d["imu"]["magnetometer"]["x"] * 1e-6, rel=1e-15)
    elif name == "/tf":
        t = msg.transforms[0]
        assert (t.header.frame_id, t.child_frame_id) == ("odom", "base_link")
        assert t.transform.translation.x == d["transform"]["x"]


async def test_liveliness_shows_every_entity(router, domain):
    async with VirtualMcu(revision="2026-02", seed=4) as mcu, ros_bridge(
        mcu, router, domain, ros2__publish_tf=True, ros2__namespace="robot7"
    ) as rb:
        await rb.wait_connected()
        zid = str(rb.bridge._session.info.zid())
        ros = await open_session(router.zport)
        try:
            # The IMU's publishers appear with the first 2026-02 frame.
            await until(lambda: rb.bridge.ros2.published.get("/robot7/agent/imu", 0) > 0)
            replies = await asyncio.to_thread(lambda: list(ros.liveliness().get(f"@ros2_lv/{domain}/**", timeout=10)))
            tokens = {str(r.ok.key_expr) for r in replies if r.ok is not None}
        finally:
            await asyncio.to_thread(ros.close)
    node = NodeIdentity(domain_id=domain, zid=zid, namespace="/robot7")
    hash_of = m.type_hash
    expected = {node.node_token()}
    entity = 0
    for topic, kind, qos in (
        (m.ODOM, PUBLISHER, AGENT_QOS),
        (m.JOINT_STATES, PUBLISHER, AGENT_QOS),
        (m.SYSTEM, PUBLISHER, AGENT_QOS),
        (m.TF, PUBLISHER, TF_QOS),
        (m.CMD_VEL, SUBSCRIPTION, AGENT_QOS),
        (m.ESTOP, SUBSCRIPTION, AGENT_QOS),
        (m.IMU, PUBLISHER, AGENT_QOS),
        (m.MAG, PUBLISHER, AGENT_QOS),
    ):
        entity += 1
        fq = topic.name if topic.name.startswith("/") else "/robot7/" + topic.name
        expected.add(node.entity_token(entity, kind, fq, topic.type_name, hash_of(topic.type_name), qos))
    assert tokens == expected
    # Spelled out once, as `ros2 topic list` would derive it.
    assert f"@ros2_lv/{domain}/{zid}/0/0/NN/%/%robot7/lgdxrobot2_agent_node" in tokens
    assert (
        f"@ros2_lv/{domain}/{zid}/0/5/MS/%/%robot7/lgdxrobot2_agent_node/%robot7%cmd_vel/"
        f"geometry_msgs::msg::dds_::Twist_/{hash_of('geometry_msgs/msg/Twist')}/::,5:,:,:,,"
    ) in tokens


async def test_cmd_vel_drives_and_the_watchdog_stops_when_twists_stop(router, domain):
    # A timeout well above the Twists' period: a loaded machine must not make
    # the watchdog fire between two of them.
    async with VirtualMcu(seed=5) as mcu, ros_bridge(mcu, router, domain, motion_timeout=1.0) as rb:
        await rb.wait_connected()
        ros_session = await open_session(router.zport)
        ros = RosSide(ros_session, domain)
        try:
            # Without an attachment rmw_zenoh drops a sample; so does the bridge.
            before = len(mcu.commands)
            ros.put(m.CMD_VEL, twist_cdr(0.2, 0.0, 0.0), attachment=False)
            await until(lambda: rb.bridge.ros2.invalid == 1)
            for _ in range(10):  # 20 Hz, like Nav2's controller
                t_last = time.monotonic()
                ros.put(m.CMD_VEL, twist_cdr(0.2, 0.1, 0.3))
                await asyncio.sleep(0.05)
            got = [c for t, c in mcu.commands[before:] if isinstance(c, InverseKinematics)]
            assert got and all((c.x, c.y, c.rotation) == pytest.approx((0.2, 0.1, 0.3)) for c in got)
            assert any(v != 0 for v in mcu.model.motors_target_velocity)
            assert rb.bridge.router.watchdog_stops == 0
            # The Twists stop: the watchdog stops the robot.
            stop = await mcu.wait_for_command(
                lambda c: isinstance(c, InverseKinematics) and (c.x, c.y, c.rotation) == (0, 0, 0), timeout=10
            )
            # Not before motion_timeout after the last Twist (a lower bound: it cannot come early).
            assert stop is not None and time.monotonic() - t_last >= 0.9
            await until(lambda: rb.bridge.router.watchdog_stops == 1)
            await until(lambda: all(v == 0 for v in mcu.model.motors_target_velocity))
            status = await status_of(rb.session, rb.prefix)
            assert status["ros2"]["received"]["/cmd_vel"] >= 10 and status["ros2"]["invalid"] == 1
            assert status["commands_ok"]["inverse_kinematics"] >= 1
            # NaN is refused by the protocol's validation, as for a query.
            ros.put(m.CMD_VEL, twist_cdr(float("nan"), 0.0, 0.0))
            await until(lambda: rb.bridge.ros2.invalid == 2)
        finally:
            await asyncio.to_thread(ros_session.close)


async def test_read_only_refuses_cmd_vel_and_release_but_takes_an_estop_engage(router, domain):
    async with VirtualMcu(seed=6) as mcu, ros_bridge(mcu, router, domain, read_only=True) as rb:
        await rb.wait_connected()
        ros_session = await open_session(router.zport)
        ros = RosSide(ros_session, domain)
        try:
            before = len(mcu.commands)
            ros.put(m.CMD_VEL, twist_cdr(0.2, 0.0, 0.0))
            await until(lambda: rb.bridge.ros2.refused_read_only == 1)
            ros.put(m.ESTOP, bool_cdr(True))
            stop = await mcu.wait_for_command(lambda c: isinstance(c, SoftwareEmergencyStop), timeout=10)
            assert stop is not None and stop.enabled is True
            await until(lambda: mcu.model.software_estop)
            ros.put(m.ESTOP, bool_cdr(False))
            await until(lambda: rb.bridge.ros2.refused_read_only == 2)
            assert [c for _, c in mcu.commands[before:] if c.name not in ("get_serial_number",)] == [stop]
            assert mcu.model.software_estop
            status = await status_of(rb.session, rb.prefix)
            assert status["ros2"]["refused_read_only"] == 2
            assert status["commands_failed"]["inverse_kinematics"] == 1
        finally:
            await asyncio.to_thread(ros_session.close)


async def test_estop_topic_engages_and_releases(router, domain):
    async with VirtualMcu(seed=7) as mcu, ros_bridge(mcu, router, domain) as rb:
        await rb.wait_connected()
        ros_session = await open_session(router.zport)
        ros = RosSide(ros_session, domain)
        odom = Subscription(ros_session, key(domain, m.SYSTEM))
        try:
            ros.put(m.ESTOP, bool_cdr(True))
            await until(lambda: mcu.model.software_estop)
            while True:  # and agent/system reports it
                s = TS.deserialize_cdr((await odom.next(15)).payload.to_bytes(), m.SYSTEM.type_name)
                if s.software_emergency_stop_enabled:
                    break
            ros.put(m.ESTOP, bool_cdr(False))
            await until(lambda: not mcu.model.software_estop)
        finally:
            odom.close()
            await asyncio.to_thread(ros_session.close)


async def test_killed_ros_controller_is_stopped_by_the_watchdog(router, domain):
    """Real processes: the daemon (`run --simulate --ros2`), a controller
    publishing Twists at 20 Hz, killed with SIGKILL; the robot stops."""
    zport = free_port()
    async with Daemon(
        "--simulate", "--ros2", "--ros2-domain-id", str(domain), "--motion-timeout", "1.5",
        "--connect", endpoint(router.zport), "--listen", endpoint(zport), zport=zport,
    ) as daemon:
        await daemon.connect(timeout=60)  # a loaded machine starts a process slowly

        async def status() -> dict:
            return await status_of(daemon.session, daemon.prefix)

        deadline = time.monotonic() + 30
        while (await status())["state"] != "connected":
            assert time.monotonic() < deadline
            await asyncio.sleep(0.05)
        ros = await open_session(router.zport)
        odom = Subscription(ros, key(domain, m.ODOM))
        ctl = await spawn(sys.executable, str(HERE / "ros2_controller.py"), endpoint(router.zport), str(domain), "0.3", "0", "0", "20")
        try:
            assert (await asyncio.wait_for(ctl.stdout.readline(), 15)).strip() == b"publishing"

            async def odom_vx() -> float:
                return TS.deserialize_cdr((await odom.next(15)).payload.to_bytes(), m.ODOM.type_name).twist.twist.linear.x

            deadline = time.monotonic() + 15
            while await odom_vx() < 0.1:  # the robot drives
                assert time.monotonic() < deadline
            st = await status()
            assert st["watchdog_stops"] == 0 and st["watchdog_armed"]
            ctl.send_signal(signal.SIGKILL)
            await reap(ctl)
            deadline = time.monotonic() + 15
            while True:  # ... and stops once the watchdog fires
                if (await status())["watchdog_stops"] == 1:
                    break
                assert time.monotonic() < deadline
                await asyncio.sleep(0.05)
            deadline = time.monotonic() + 15
            while abs(await odom_vx()) > 1e-6:
                assert time.monotonic() < deadline
        finally:
            if ctl.returncode is None:
                ctl.send_signal(signal.SIGKILL)
                await reap(ctl)
            odom.close()
            await asyncio.to_thread(ros.close)


async def test_cmd_vel_stamped_takes_twist_stamped_only(router, domain):
    async with VirtualMcu(seed=8) as mcu, ros_bridge(mcu, router, domain, ros2__cmd_vel_stamped=True) as rb:
        await rb.wait_connected()
        ros_session = await open_session(router.zport)
        ros = RosSide(ros_session, domain)
        try:
            t = TS.types
            V = t["geometry_msgs/msg/Vector3"]
            msg = t["geometry_msgs/msg/TwistStamped"](
                header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="base_link"),
                twist=t["geometry_msgs/msg/Twist"](linear=V(x=-0.1, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.5)),
            )
            ros.put(m.CMD_VEL_STAMPED, bytes(TS.serialize_cdr(msg, m.CMD_VEL_STAMPED.type_name)))
            got = await mcu.wait_for_command(lambda c: isinstance(c, InverseKinematics), timeout=10)
            assert got is not None and (got.x, got.y, got.rotation) == pytest.approx((-0.1, 0.0, 0.5))
            # A plain Twist's key is another key: nobody listens there.
            ros.put(m.CMD_VEL, twist_cdr(0.3, 0.0, 0.0))
            ros.put(m.ESTOP, bool_cdr(True))  # sent after it, on the same session
            await until(lambda: mcu.model.software_estop)
            assert not [c for _, c in mcu.commands if isinstance(c, InverseKinematics) and c.x == pytest.approx(0.3)]
            assert rb.bridge.ros2.received["/cmd_vel"] == 1
        finally:
            await asyncio.to_thread(ros_session.close)
