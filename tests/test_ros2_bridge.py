"""End to end through an rmw_zenoh implementation that is not the project's:
the simulator on a real pty, the bridge with ROS 2 on, a Zenoh router in its
own process (as rmw_zenohd is), and zenoh-ros2-sdk (tests/ros2_peer.py) as
the ROS 2 node on the other side, all on loopback with multicast scouting off.

What is expected of the bridge is the upstream agent's (topic names, types,
QoS: lgdxrobot2_agent/src/sensors.cpp, commit in test_ros2_wire.py) and
rmw_zenoh's (liveliness tokens written out below from design.md), or what the
SDK computes; nothing comes from mcu_bridge.ros2."""

from __future__ import annotations

import asyncio
import json
import math
import random
import signal
import sys
import time

import pytest
import ros2_peer as rp
from harness import RunningBridge, endpoint, free_port, query, truth
from procs import HERE, Daemon, Router, reap, spawn

from mcu_bridge.protocol import InverseKinematics, SoftwareEmergencyStop
from mcu_bridge.sim import VirtualMcu

pytestmark = pytest.mark.timeout(90)

AGENT = "lgdxrobot2_agent_node"
ODOM = "nav_msgs/msg/Odometry"
SYSTEM = "lgdxrobot2_msgs/msg/System"
JOINTS = "sensor_msgs/msg/JointState"
IMU = "sensor_msgs/msg/Imu"
MAG = "sensor_msgs/msg/MagneticField"
TF = "tf2_msgs/msg/TFMessage"
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
BOOL = "std_msgs/msg/Bool"
#: The upstream agent's topics (relative to its namespace; tf2's /tf is
#: absolute), in the order it declares them, and their types.
PUBLISHED = [("agent/odom", ODOM), ("joint_states", JOINTS), ("agent/system", SYSTEM)]
SUBSCRIBED = [("cmd_vel", TWIST), ("agent/software_emergency_stop", BOOL)]
IMU_TOPICS = [("agent/imu", IMU), ("agent/mag", MAG)]


def fq(namespace: str, topic: str) -> str:
    if topic.startswith("/"):
        return topic
    return f"{namespace.rstrip('/')}/{topic}"


async def until(pred, timeout: float = 15.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while not (result := truth(pred())):
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not met in time")
        await asyncio.sleep(0.01)
    return result


async def status_of(session, prefix: str) -> dict:
    """The bridge status, retried: on a loaded machine a query can end in
    Zenoh's own timeout error reply instead of the bridge's answer."""
    for _ in range(20):
        try:
            ok, st = await query(session, f"{prefix}/status")
            if ok:
                return st
        except (AssertionError, ValueError):
            pass
        await asyncio.sleep(0.1)
    raise AssertionError(f"no status from {prefix}")


@pytest.fixture
async def router():
    async with Router() as r:
        yield r


@pytest.fixture
def domain():
    return random.Random().randrange(1, 200)


@pytest.fixture
async def peer(router, domain):
    p = await asyncio.to_thread(rp.Peer, endpoint(router.zport), domain)
    try:
        yield p
    finally:
        await asyncio.to_thread(p.close)


def ros_bridge(mcu, router, domain, **options):
    return RunningBridge(
        mcu.path,
        zenoh__connect=[endpoint(router.zport)],
        ros2__enabled=True,
        ros2__domain_id=domain,
        **options,
    )


def bridge_zid(rb: RunningBridge) -> str:
    return str(rb.bridge._session.info.zid())


# --- the bridge's publishers, as the SDK's subscriptions receive them ---------------------


async def test_sdk_subscriptions_receive_the_mcus_values_on_every_topic(router, domain, peer):
    topics = [*PUBLISHED, *IMU_TOPICS, ("/tf", TF)]
    # boot_delay 0: not about the 2026-02 boot window (test_sim_rows is), which
    # would only add its 6 s of silence before the first frame.
    async with VirtualMcu(revision="2026-02", seed=3, boot_delay=0) as mcu, ros_bridge(mcu, router, domain, ros2__publish_tf=True) as rb:
        await rb.wait_connected()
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
        try:
            subs = {}
            for topic, type_name in topics:
                subs[fq("/", topic)] = await asyncio.to_thread(peer.subscribe, fq("/", topic), type_name)
            # The subscriptions start on different frames (the MCU sends from
            # the start): 30 frames from the first one every topic has.
            def window():
                snaps = {name: s.snapshot() for name, s in subs.items()}
                if not all(snaps.values()):
                    return None
                start = max(rp.read_attachment(items[0][1]).sequence_id for items in snaps.values())
                got = {name: [i for i in items if rp.read_attachment(i[1]).sequence_id >= start][:30] for name, items in snaps.items()}
                return got if all(len(items) == 30 for items in got.values()) else None

            got = await until(window, what="30 samples on every topic from a common frame")
            last = [rp.read_attachment(items[-1][1]).sequence_id for items in got.values()]
            await until(lambda: all(seq in frames for seq in last), what="the native frames")
        finally:
            collector.cancel()
            native.close()
        # Each publisher's attachments carry the GID rmw_zenoh derives from its token.
        tokens = {t.topic: t.key for t in peer.graph(bridge_zid(rb)) if t.kind == "MP"}

    now = time.time_ns()
    for name, items in got.items():
        seqs, checked = [], 0
        for msg, raw, _ in items:
            att = rp.read_attachment(raw)
            seqs.append(att.sequence_id)
            assert att.gid == rp.gid_of(tokens[name]), name
            assert 0 < now - att.timestamp_ns < 120 * 10**9, (name, att)  # the source time: now-ish, in ns
            if att.sequence_id in frames:  # else sent before the native subscriber was up
                rx_ns, body = frames[att.sequence_id]
                assert _stamp_of(msg) == rx_ns, name  # stamped with the host receive time
                _check(name, msg, body)
                checked += 1
        assert checked >= 1, name
        # One sample per frame, none lost: consecutive sequence numbers.
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), name
    # Every frame went to every topic: the same sequence numbers on each.
    seqs = {name: {rp.read_attachment(raw).sequence_id for _, raw, _ in items} for name, items in got.items()}
    assert len(set.intersection(*seqs.values())) == 30


