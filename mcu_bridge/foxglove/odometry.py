"""The odometry as Foxglove's well-known `foxglove.FrameTransform`, so the
3D panel shows the robot moving: `odom` -> `base_link` from McuData's
`transform` (x, y and the rotation about z).

Only the transform is decoded from a frame, and only while a Foxglove
client subscribes to the transform channel.
"""

from __future__ import annotations

import math
import time

import msgspec
from foxglove import Context
from foxglove.channels import FrameTransformChannel
from foxglove.messages import FrameTransform, Quaternion, Timestamp, Vector3


class _Dof(msgspec.Struct):
    # A NaN on the wire is published as null.
    x: float | None
    y: float | None
    rotation: float | None


class _Pose(msgspec.Struct):
    transform: _Dof  # the rest of McuData is skipped, not decoded


_pose = msgspec.json.Decoder(_Pose)


def pose_of(payload: bytes) -> tuple[float, float, float] | None:
    """(x, y, yaw) of an McuData payload; None when it has no finite pose."""
    try:
        t = _pose.decode(payload).transform
    except msgspec.DecodeError:
        return None
    pose = (t.x, t.y, t.rotation)
    if any(v is None or not math.isfinite(v) for v in pose):
        return None
    return pose  # type: ignore[return-value]


def frame_ids(robot: str, namespaced: bool) -> tuple[str, str]:
    """(parent, child). A fleet's robots each get their own frames, under their prefix."""
    if namespaced:
        return f"{robot}/odom", f"{robot}/base_link"
    return "odom", "base_link"


def frame_transform(x: float, y: float, yaw: float, stamp_ns: int, parent: str, child: str) -> FrameTransform:
    return FrameTransform(
        timestamp=Timestamp(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=Vector3(x=x, y=y, z=0.0),
        rotation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
    )


class Odometry:
    """The `<robot>/tf` channel of one robot."""

    def __init__(self, robot: str, context: Context, *, namespaced: bool) -> None:
        self.channel = FrameTransformChannel(f"{robot}/tf", context=context)
        self._parent, self._child = frame_ids(robot, namespaced)

    def log(self, payload: bytes, log_time: int | None) -> None:
        if not self.channel.has_sinks():
            return  # nobody looks: leave the frame undecoded
        pose = pose_of(payload)
        if pose is None:
            return
        stamp = log_time if log_time is not None else time.time_ns()
        self.channel.log(frame_transform(*pose, stamp, self._parent, self._child), log_time=stamp)
