"""The Zenoh key layout and the QoS of each key: the wiring of the whole system, in one place.

<prefix>/<robot>/sensors/fused      FusedSample, 25 Hz (sensor bridge → trainer, inference, metrics)
<prefix>/<robot>/model/weights      WeightSnapshot (trainer → inference); the trainer answers `get` too
<prefix>/<robot>/odom/corrected     Odometry from the model (the gyro-wheel fallback before the first snapshot)
<prefix>/<robot>/odom/wheel         Odometry, raw wheel baseline
<prefix>/<robot>/odom/ekf           Odometry, EKF baseline
<prefix>/<robot>/odom/fused         Odometry, VIO while healthy, the learned odometry through outages
<prefix>/<robot>/metrics/se         MetricsReport, 1 Hz
<prefix>/<robot>/alive/<service>    liveliness tokens
<prefix>/<robot>/alive/streams/<id> liveliness token of the bridge publishing FusedSample stream <id>
<prefix>/<robot>/status/<service>   queryable: the service's counters (msgpack map)
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import TypedDict

import zenoh

DEFAULT_PREFIX = "odomlearn"
DEFAULT_ROBOT = "jackal"
# The odometry sources, in display order: source name (Odometry.source, MetricsReport keys) → the
# last chunk of its key and its name in tables and ROS topics. The one list of sources.
ODOM_NAMES = {"model": "corrected", "wheel": "wheel", "ekf": "ekf", "fused": "fused"}
ODOM_SOURCES = tuple(ODOM_NAMES)
# One chunk of a key expression: no '/', no wildcard or special characters, not starting with '@'.
_CHUNK = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")


def check_chunk(name: str, what: str = "name") -> str:
    if not _CHUNK.match(name or ""):
        raise ValueError(f"{what} {name!r} is not a valid key chunk (letters, digits, _ . -; no / * $ ? # @)")
    return name


@dataclass(frozen=True)
class Keys:
    robot: str = DEFAULT_ROBOT
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        for chunk in self.prefix.split("/"):
            check_chunk(chunk, "prefix chunk")
        check_chunk(self.robot, "robot")

    @property
    def base(self) -> str:
        return f"{self.prefix}/{self.robot}"

    @property
    def fused(self) -> str:
        return f"{self.base}/sensors/fused"

    @property
    def weights(self) -> str:
        return f"{self.base}/model/weights"

    def odom(self, source: str) -> str:
        return f"{self.base}/odom/{ODOM_NAMES[source]}"

    @property
    def corrected(self) -> str:
        return self.odom("model")

    @property
    def metrics(self) -> str:
        return f"{self.base}/metrics/se"

    def alive(self, service: str = "*") -> str:
        return f"{self.base}/alive/{service}"

    def stream_alive(self, stream: int | str = "*") -> str:
        """The liveliness token of the publisher of one FusedSample stream: a subscriber admits a new
        stream only while its token exists and the old stream's token is gone (runtime/node.py)."""
        return f"{self.base}/alive/streams/{stream}"

    def status(self, service: str = "*") -> str:
        """Queryable: a service's counters (accepted, rejected by reason, ...) as a msgpack map."""
        return f"{self.base}/status/{service}"


# QoS per message kind. BLOCK everywhere data must not be lost: DROP silently loses fragmented
# (large) messages even without congestion, and the trainer and metrics need every sample.
class Qos(TypedDict):
    """Keyword arguments of Session.declare_publisher for one message kind."""

    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority


QOS: dict[str, Qos] = {
    "FusedSample": Qos(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA_HIGH),
    "WeightSnapshot": Qos(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA),
    "Odometry": Qos(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA_HIGH),
    "MetricsReport": Qos(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA_LOW),
}