def _stamp_of(msg) -> int:
    h = msg.transforms[0].header if hasattr(msg, "transforms") else (msg.battery1.header if hasattr(msg, "battery1") else msg.header)
    return h.stamp.sec * 10**9 + h.stamp.nanosec


def _check(name: str, msg, d: dict) -> None:
    if name == "/agent/odom":
        assert msg.header.frame_id == "odom" and msg.child_frame_id == "base_link"
        assert msg.pose.pose.position.x == d["transform"]["x"] and msg.pose.pose.position.y == d["transform"]["y"]
        q = msg.pose.pose.orientation
        yaw = math.atan2(2 * q.w * q.z, 1 - 2 * q.z * q.z)
        assert yaw == pytest.approx(math.remainder(d["transform"]["rotation"], 2 * math.pi), abs=1e-9)
        assert msg.twist.twist.linear.x == d["forward_kinematic"]["x"]
        assert msg.twist.twist.linear.y == d["forward_kinematic"]["y"]
        assert msg.twist.twist.angular.z == d["forward_kinematic"]["rotation"]
    elif name == "/agent/system":
        # float32 in the firmware and in BatteryState: exact.
        assert msg.battery1.voltage == d["battery1"]["voltage"] and msg.battery1.current == d["battery1"]["current"]
        assert msg.battery2.voltage == d["battery2"]["voltage"] and msg.battery2.current == d["battery2"]["current"]
        assert msg.software_emergency_stop_enabled is d["software_emergency_stop_enabled"]
        assert msg.hardware_emergency_stop_enabled is d["hardware_emergency_stop_enabled"]
        assert msg.bettery_low_emergency_stop_enabled is d["battery_low_emergency_stop_enabled"]
    elif name == "/joint_states":
        assert list(msg.name) == [f"wheel{i}_link_joint" for i in range(1, 5)]
        assert list(msg.velocity) == d["motors_actual_velocity"]
    elif name == "/agent/imu":
        imu = d["imu"]
        assert msg.linear_acceleration.z == imu["accelerometer"]["z"]
        assert msg.angular_velocity.x == imu["gyroscope"]["x"]
        assert msg.angular_velocity_covariance[4] == imu["gyroscope_covariance"]["y"]
    elif name == "/agent/mag":
        assert msg.magnetic_field.x == pytest.approx(d["imu"]["magnetometer"]["x"] * 1e-6, rel=1e-15)
    elif name == "/tf":
        t = msg.transforms[0]
        assert (t.header.frame_id, t.child_frame_id) == ("odom", "base_link")
        assert t.transform.translation.x == d["transform"]["x"]


# --- the graph --------------------------------------------------------------------------


