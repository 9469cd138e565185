"""McuData -> the CDR bytes of each published message: what the bridge
puts per frame. Sans-IO.

Each message is one precompiled layout (layouts.py) packed in one call:
the frame ids, joint names and fixed fields are encoded once, at start.
The values are those `McuDataMessages` (messages.py) fills its rosbags
templates with, the readable definition of what each field holds; tests
check the two byte for byte through rosbags' serializer, for random frames.

Every `encode` takes the frame and its stamp, the host receive time split
as builtin_interfaces/Time is (`stamp`), and returns bytes.
"""

from __future__ import annotations

import math

from .layouts import CdrLayout
from .messages import (
    IMU,
    JOINT_NAMES,
    JOINT_STATES,
    MAG,
    MICROTESLA,
    ODOM,
    SYSTEM,
    TF,
    yaw_quaternion,
)

NS_PER_S = 1_000_000_000
#: sensor_msgs/BatteryState's POWER_SUPPLY_{STATUS,HEALTH,TECHNOLOGY}_UNKNOWN.
POWER_SUPPLY_UNKNOWN = 0


def stamp(rx_ns: int) -> tuple[int, int]:
    """(sec, nanosec) of a time in ns since the epoch."""
    return divmod(rx_ns, NS_PER_S)


def _diagonal(layout: CdrLayout) -> CdrLayout:
    """A float64[9] covariance with its diagonal given per frame, zeros elsewhere."""
    return layout.field("d").zeros("d", 3).field("d").zeros("d", 3).field("d")


class OdometryEncoder:
    """nav_msgs/msg/Odometry: pose from `transform` (yaw as a z rotation),
    twist from `forward_kinematic`, covariances zero."""

    __slots__ = ("_pack", "_runs")

    def __init__(self, frame_odom: str, frame_base: str) -> None:
        layout = (
            CdrLayout()
            .header(frame_odom)
            .string(frame_base)  # child_frame_id
            .field("d", 2).zeros("d", 1)  # pose.pose.position: x, y; z
            .field("d", 4)  # pose.pose.orientation
            .zeros("d", 36)  # pose.covariance
            .field("d", 2).zeros("d", 3)  # twist.twist.linear: x, y; z; angular: x, y
            .field("d")  # twist.twist.angular.z
            .zeros("d", 36)  # twist.covariance
        )
        s, self._runs = layout.build()
        self._pack = s.pack

    def encode(self, d, sec: int, nsec: int) -> bytes:
        head, frames = self._runs
        t, v = d.transform, d.forward_kinematic
        qx, qy, qz, qw = yaw_quaternion(t.rotation)
        return self._pack(head, sec, nsec, frames, t.x, t.y, qx, qy, qz, qw, v.x, v.y, v.rotation)


class JointStatesEncoder:
    """sensor_msgs/msg/JointState: the wheels' velocities, and positions
    integrated over the frames seen (velocity times `response_time`, the
    milliseconds between PID ticks). `integrate` must see every frame,
    `encode` only those published."""

    __slots__ = ("_pack", "_runs", "positions")

    def __init__(self) -> None:
        self.positions = [0.0] * len(JOINT_NAMES)
        layout = CdrLayout().header("").const("I", len(JOINT_NAMES))
        for name in JOINT_NAMES:
            layout.string(name)
        layout.const("I", 4).field("d", 4)  # position
        layout.const("I", 4).field("d", 4)  # velocity
        layout.const("I", 0)  # effort: none
        s, self._runs = layout.build()
        self._pack = s.pack

    def integrate(self, d) -> None:
        dt = d.response_time / 1000.0
        v0, v1, v2, v3 = d.motors_actual_velocity
        p = self.positions
        p[0] += v0 * dt
        p[1] += v1 * dt
        p[2] += v2 * dt
        p[3] += v3 * dt

    def encode(self, d, sec: int, nsec: int) -> bytes:
        head, names, count = self._runs
        p, v = self.positions, d.motors_actual_velocity
        return self._pack(head, sec, nsec, names, p[0], p[1], p[2], p[3], count, v[0], v[1], v[2], v[3])


