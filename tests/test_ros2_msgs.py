"""The hand-written CDR of nav_msgs/msg/Odometry (common/ros2/msgs.py) against rosbags' generic
serializer, byte for byte, over frame names of every padding length, and read back by rosbags."""

from __future__ import annotations

import math

import numpy as np
import pytest

from odomlearn.common.ros2.msgs import (
    ODOMETRY_TYPE,
    serialize_odometry,
    serialize_odometry_rosbags,
    typestore,
)
from odomlearn.common.wire.messages import Pose2D
from tests.conftest import make_odom


@pytest.mark.parametrize("frame", ["", "o", "od", "odo", "odom", "map_12", "a_long_frame_name_7"])
@pytest.mark.parametrize("child", ["", "b", "base_link", "base_footprint"])
def test_odometry_cdr_is_byte_for_byte_rosbags(frame, child):
    rng = np.random.default_rng(len(frame) * 31 + len(child))
    a = rng.normal(size=(3, 3)) * 1e-2
    o = make_odom(
        stamp=1_700_000_123_456_789_012,
        pose=Pose2D(
            x=float(rng.normal(0, 50)), y=float(rng.normal(0, 50)), theta=float(rng.uniform(-math.pi, math.pi))
        ),
        delta=Pose2D(x=float(rng.normal(0, 0.02)), y=float(rng.normal(0, 1e-3)), theta=float(rng.normal(0, 0.01))),
        covariance=[float(v) for v in (a @ a.T).ravel()],
        frame_id=frame,
        child_frame_id=child,
    )
    fast = serialize_odometry(o)
    assert fast == serialize_odometry_rosbags(o)
    back = typestore().deserialize_cdr(fast, ODOMETRY_TYPE)
    assert (back.header.frame_id, back.child_frame_id) == (frame, child)
    assert back.pose.pose.position.x == o.pose.x and back.header.stamp.nanosec == 456_789_012