async def test_sdk_graph_lists_the_agent_node_and_its_topics(router, domain, peer):
    ns = "/robot7"
    # boot_delay 0, as above: the IMU's tokens still wait for the first frame.
    async with VirtualMcu(revision="2026-02", seed=4, boot_delay=0) as mcu, ros_bridge(
        mcu, router, domain, ros2__publish_tf=True, ros2__namespace="robot7"
    ) as rb:
        await rb.wait_connected()
        zid = bridge_zid(rb)
        # The IMU's publishers appear with the first 2026-02 frame.
        await until(lambda: len(peer.graph(zid)) == 9, what="the bridge's nine graph tokens")
        graph = {t.key for t in peer.graph(zid)}
        nodes = peer.nodes()
        expected_topics = {fq(ns, t): [ty] for t, ty in [*PUBLISHED, ("/tf", TF), *SUBSCRIBED, *IMU_TOPICS]}

        def complete():
            seen = peer.topics()
            return seen if all(seen.get(t) == ty for t, ty in expected_topics.items()) else None

        def info(topic: str):
            i = peer.topic_info(topic)
            return i if i is not None and i.publisher_count + i.subscriber_count == 1 else None

        topics = await until(complete, what="the SDK's topic list")
        infos = {topic: await until(lambda t=topic: info(t), what=topic) for topic in expected_topics}

    # `ros2 node list` and `ros2 topic list -t`, as the SDK sees them.
    assert nodes == {(ns, AGENT)}
    assert {t: ty for t, ty in topics.items() if t in expected_topics} == expected_topics
    assert set(topics) == set(expected_topics)  # nothing else in the domain
    # `ros2 topic info -v`: the agent's node, the published type hash, its QoS.
    published = {fq(ns, t) for t, _ in [*PUBLISHED, ("/tf", TF), *IMU_TOPICS]}
    for topic, i in infos.items():
        [e] = i.publishers if topic in published else i.subscribers
        assert (e.node_name, e.node_namespace, e.topic_type) == (AGENT, ns, expected_topics[topic][0])
        assert e.type_hash == rp.type_hash(e.topic_type)
        # SensorDataQoS().reliable(): keep last 5, reliable, volatile; tf2's
        # broadcaster: keep last 100.
        q = rp.QosProfile.decode(e.qos)
        assert (q.reliability.name, q.durability.name, q.history_kind.name) == ("RELIABLE", "VOLATILE", "KEEP_LAST")
        assert q.history_depth == (100 if topic == "/tf" else 5), topic
    # Every token, written out from design.md's format: entity ids count from
    # 1 in declaration order (the IMU's last: they come with the first frame).
    h = rp.type_hash
    head, node, q5 = f"@ros2_lv/{domain}/{zid}/0", f"%/%robot7/{AGENT}", "::,5:,:,:,,"
    assert graph == {
        f"{head}/0/NN/{node}",
        f"{head}/1/MP/{node}/%robot7%agent%odom/nav_msgs::msg::dds_::Odometry_/{h(ODOM)}/{q5}",
        f"{head}/2/MP/{node}/%robot7%joint_states/sensor_msgs::msg::dds_::JointState_/{h(JOINTS)}/{q5}",
        f"{head}/3/MP/{node}/%robot7%agent%system/lgdxrobot2_msgs::msg::dds_::System_/{h(SYSTEM)}/{q5}",
        f"{head}/4/MP/{node}/%tf/tf2_msgs::msg::dds_::TFMessage_/{h(TF)}/::,100:,:,:,,",
        f"{head}/5/MS/{node}/%robot7%cmd_vel/geometry_msgs::msg::dds_::Twist_/{h(TWIST)}/{q5}",
        f"{head}/6/MS/{node}/%robot7%agent%software_emergency_stop/std_msgs::msg::dds_::Bool_/{h(BOOL)}/{q5}",
        f"{head}/7/MP/{node}/%robot7%agent%imu/sensor_msgs::msg::dds_::Imu_/{h(IMU)}/{q5}",
        f"{head}/8/MP/{node}/%robot7%agent%mag/sensor_msgs::msg::dds_::MagneticField_/{h(MAG)}/{q5}",
    }


async def test_the_node_leaves_the_graph_when_the_bridge_stops(router, domain, peer):
    async with VirtualMcu(seed=9) as mcu, ros_bridge(mcu, router, domain) as rb:
        await rb.wait_connected()
        zid = bridge_zid(rb)
        await until(lambda: len(peer.graph(zid)) == 6, what="the bridge's six graph tokens")
        assert peer.nodes() == {("/", AGENT)}
    await until(lambda: peer.graph(zid) == [], what="the bridge's tokens gone")
    assert peer.nodes() == set()


