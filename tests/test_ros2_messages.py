"""McuData -> CDR and subscribed CDR -> commands. Every published message is
decoded back with rosbags over the message definitions in tests/ros2_msgs
(an independent path: its deserializer and the .msg files, not our templates
nor our typestore) and compared with the McuData it came from, field by
field as the upstream agent's sensors.cpp fills them (differences named);
the subscribed messages are built and serialized the same way."""

from __future__ import annotations

import math
import random

import pytest
import ros2_peer
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mcu_bridge.protocol import (
    CommandError,
    InverseKinematics,
    McuAxis,
    McuData,
    McuDof,
    McuImuData,
    McuPower,
    SoftwareEmergencyStop,
)
from mcu_bridge.ros2 import messages as m
from mcu_bridge.ros2.encoders import McuDataEncoders, stamp
from mcu_bridge.sim.firmware import f32
from mcu_bridge.sim.random_frames import random_data

TS = ros2_peer.typestore()
RX_NS = 1_765_000_000_123_456_789


def cdr(msgs: m.McuDataMessages, kind: str, d, rx_ns=RX_NS):
    topic = {"odom": m.ODOM, "system": m.SYSTEM, "joint_states": m.JOINT_STATES, "imu": m.IMU, "mag": m.MAG, "tf": m.TF}[kind]
    message = getattr(msgs, f"fill_{kind}")(d, rx_ns)
    raw = bytes(m.CdrWriter(topic.type_name).serialize(message))
    assert raw[:4] == b"\x00\x01\x00\x00"  # CDR little-endian
    return TS.deserialize_cdr(raw, topic.type_name)


def with_imu(d, rng):
    def ax():
        return McuAxis(f32(rng.uniform(-50, 50)), f32(rng.uniform(-50, 50)), f32(rng.uniform(-50, 50)))

    def var():
        return McuAxis(f32(rng.uniform(0, 1)), f32(rng.uniform(0, 1)), f32(rng.uniform(0, 1)))

    import msgspec

    return msgspec.structs.replace(d, imu=McuImuData(ax(), var(), ax(), var(), ax(), var()))


def check_stamp(header, rx_ns=RX_NS):
    assert header.stamp.sec == rx_ns // 10**9 and header.stamp.nanosec == rx_ns % 10**9


@pytest.mark.parametrize("seed", range(5))
def test_odom_decodes_to_the_frame(seed):
    d = random_data(random.Random(seed), 10)
    o = cdr(m.McuDataMessages(frame_odom="odom", frame_base="base_footprint"), "odom", d)
    check_stamp(o.header)
    assert o.header.frame_id == "odom" and o.child_frame_id == "base_footprint"
    p = o.pose.pose
    assert (p.position.x, p.position.y, p.position.z) == (d.transform.x, d.transform.y, 0.0)
    q = p.orientation
    assert (q.x, q.y) == (0.0, 0.0)
    assert math.atan2(2 * q.w * q.z, 1 - 2 * q.z * q.z) == pytest.approx(math.remainder(d.transform.rotation, 2 * math.pi), abs=1e-9)
    assert q.z**2 + q.w**2 == pytest.approx(1.0)
    t = o.twist.twist
    assert (t.linear.x, t.linear.y, t.angular.z) == (d.forward_kinematic.x, d.forward_kinematic.y, d.forward_kinematic.rotation)
    assert (t.linear.z, t.angular.x, t.angular.y) == (0.0, 0.0, 0.0)
    # Covariances as upstream: not set, all zero.
    assert not o.pose.covariance.any() and not o.twist.covariance.any()


@pytest.mark.parametrize("seed", range(5))
def test_system_decodes_to_the_frame(seed):
    d = random_data(random.Random(seed), 10)
    s = cdr(m.McuDataMessages(), "system", d)
    assert s.software_emergency_stop_enabled is d.software_emergency_stop_enabled
    assert s.hardware_emergency_stop_enabled is d.hardware_emergency_stop_enabled
    assert s.bettery_low_emergency_stop_enabled is d.battery_low_emergency_stop_enabled
    for b, src in ((s.battery1, d.battery1), (s.battery2, d.battery2)):
        # float32 in the message, and so in the firmware: exact.
        assert (b.voltage, b.current) == (src.voltage, src.current)
        check_stamp(b.header)
        # Not measured: NaN, as the BatteryState documentation asks (upstream
        # computes a "percentage" that is a fraction below 16.8 V and 100 above).
        for name in ("temperature", "charge", "capacity", "design_capacity", "percentage"):
            assert math.isnan(getattr(b, name)), name
        assert b.present is True
        assert (b.power_supply_status, b.power_supply_health, b.power_supply_technology) == (0, 0, 0)
        assert len(b.cell_voltage) == 0 and b.location == "" and b.serial_number == ""


