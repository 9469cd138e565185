"""McuData -> the upstream agent's ROS 2 messages as CDR bytes, and the
subscribed messages -> validated commands. Sans-IO.

Types and CDR come from rosbags (its typestore has ROS 2 Jazzy's message
definitions; lgdxrobot2_msgs/msg/System is registered from its .msg text).
What each field holds follows the upstream agent's `sensors.cpp`
(yukaitung/lgdxrobot2-ros2), with the differences named where they are made.

`McuDataMessages` is the readable definition of what each field holds: one
rosbags template per topic, filled in place from a frame. The bridge itself
publishes through encoders.py, which packs the same values into
precompiled layouts; tests check the two byte for byte.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from ..protocol import Command, McuData, parse_command
from .layouts import CDR_LE_HEADER

#: lgdxrobot2_msgs/msg/System.msg, as in the upstream repository (the
#: "bettery" spelling is upstream's and part of the type, hence of its hash).
SYSTEM_MSG = """\
bool software_emergency_stop_enabled
bool hardware_emergency_stop_enabled
bool bettery_low_emergency_stop_enabled
sensor_msgs/BatteryState battery1
sensor_msgs/BatteryState battery2
"""
SYSTEM_TYPE = "lgdxrobot2_msgs/msg/System"

#: The upstream agent's joint names, wheel 1..4 in the firmware's motor order.
JOINT_NAMES = ("wheel1_link_joint", "wheel2_link_joint", "wheel3_link_joint", "wheel4_link_joint")

#: 1 µT in tesla, and its square for variances.
MICROTESLA = 1e-6


@lru_cache(maxsize=1)
def typestore():
    """ROS 2 Jazzy's types plus lgdxrobot2_msgs/msg/System."""
    ts = get_typestore(Stores.ROS2_JAZZY)
    ts.register(get_types_from_msg(SYSTEM_MSG, SYSTEM_TYPE))
    return ts


def type_hash(type_name: str) -> str:
    return typestore().hash_rihs01(type_name)


@dataclass(frozen=True)
class Topic:
    name: str  # relative to the namespace, or absolute when it starts with "/"
    type_name: str


ODOM = Topic("agent/odom", "nav_msgs/msg/Odometry")
SYSTEM = Topic("agent/system", SYSTEM_TYPE)
JOINT_STATES = Topic("joint_states", "sensor_msgs/msg/JointState")
IMU = Topic("agent/imu", "sensor_msgs/msg/Imu")
MAG = Topic("agent/mag", "sensor_msgs/msg/MagneticField")
#: tf2_ros' TransformBroadcaster publishes on the absolute /tf.
TF = Topic("/tf", "tf2_msgs/msg/TFMessage")
CMD_VEL = Topic("cmd_vel", "geometry_msgs/msg/Twist")
CMD_VEL_STAMPED = Topic("cmd_vel", "geometry_msgs/msg/TwistStamped")
ESTOP = Topic("agent/software_emergency_stop", "std_msgs/msg/Bool")


class CdrWriter:
    """Serializes one type into a reused buffer (header included), through
    rosbags: any message, at rosbags' speed. The bridge's per-frame path
    uses encoders.py instead; this is for the templates and their tests."""

    def __init__(self, type_name: str) -> None:
        self.type_name = type_name
        self._ts = typestore()
        self._msgdef = self._ts.get_msgdef(type_name)
        self._buf = bytearray()
        self._body = memoryview(self._buf)

    def serialize(self, message) -> bytearray:
        """The CDR bytes of `message`. The buffer is overwritten by the next
        call: hand it to something that copies (a Zenoh put does)."""
        if self._buf:
            # The templates keep their size (fixed strings and array lengths):
            # write into the last buffer and only size it again if that fails.
            try:
                if self._msgdef.serialize_cdr_le(self._body, 0, message, self._ts) + 4 == len(self._buf):
                    return self._buf
            except (IndexError, ValueError, struct.error):  # larger than before: past the end
                pass
        size = 4 + self._msgdef.getsize_cdr(0, message, self._ts)
        self._buf = bytearray(size)
        self._buf[:4] = CDR_LE_HEADER
        self._body = memoryview(self._buf)[4:]
        end = self._msgdef.serialize_cdr_le(self._body, 0, message, self._ts)
        assert end + 4 == size
        return self._buf


def _set_stamp(header, rx_ns: int) -> None:
    header.stamp.sec, header.stamp.nanosec = divmod(rx_ns, 1_000_000_000)


