"""The odometry sources as ROS 2 topics: /<robot>/odom/<name> (nav_msgs/msg/Odometry), optional /tf.

Every source in common/wire/keys.ODOM_NAMES gets a publisher (corrected, wheel, ekf, and any source
added there, such as fused), so `ros2 topic list` shows them and `ros2 topic echo
/jackal/odom/corrected` prints them, from the same Odometry messages that go out as msgpack on the
odomlearn keys (those stay as they are). frame_id odom, child_frame_id base_link, header stamp = the
sample's sensor stamp, the pose covariance where the source has one (common/ros2/msgs.py). With a
TF source, its pose also goes out as the odom → base_link transform on /tf (off by default: a robot
usually has one odom → base_link broadcaster already).
"""

from __future__ import annotations

import logging
import re

import pydantic
import zenoh

from odomlearn.common.ros2 import rmw
from odomlearn.common.ros2.msgs import ODOMETRY_TYPE, TF_TYPE, serialize_odometry, serialize_tf
from odomlearn.common.ros2.node import Ros2Node
from odomlearn.common.runtime.node import Counters
from odomlearn.common.wire.keys import ODOM_NAMES
from odomlearn.common.wire.messages import Odometry

log = logging.getLogger(__name__)


_ROS_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def odom_topic(robot: str, source: str) -> str:
    """/<robot>/odom/<name>; the robot name must be a ROS 2 name token (letters, digits, _)."""
    if not _ROS_NAME.match(robot):
        raise ValueError(
            f"robot name {robot!r} is not a valid ROS 2 name (letters, digits and _): use --robot or --no-ros2"
        )
    return f"/{robot}/odom/{ODOM_NAMES[source]}"


class Ros2Outputs:
    """One ROS 2 node (default odomlearn_inference) publishing every odometry source."""

    def __init__(
        self,
        session: zenoh.Session,
        robot: str,
        domain: int = 0,
        tf_source: str | None = None,
        node_name: str = "odomlearn_inference",
        counters: Counters | None = None,
        distro: str = rmw.DEFAULT_DISTRO,
    ) -> None:
        if tf_source is not None and tf_source not in ODOM_NAMES:
            raise ValueError(f"--ros2-tf-source {tf_source!r}: one of {', '.join(ODOM_NAMES)}")
        self.node = Ros2Node(session, node_name, "/", domain, distro)
        self.robot, self.tf_source = robot, tf_source
        self.counters = counters or Counters()
        self.pubs = {src: self.node.publisher(odom_topic(robot, src), ODOMETRY_TYPE) for src in ODOM_NAMES}
        self.tf = self.node.publisher("/tf", TF_TYPE, rmw.TF_QOS) if tf_source else None
        log.info(
            "ROS 2 (rmw_zenoh, %s, domain %d): node /%s publishing %s%s",
            distro,
            domain,
            node_name,
            ", ".join(odom_topic(robot, s) for s in ODOM_NAMES),
            f" and /tf (odom → base_link from {tf_source})" if tf_source else "",
        )

    def publish(self, o: Odometry) -> None:
        """Never raises: a failed ROS 2 publication is counted, the msgpack output goes on."""
        try:
            pub = self.pubs.get(o.source)
            if pub is None:
                self.counters.add(f"ros2:unknown_source:{o.source}")
                return
            pub.put(serialize_odometry(o))
            self.counters.add("ros2:published")
            if self.tf is not None and o.source == self.tf_source:
                self.tf.put(serialize_tf(o))
        except Exception:
            self.counters.add("ros2:errors")
            log.exception("ROS 2 publication failed")

    def tee(self, publishers: dict) -> dict:
        """The service's msgpack publishers, each also publishing on ROS 2."""
        return {src: TeePublisher(p, self) for src, p in publishers.items()}

    def close(self) -> None:
        self.node.close()


class TeePublisher:
    """A common/runtime Publisher of Odometry that also hands every message it sends to Ros2Outputs
    (put() and publish(): a message that fails the schema is counted by the inner publisher and goes
    out on neither)."""

    def __init__(self, inner, outputs: Ros2Outputs) -> None:
        self.inner, self.outputs = inner, outputs

    def put(self, msg: Odometry) -> None:
        self.inner.put(msg)
        self.outputs.publish(msg)

    def publish(self, **fields) -> bool:
        try:
            msg = self.inner.cls(**fields)
        except pydantic.ValidationError:
            return bool(self.inner.publish(**fields))  # counts and logs the drop
        self.inner.put(msg)
        self.outputs.publish(msg)
        return True

    def __getattr__(self, name: str):
        return getattr(self.inner, name)