def test_joint_states_integrate_the_wheel_velocities():
    rng = random.Random(3)
    msgs = m.McuDataMessages()
    expected = [0.0] * 4
    for i in range(20):
        d = random_data(rng, rng.choice([9, 10, 11]), bound=5.0)
        j = cdr(msgs, "joint_states", d, RX_NS + i * 10_000_000)
        for k in range(4):
            expected[k] += d.motors_actual_velocity[k] * d.response_time / 1000.0
        check_stamp(j.header, RX_NS + i * 10_000_000)
        assert j.name == ["wheel1_link_joint", "wheel2_link_joint", "wheel3_link_joint", "wheel4_link_joint"]
        assert list(j.velocity) == d.motors_actual_velocity
        assert list(j.position) == pytest.approx(expected, rel=1e-12, abs=1e-12)
        assert len(j.effort) == 0


@pytest.mark.parametrize("seed", range(5))
def test_imu_and_mag_decode_to_the_frame(seed):
    rng = random.Random(seed)
    d = with_imu(random_data(rng, 10), rng)
    msgs = m.McuDataMessages(frame_base="base_link")
    imu = cdr(msgs, "imu", d)
    check_stamp(imu.header)
    assert imu.header.frame_id == "base_link"
    assert imu.orientation_covariance[0] == -1.0  # no orientation
    a, g = d.imu.accelerometer, d.imu.gyroscope
    assert (imu.linear_acceleration.x, imu.linear_acceleration.y, imu.linear_acceleration.z) == (a.x, a.y, a.z)
    assert (imu.angular_velocity.x, imu.angular_velocity.y, imu.angular_velocity.z) == (g.x, g.y, g.z)
    ac, gc = d.imu.accelerometer_covariance, d.imu.gyroscope_covariance
    assert list(imu.linear_acceleration_covariance) == [ac.x, 0, 0, 0, ac.y, 0, 0, 0, ac.z]
    # The gyroscope's own variances (upstream copies the accelerometer's here).
    assert list(imu.angular_velocity_covariance) == [gc.x, 0, 0, 0, gc.y, 0, 0, 0, gc.z]

    mag = cdr(msgs, "mag", d)
    check_stamp(mag.header)
    f, c = d.imu.magnetometer, d.imu.magnetometer_covariance
    got = mag.magnetic_field
    assert (got.x, got.y, got.z) == pytest.approx((f.x * 1e-6, f.y * 1e-6, f.z * 1e-6), rel=1e-15)
    cov = mag.magnetic_field_covariance
    assert [cov[0], cov[4], cov[8]] == pytest.approx([c.x * 1e-12, c.y * 1e-12, c.z * 1e-12], rel=1e-15)
    assert [cov[i] for i in (1, 2, 3, 5, 6, 7)] == [0.0] * 6


def test_no_imu_messages_without_an_imu_block():
    d = random_data(random.Random(1), 10)
    assert d.imu is None
    msgs = m.McuDataMessages()
    assert msgs.fill_imu(d, RX_NS) is None and msgs.fill_mag(d, RX_NS) is None


def test_tf_is_odom_to_base():
    d = random_data(random.Random(9), 10)
    tf = cdr(m.McuDataMessages(frame_odom="world_odom", frame_base="base"), "tf", d)
    assert len(tf.transforms) == 1
    t = tf.transforms[0]
    check_stamp(t.header)
    assert t.header.frame_id == "world_odom" and t.child_frame_id == "base"
    assert (t.transform.translation.x, t.transform.translation.y, t.transform.translation.z) == (d.transform.x, d.transform.y, 0.0)
    assert t.transform.rotation.z == pytest.approx(math.sin(d.transform.rotation / 2))
    assert t.transform.rotation.w == pytest.approx(math.cos(d.transform.rotation / 2))


def test_reused_buffer_gives_each_frame_its_own_bytes():
    rng = random.Random(5)
    msgs = m.McuDataMessages()
    w = m.CdrWriter(m.ODOM.type_name)
    d1, d2 = random_data(rng, 1), random_data(rng, 2)
    b1 = bytes(w.serialize(msgs.fill_odom(d1, 1)))
    b2 = bytes(w.serialize(msgs.fill_odom(d2, 2)))
    assert b1 != b2
    assert b1 == bytes(TS.serialize_cdr(msgs.fill_odom(d1, 1), m.ODOM.type_name))