class McuDataMessages:
    """The messages of one bridge: templates filled from each McuData.

    Stamps are the host receive time of the frame. Joint positions are
    integrated over the frames seen, as upstream does (velocity times the
    frame's `response_time`, the milliseconds between PID ticks)."""

    def __init__(self, *, frame_odom: str = "odom", frame_base: str = "base_link") -> None:
        t = typestore().types
        Time, Header = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"]
        Vector3, Point = t["geometry_msgs/msg/Vector3"], t["geometry_msgs/msg/Point"]
        Quaternion = t["geometry_msgs/msg/Quaternion"]

        def header(frame_id: str = ""):
            return Header(stamp=Time(sec=0, nanosec=0), frame_id=frame_id)

        def zeros(n: int, dtype=np.float64):
            return np.zeros(n, dtype=dtype)

        self.frame_odom, self.frame_base = frame_odom, frame_base
        # Odometry: covariances all zero, as upstream leaves them.
        self.odom = t["nav_msgs/msg/Odometry"](
            header=header(frame_odom),
            child_frame_id=frame_base,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=t["geometry_msgs/msg/Pose"](
                    position=Point(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
                ),
                covariance=zeros(36),
            ),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](
                    linear=Vector3(x=0.0, y=0.0, z=0.0), angular=Vector3(x=0.0, y=0.0, z=0.0)
                ),
                covariance=zeros(36),
            ),
        )
        Battery = t["sensor_msgs/msg/BatteryState"]

        def battery():
            # BatteryState's documentation: fields that are not measured are NaN.
            nan = math.nan
            return Battery(
                header=header(), voltage=nan, temperature=nan, current=nan, charge=nan, capacity=nan,
                design_capacity=nan, percentage=nan,
                power_supply_status=Battery.POWER_SUPPLY_STATUS_UNKNOWN,
                power_supply_health=Battery.POWER_SUPPLY_HEALTH_UNKNOWN,
                power_supply_technology=Battery.POWER_SUPPLY_TECHNOLOGY_UNKNOWN,
                present=True, cell_voltage=zeros(0, np.float32), cell_temperature=zeros(0, np.float32),
                location="", serial_number="",
            )

        self.system = t[SYSTEM_TYPE](
            software_emergency_stop_enabled=False,
            hardware_emergency_stop_enabled=False,
            bettery_low_emergency_stop_enabled=False,
            battery1=battery(),
            battery2=battery(),
        )
        self.joint_positions = [0.0] * 4
        self.joint_states = t["sensor_msgs/msg/JointState"](
            header=header(), name=list(JOINT_NAMES), position=zeros(4), velocity=zeros(4), effort=zeros(0)
        )
        # IMU and magnetometer in the base frame: upstream leaves frame_id
        # empty, which no TF lookup (robot_localization's, say) can resolve.
        self.imu = t["sensor_msgs/msg/Imu"](
            header=header(frame_base),
            orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=zeros(9),
            angular_velocity=Vector3(x=0.0, y=0.0, z=0.0),
            angular_velocity_covariance=zeros(9),
            linear_acceleration=Vector3(x=0.0, y=0.0, z=0.0),
            linear_acceleration_covariance=zeros(9),
        )
        self.imu.orientation_covariance[0] = -1.0  # no orientation estimate
        self.mag = t["sensor_msgs/msg/MagneticField"](
            header=header(frame_base), magnetic_field=Vector3(x=0.0, y=0.0, z=0.0), magnetic_field_covariance=zeros(9)
        )
        Transform = t["geometry_msgs/msg/Transform"]
        self.transform = t["geometry_msgs/msg/TransformStamped"](
            header=header(frame_odom),
            child_frame_id=frame_base,
            transform=Transform(translation=Vector3(x=0.0, y=0.0, z=0.0), rotation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
        )
        self.tf = t["tf2_msgs/msg/TFMessage"](transforms=[self.transform])

    # Each fill_* updates its template from the frame and returns it.

    def fill_odom(self, d: McuData, rx_ns: int):
        m = self.odom
        _set_stamp(m.header, rx_ns)
        p = m.pose.pose
        p.position.x, p.position.y = d.transform.x, d.transform.y
        _yaw_quaternion(p.orientation, d.transform.rotation)
        tw = m.twist.twist
        tw.linear.x, tw.linear.y = d.forward_kinematic.x, d.forward_kinematic.y
        tw.angular.z = d.forward_kinematic.rotation
        return m

    def fill_system(self, d: McuData, rx_ns: int):
        m = self.system
        m.software_emergency_stop_enabled = d.software_emergency_stop_enabled
        m.hardware_emergency_stop_enabled = d.hardware_emergency_stop_enabled
        m.bettery_low_emergency_stop_enabled = d.battery_low_emergency_stop_enabled
        for b, src in ((m.battery1, d.battery1), (m.battery2, d.battery2)):
            _set_stamp(b.header, rx_ns)
            b.voltage, b.current = src.voltage, src.current
        return m

    def fill_joint_states(self, d: McuData, rx_ns: int):
        m = self.joint_states
        _set_stamp(m.header, rx_ns)
        dt = d.response_time / 1000.0
        pos = self.joint_positions
        for i, v in enumerate(d.motors_actual_velocity):
            pos[i] += v * dt
        m.position[:] = pos
        m.velocity[:] = d.motors_actual_velocity
        return m

    def fill_imu(self, d: McuData, rx_ns: int):
        """None on 2025-11 firmware, which sends no IMU block."""
        imu = d.imu
        if imu is None:
            return None
        m = self.imu
        _set_stamp(m.header, rx_ns)
        a, g = imu.accelerometer, imu.gyroscope
        m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z = a.x, a.y, a.z
        m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z = g.x, g.y, g.z
        # Each vector with its own variances. (Upstream puts the
        # accelerometer's into angular_velocity_covariance too.)
        ac, gc = imu.accelerometer_covariance, imu.gyroscope_covariance
        cov = m.linear_acceleration_covariance
        cov[0], cov[4], cov[8] = ac.x, ac.y, ac.z
        cov = m.angular_velocity_covariance
        cov[0], cov[4], cov[8] = gc.x, gc.y, gc.z
        return m

    def fill_mag(self, d: McuData, rx_ns: int):
        imu = d.imu
        if imu is None:
            return None
        m = self.mag
        _set_stamp(m.header, rx_ns)
        f = imu.magnetometer
        m.magnetic_field.x, m.magnetic_field.y, m.magnetic_field.z = (
            f.x * MICROTESLA, f.y * MICROTESLA, f.z * MICROTESLA
        )
        # The firmware's variances are in µT²; the message's are in T².
        c = imu.magnetometer_covariance
        cov = m.magnetic_field_covariance
        scale = MICROTESLA * MICROTESLA
        cov[0], cov[4], cov[8] = c.x * scale, c.y * scale, c.z * scale
        return m

    def fill_tf(self, d: McuData, rx_ns: int):
        t = self.transform
        _set_stamp(t.header, rx_ns)
        t.transform.translation.x, t.transform.translation.y = d.transform.x, d.transform.y
        _yaw_quaternion(t.transform.rotation, d.transform.rotation)
        return self.tf


_NO_ROTATION = (math.nan, math.nan, math.nan, math.nan)


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of tf2's setRPY(0, 0, yaw): a rotation about z only. A
    non-finite yaw from the firmware (math.sin(inf) raises) gives all NaN."""
    if not math.isfinite(yaw):
        return _NO_ROTATION
    half = yaw * 0.5
    return 0.0, 0.0, math.sin(half), math.cos(half)


def _yaw_quaternion(q, yaw: float) -> None:
    q.x, q.y, q.z, q.w = yaw_quaternion(yaw)


# --- subscriptions ------------------------------------------------------------


class MessageError(ValueError):
    """A subscribed sample that is not a valid message of its topic's type."""


def decode(payload: bytes, type_name: str):
    try:
        return typestore().deserialize_cdr(payload, type_name)
    except Exception as e:  # rosbags raises several kinds for short or garbled CDR
        raise MessageError(f"not a {type_name} in CDR: {type(e).__name__}: {e}") from None


def twist_command(payload: bytes, *, stamped: bool) -> Command:
    """cmd_vel -> inverse_kinematics(linear.x, linear.y, angular.z), through
    the protocol's validation. Raises MessageError or CommandError."""
    msg = decode(payload, CMD_VEL_STAMPED.type_name if stamped else CMD_VEL.type_name)
    twist = msg.twist if stamped else msg
    return parse_command(
        "inverse_kinematics",
        {"x": float(twist.linear.x), "y": float(twist.linear.y), "rotation": float(twist.angular.z)},
    )


def estop_command(payload: bytes) -> Command:
    """std_msgs/Bool -> software_emergency_stop(enabled=data)."""
    msg = decode(payload, ESTOP.type_name)
    return parse_command("software_emergency_stop", {"enabled": bool(msg.data)})