# --- the SDK's publishers drive the robot -----------------------------------------------


def _twist(peer: rp.Peer, x: float, y: float, rot: float) -> dict:
    V = peer.types["geometry_msgs/msg/Vector3"]
    return {"linear": V(x=x, y=y, z=0.0), "angular": V(x=0.0, y=0.0, z=rot)}


async def test_sdk_cmd_vel_drives_and_the_watchdog_stops_when_its_twists_stop(router, domain, peer):
    timeout = 1.0  # well above the Twists' period: a loaded machine must not fire it between two
    async with VirtualMcu(seed=5) as mcu, ros_bridge(mcu, router, domain, motion_timeout=timeout) as rb:
        await rb.wait_connected()
        pub = await asyncio.to_thread(peer.publisher, "/cmd_vel", TWIST)
        # Without an attachment rmw_zenoh drops a sample; so does the bridge.
        before = len(mcu.commands)
        peer.session.put(pub.keyexpr, rp.cdr(TWIST, rp.twist(0.2, 0.0, 0.0)))
        await until(lambda: rb.bridge.ros2.invalid == 1, what="the sample without an attachment refused")
        for _ in range(10):  # 20 Hz, like Nav2's controller
            pub.publish(**_twist(peer, 0.2, 0.1, 0.3))
            t_last = time.monotonic()
            await asyncio.sleep(0.05)
        # The Twists stop: the watchdog stops the robot.
        stop = await mcu.wait_for_command(
            lambda c: isinstance(c, InverseKinematics) and (c.x, c.y, c.rotation) == (0, 0, 0), timeout=10
        )
        assert stop is not None
        commands = list(mcu.commands[before:])
        driven = [c for _, c in commands if isinstance(c, InverseKinematics) and c != stop]
        assert driven and all((c.x, c.y, c.rotation) == pytest.approx((0.2, 0.1, 0.3)) for c in driven)
        # The stop is the watchdog's: it reached the simulator no sooner than
        # motion_timeout after the last Twist written there (a Twist that came
        # while another was written gave way to the newer one), and within a
        # margin of the last one published.
        t_stop = next(t for t, c in reversed(commands) if c == stop)
        t_written = max(t for t, c in commands if isinstance(c, InverseKinematics) and c != stop)
        assert timeout - 0.01 <= t_stop - t_written <= timeout + 1.0, t_stop - t_written
        assert t_stop - t_last <= timeout + 1.0, t_stop - t_last
        await until(lambda: rb.bridge.router.watchdog_stops == 1, what="one watchdog stop")
        await until(lambda: all(v == 0 for v in mcu.model.motors_target_velocity), what="the wheels at rest")
        status = await status_of(rb.session, rb.prefix)
        assert status["ros2"]["received"]["/cmd_vel"] == 10 and status["ros2"]["invalid"] == 1
        # Each Twist written is one command (newest wins: a Twist that arrives
        # while one is written replaces the queued one, so there may be fewer).
        assert status["commands_ok"]["inverse_kinematics"] == len(driven) <= 10
        # NaN is refused by the protocol's validation, as for a query.
        pub.publish(**_twist(peer, float("nan"), 0.0, 0.0))
        await until(lambda: rb.bridge.ros2.invalid == 2, what="the NaN Twist refused")


async def test_read_only_refuses_cmd_vel_and_release_but_takes_an_estop_engage(router, domain, peer):
    async with VirtualMcu(seed=6) as mcu, ros_bridge(mcu, router, domain, read_only=True) as rb:
        await rb.wait_connected()
        twist = await asyncio.to_thread(peer.publisher, "/cmd_vel", TWIST)
        estop = await asyncio.to_thread(peer.publisher, "/agent/software_emergency_stop", BOOL)
        before = len(mcu.commands)
        twist.publish(**_twist(peer, 0.2, 0.0, 0.0))
        await until(lambda: rb.bridge.ros2.refused_read_only == 1, what="the Twist refused")
        estop.publish(data=True)
        stop = await mcu.wait_for_command(lambda c: isinstance(c, SoftwareEmergencyStop), timeout=10)
        assert stop is not None and stop.enabled is True
        await until(lambda: mcu.model.software_estop, what="the e-stop engaged")
        estop.publish(data=False)
        await until(lambda: rb.bridge.ros2.refused_read_only == 2, what="the release refused")
        assert [c for _, c in mcu.commands[before:] if c.name not in ("get_serial_number",)] == [stop]
        assert mcu.model.software_estop
        status = await status_of(rb.session, rb.prefix)
        assert status["ros2"]["refused_read_only"] == 2
        assert status["commands_failed"]["inverse_kinematics"] == 1