# --- subscriptions -> commands ---------------------------------------------------------


def twist_cdr(x, y, rot, *, stamped=False, z=0.0):
    t = TS.types
    V = t["geometry_msgs/msg/Vector3"]
    tw = t["geometry_msgs/msg/Twist"](linear=V(x=x, y=y, z=z), angular=V(x=0.0, y=0.0, z=rot))
    if stamped:
        hdr = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id="base_link")
        return bytes(TS.serialize_cdr(t["geometry_msgs/msg/TwistStamped"](header=hdr, twist=tw), "geometry_msgs/msg/TwistStamped"))
    return bytes(TS.serialize_cdr(tw, "geometry_msgs/msg/Twist"))


def bool_cdr(value: bool) -> bytes:
    return bytes(TS.serialize_cdr(TS.types["std_msgs/msg/Bool"](data=value), "std_msgs/msg/Bool"))


def test_twist_becomes_inverse_kinematics():
    cmd = m.twist_command(twist_cdr(0.25, -0.5, 1.5, z=9.0), stamped=False)
    assert cmd == InverseKinematics(x=0.25, y=-0.5, rotation=1.5)
    cmd = m.twist_command(twist_cdr(0.1, 0.0, -0.2, stamped=True), stamped=True)
    assert cmd == InverseKinematics(x=0.1, y=0.0, rotation=-0.2)


def test_bool_becomes_software_emergency_stop():
    assert m.estop_command(bool_cdr(True)) == SoftwareEmergencyStop(enabled=True)
    assert m.estop_command(bool_cdr(False)) == SoftwareEmergencyStop(enabled=False)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, 1e39])
def test_twists_the_protocol_refuses_raise_command_error(bad):
    with pytest.raises(CommandError):
        m.twist_command(twist_cdr(bad, 0.0, 0.0), stamped=False)
    with pytest.raises(CommandError):
        m.twist_command(twist_cdr(0.0, 0.0, bad), stamped=False)


@pytest.mark.parametrize("payload", [b"", b"\x00\x01\x00\x00", b"\x00\x01\x00\x00" + bytes(7), b"garbage!"])
def test_malformed_cdr_raises_message_error(payload):
    with pytest.raises(m.MessageError):
        m.twist_command(payload, stamped=False)
    with pytest.raises(m.MessageError):
        m.estop_command(payload)


def test_a_twist_is_not_a_twist_stamped():
    with pytest.raises(m.MessageError):
        m.twist_command(twist_cdr(0.1, 0, 0), stamped=True)


def test_writer_follows_a_message_that_changes_size():
    import numpy as np

    msgs = m.McuDataMessages()
    w = m.CdrWriter(m.JOINT_STATES.type_name)
    j = msgs.fill_joint_states(random_data(random.Random(2), 10), RX_NS)
    first = len(w.serialize(j))
    j.name = j.name + ["a_fifth_joint_with_a_long_name"]
    j.position, j.velocity = np.arange(5.0), np.arange(5.0)
    grown = bytes(w.serialize(j))
    assert len(grown) > first
    assert TS.deserialize_cdr(grown, m.JOINT_STATES.type_name).name[-1] == "a_fifth_joint_with_a_long_name"
    j.name, j.position, j.velocity = ["a"], np.zeros(1), np.zeros(1)
    shrunk = bytes(w.serialize(j))
    assert shrunk == bytes(TS.serialize_cdr(j, m.JOINT_STATES.type_name))


def test_nan_from_the_firmware_stays_nan_in_cdr():
    # JSON has no NaN (the native path writes null); CDR doubles carry it as is.
    import msgspec

    from mcu_bridge.protocol import McuDof, McuPower

    d = random_data(random.Random(4), 10)
    d = msgspec.structs.replace(d, transform=McuDof(math.nan, 1.0, math.inf), battery1=McuPower(math.nan, 2.0))
    msgs = m.McuDataMessages()
    o = cdr(msgs, "odom", d)
    assert math.isnan(o.pose.pose.position.x) and o.pose.pose.position.y == 1.0
    q = o.pose.pose.orientation  # an infinite yaw: no rotation to give
    assert all(math.isnan(v) for v in (q.x, q.y, q.z, q.w))
    tf = cdr(msgs, "tf", d)
    assert math.isnan(tf.transforms[0].transform.rotation.w)
    s = cdr(msgs, "system", d)
    assert math.isnan(s.battery1.voltage) and s.battery1.current == 2.0


# --- the bridge's encoders: rosbags' serializer, byte for byte ---------------------------