class SystemEncoder:
    """lgdxrobot2_msgs/msg/System: the three e-stop flags and two
    sensor_msgs/BatteryState with voltage and current; what the MCU does not
    measure is NaN or unknown."""

    __slots__ = ("_pack", "_runs")

    def __init__(self) -> None:
        nan = math.nan
        layout = CdrLayout().field("?", 3)  # the e-stop flags
        for _battery in range(2):
            layout.header("")
            layout.field("f").const("f", nan).field("f")  # voltage; temperature; current
            layout.const("f", nan, nan, nan, nan)  # charge, capacity, design_capacity, percentage
            layout.const("B", *[POWER_SUPPLY_UNKNOWN] * 3)  # status, health, technology
            layout.const("?", True)  # present
            layout.const("I", 0).const("I", 0)  # cell_voltage, cell_temperature: none
            layout.string("").string("")  # location, serial_number
        s, self._runs = layout.build()
        self._pack = s.pack

    def encode(self, d, sec: int, nsec: int) -> bytes:
        head, frame1, nan1, rest1, frame2, nan2, rest2 = self._runs
        b1, b2 = d.battery1, d.battery2
        return self._pack(
            head,
            d.software_emergency_stop_enabled,
            d.hardware_emergency_stop_enabled,
            d.battery_low_emergency_stop_enabled,
            sec, nsec, frame1, b1.voltage, nan1, b1.current, rest1,
            sec, nsec, frame2, b2.voltage, nan2, b2.current, rest2,
        )


class ImuEncoder:
    """sensor_msgs/msg/Imu in the base frame: accelerometer and gyroscope,
    each with its own variances; no orientation (covariance[0] = -1)."""

    __slots__ = ("_pack", "_runs")

    def __init__(self, frame_base: str) -> None:
        layout = (
            CdrLayout()
            .header(frame_base)
            .const("d", 0.0, 0.0, 0.0, 1.0)  # orientation
            .const("d", -1.0, *[0.0] * 8)  # orientation_covariance: no estimate
            .field("d", 3)  # angular_velocity
        )
        _diagonal(layout).field("d", 3)  # angular_velocity_covariance; linear_acceleration
        _diagonal(layout)  # linear_acceleration_covariance
        s, self._runs = layout.build()
        self._pack = s.pack

    def encode(self, d, sec: int, nsec: int) -> bytes:
        (head, frame) = self._runs
        imu = d.imu
        a, g = imu.accelerometer, imu.gyroscope
        ac, gc = imu.accelerometer_covariance, imu.gyroscope_covariance
        return self._pack(head, sec, nsec, frame, g.x, g.y, g.z, gc.x, gc.y, gc.z, a.x, a.y, a.z, ac.x, ac.y, ac.z)


class MagneticFieldEncoder:
    """sensor_msgs/msg/MagneticField in the base frame: the field in tesla,
    its variances in T² (the firmware's are µT and µT²)."""

    __slots__ = ("_pack", "_runs")

    def __init__(self, frame_base: str) -> None:
        layout = CdrLayout().header(frame_base).field("d", 3)
        s, self._runs = _diagonal(layout).build()
        self._pack = s.pack

    def encode(self, d, sec: int, nsec: int) -> bytes:
        (head, frame) = self._runs
        f, c = d.imu.magnetometer, d.imu.magnetometer_covariance
        scale = MICROTESLA * MICROTESLA
        return self._pack(
            head, sec, nsec, frame,
            f.x * MICROTESLA, f.y * MICROTESLA, f.z * MICROTESLA,
            c.x * scale, c.y * scale, c.z * scale,
        )


class TfEncoder:
    """tf2_msgs/msg/TFMessage: one transform, frame_odom -> frame_base, as the odometry's pose."""

    __slots__ = ("_pack", "_runs")

    def __init__(self, frame_odom: str, frame_base: str) -> None:
        layout = (
            CdrLayout()
            .const("I", 1)  # transforms: one
            .header(frame_odom)
            .string(frame_base)  # child_frame_id
            .field("d", 2).zeros("d", 1)  # translation: x, y; z
            .field("d", 4)  # rotation
        )
        s, self._runs = layout.build()
        self._pack = s.pack

    def encode(self, d, sec: int, nsec: int) -> bytes:
        head, frames = self._runs
        t = d.transform
        qx, qy, qz, qw = yaw_quaternion(t.rotation)
        return self._pack(head, sec, nsec, frames, t.x, t.y, qx, qy, qz, qw)


class McuDataEncoders:
    """The encoders of one bridge, one per published topic."""

    def __init__(self, *, frame_odom: str = "odom", frame_base: str = "base_link") -> None:
        self.odom = OdometryEncoder(frame_odom, frame_base)
        self.joint_states = JointStatesEncoder()
        self.system = SystemEncoder()
        self.imu = ImuEncoder(frame_base)
        self.mag = MagneticFieldEncoder(frame_base)
        self.tf = TfEncoder(frame_odom, frame_base)
        #: type name -> encode, for the adapter's publishers.
        self.by_type = {
            ODOM.type_name: self.odom.encode,
            JOINT_STATES.type_name: self.joint_states.encode,
            SYSTEM.type_name: self.system.encode,
            IMU.type_name: self.imu.encode,
            MAG.type_name: self.mag.encode,
            TF.type_name: self.tf.encode,
        }