async def test_sdk_estop_engages_and_releases_and_agent_system_reports_it(router, domain, peer):
    async with VirtualMcu(seed=7) as mcu, ros_bridge(mcu, router, domain) as rb:
        await rb.wait_connected()
        estop = await asyncio.to_thread(peer.publisher, "/agent/software_emergency_stop", BOOL)
        system = await asyncio.to_thread(peer.subscribe, "/agent/system", SYSTEM)
        estop.publish(data=True)
        await until(lambda: mcu.model.software_estop, what="the e-stop engaged")
        await until(lambda: any(m.software_emergency_stop_enabled for m, _, _ in system.snapshot()), what="agent/system")
        estop.publish(data=False)
        await until(lambda: not mcu.model.software_estop, what="the e-stop released")
        n = len(system.snapshot())
        await until(lambda: len(system.snapshot()) > n and not system.snapshot()[-1][0].software_emergency_stop_enabled,
                    what="agent/system released")


async def test_cmd_vel_stamped_takes_twist_stamped_only(router, domain, peer):
    async with VirtualMcu(seed=8) as mcu, ros_bridge(mcu, router, domain, ros2__cmd_vel_stamped=True) as rb:
        await rb.wait_connected()
        stamped = await asyncio.to_thread(peer.publisher, "/cmd_vel", TWIST_STAMPED)
        plain = await asyncio.to_thread(peer.publisher, "/cmd_vel", TWIST)
        estop = await asyncio.to_thread(peer.publisher, "/agent/software_emergency_stop", BOOL)
        t = peer.types
        stamped.publish(
            header=t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="base_link"),
            twist=t[TWIST](**_twist(peer, -0.1, 0.0, 0.5)),
        )
        got = await mcu.wait_for_command(lambda c: isinstance(c, InverseKinematics), timeout=10)
        assert got is not None and (got.x, got.y, got.rotation) == pytest.approx((-0.1, 0.0, 0.5))
        # A plain Twist's key is another key (another type hash): nobody listens there.
        plain.publish(**_twist(peer, 0.3, 0.0, 0.0))
        estop.publish(data=True)  # sent after it, on the same session
        await until(lambda: mcu.model.software_estop, what="the e-stop engaged")
        assert not [c for _, c in mcu.commands if isinstance(c, InverseKinematics) and c.x == pytest.approx(0.3)]
        assert rb.bridge.ros2.received["/cmd_vel"] == 1


# --- real processes ---------------------------------------------------------------------


async def test_killed_sdk_controller_is_stopped_by_the_watchdog(router, domain, peer):
    """Real processes: the daemon (`run --simulate --ros2`), a controller
    publishing Twists at 20 Hz through the SDK, killed with SIGKILL; the
    robot stops."""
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
        odom = await asyncio.to_thread(peer.subscribe, "/agent/odom", ODOM)

        def vx() -> float | None:
            items = odom.snapshot()
            return items[-1][0].twist.twist.linear.x if items else None

        ctl = await spawn(sys.executable, str(HERE / "ros2_controller.py"), endpoint(router.zport), str(domain), "0.3", "0", "0", "20")
        try:
            assert (await asyncio.wait_for(ctl.stdout.readline(), 30)).strip() == b"publishing"
            await until(lambda: (v := vx()) is not None and v > 0.1, what="the robot driving")
            st = await status()
            assert st["watchdog_stops"] == 0 and st["watchdog_armed"]
            ctl.send_signal(signal.SIGKILL)
            await reap(ctl)
            deadline = time.monotonic() + 15
            while (await status())["watchdog_stops"] != 1:  # ... and stops once the watchdog fires
                assert time.monotonic() < deadline
                await asyncio.sleep(0.05)
            n = len(odom.snapshot())
            await until(lambda: len(odom.snapshot()) > n and abs(vx()) < 1e-6, what="the robot at rest")
        finally:
            if ctl.returncode is None:
                ctl.send_signal(signal.SIGKILL)
                await reap(ctl)