#: (topic, the name of its McuDataMessages.fill_<name> and of its McuDataEncoders attribute)
ENCODED = [(m.ODOM, "odom"), (m.JOINT_STATES, "joint_states"), (m.SYSTEM, "system"), (m.IMU, "imu"), (m.MAG, "mag"), (m.TF, "tf")]


def assert_encoded_as_rosbags(ref: m.McuDataMessages, enc: McuDataEncoders, d, rx_ns: int) -> None:
    """Every message of one frame: the encoder's bytes are rosbags' serialize_cdr
    of the template filled from the same frame (a fresh buffer: no reuse hides a byte)."""
    enc.joint_states.integrate(d)
    sec, nsec = stamp(rx_ns)
    for topic, kind in ENCODED:
        if d.imu is None and kind in ("imu", "mag"):
            continue
        want = bytes(TS.serialize_cdr(getattr(ref, f"fill_{kind}")(d, rx_ns), topic.type_name))
        got = getattr(enc, kind).encode(d, sec, nsec)
        assert type(got) is bytes
        assert got == want, (kind, got.hex(), want.hex())


#: Any float32 the wire can carry: NaN, infinities, -0.0, subnormals, the largest.
wire_f32 = st.floats(width=32)
wire_axes = st.builds(McuAxis, wire_f32, wire_f32, wire_f32)


def f32_lists(n: int):
    return st.lists(wire_f32, min_size=n, max_size=n)


mcu_data = st.builds(
    McuData,
    st.integers(0, 2**32 - 1),
    st.builds(McuDof, wire_f32, wire_f32, wire_f32),
    st.builds(McuDof, wire_f32, wire_f32, wire_f32),
    f32_lists(4),
    f32_lists(4),
    f32_lists(4),
    st.lists(st.integers(0, 9599), min_size=4, max_size=4),
    st.builds(McuPower, wire_f32, wire_f32),
    st.builds(McuPower, wire_f32, wire_f32),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.none() | st.builds(McuImuData, wire_axes, wire_axes, wire_axes, wire_axes, wire_axes, wire_axes),
)
#: Host receive times builtin_interfaces/Time holds (int32 seconds).
rx_times = st.integers(0, 2**31 * 10**9 - 1)
#: Frame ids of any length (every CDR padding), any text UTF-8 can encode.
frame_ids = st.text(st.characters(exclude_categories=("Cs",)), min_size=1, max_size=24)


@given(frame_ids, frame_ids, st.lists(st.tuples(mcu_data, rx_times), min_size=1, max_size=6))
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_encoders_write_rosbags_bytes_for_any_frames(frame_odom, frame_base, frames):
    # A sequence of frames: the joint positions integrate across them.
    ref = m.McuDataMessages(frame_odom=frame_odom, frame_base=frame_base)
    enc = McuDataEncoders(frame_odom=frame_odom, frame_base=frame_base)
    for d, rx_ns in frames:
        assert_encoded_as_rosbags(ref, enc, d, rx_ns)


@pytest.mark.parametrize(
    "frame_odom, frame_base",
    [("odom", "base_link"), ("world_odom", "base_footprint"), ("o", "b"), ("odöm", "robot7/base_link")],
)
def test_encoders_write_rosbags_bytes_for_simulator_frames(frame_odom, frame_base):
    rng = random.Random(f"{frame_odom}/{frame_base}")
    ref = m.McuDataMessages(frame_odom=frame_odom, frame_base=frame_base)
    enc = McuDataEncoders(frame_odom=frame_odom, frame_base=frame_base)
    for i in range(300):
        d = random_data(rng, rng.choice([9, 10, 11]), bound=rng.choice([1.0, 50.0, 3e38]))
        if i % 2:
            d = with_imu(d, rng)
        assert_encoded_as_rosbags(ref, enc, d, RX_NS + i * 10_000_000)


def test_joint_positions_follow_frames_that_were_not_encoded():
    # The bridge integrates every frame but encodes only those a reader gets.
    rng = random.Random(12)
    ref, enc = m.McuDataMessages(), McuDataEncoders()
    for i in range(50):
        d = random_data(rng, 10)
        ref.fill_joint_states(d, RX_NS)
        enc.joint_states.integrate(d)
    d = random_data(rng, 10)
    ts_ref = bytes(TS.serialize_cdr(ref.fill_joint_states(d, RX_NS), m.JOINT_STATES.type_name))
    enc.joint_states.integrate(d)
    assert enc.joint_states.encode(d, *stamp(RX_NS)) == ts_ref
