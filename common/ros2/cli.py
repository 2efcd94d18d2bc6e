"""The ROS 2 flags of the commands that talk to a ROS graph (inference, bridge, calibrate, up/demo)."""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass

from odomlearn.common.ros2 import rmw
from odomlearn.common.ros2.node import Layout
from odomlearn.common.wire.keys import ODOM_NAMES


def domain_from_env() -> int:
    """ROS_DOMAIN_ID, as every ROS 2 tool reads it (0 when unset or empty)."""
    raw = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if not raw:
        return 0
    try:
        value = int(raw)
    except ValueError:
        raise SystemExit(f"error: ROS_DOMAIN_ID={raw!r} is not a number") from None
    if not 0 <= value <= 232:
        raise SystemExit(f"error: ROS_DOMAIN_ID={value} is outside 0–232")
    return value


def distro_from_env() -> str:
    """ROS_DISTRO (what sourcing a ROS 2 installation sets), else jazzy; one rmw_zenoh has, or exit."""
    raw = os.environ.get("ROS_DISTRO", "").strip().lower()
    if not raw:
        return rmw.DEFAULT_DISTRO
    if raw not in rmw.DISTRO_HASH_RULES:
        raise SystemExit(
            f"error: ROS_DISTRO={raw!r} is not a ROS 2 distribution rmw_zenoh is released for "
            f"({', '.join(rmw.DISTROS)}): pass --ros-distro"
        )
    return raw


def _env_flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in ("1", "true", "yes", "on")


def default_tf_source() -> str:
    """The fused odometry when it exists, else the corrected one."""
    return "fused" if "fused" in ODOM_NAMES else "model"


def add_domain_arg(g) -> None:
    g.add_argument(
        "--ros-domain-id",
        type=int,
        default=None,
        metavar="N",
        help="ROS 2 domain (default: env ROS_DOMAIN_ID, else 0)",
    )
    add_distro_arg(g)


def add_distro_arg(g) -> None:
    g.add_argument(
        "--ros-distro",
        choices=rmw.DISTROS,
        default=None,
        help="the ROS 2 distribution of the other nodes: humble writes TypeHashNotSupported where jazzy and "
        "later write RIHS01 type hashes, in data keys and graph tokens (default: env ROS_DISTRO, else jazzy)",
    )


def add_ros2_output_args(p: argparse.ArgumentParser, default_on: bool = False) -> None:
    g = p.add_argument_group("ROS 2 outputs (rmw_zenoh)")
    g.add_argument(
        "--ros2",
        action=argparse.BooleanOptionalAction,
        default=default_on or _env_flag("ODOMLEARN_ROS2"),
        help="also publish every odometry source as nav_msgs/msg/Odometry on /<robot>/odom/<name> "
        "over rmw_zenoh (env ODOMLEARN_ROS2=1)",
    )
    add_domain_arg(g)
    g.add_argument("--ros2-tf", action="store_true", help="also broadcast odom → base_link on /tf")
    g.add_argument(
        "--ros2-tf-source",
        choices=tuple(ODOM_NAMES),
        default=default_tf_source(),
        help="the odometry source /tf follows",
    )


def add_ros2_input_args(g) -> None:
    add_domain_arg(g)
    g.add_argument(
        "--ros2-layout",
        choices=("rmw_zenoh", "ros2dds"),
        default="rmw_zenoh",
        help="rmw_zenoh: ROS 2 nodes on rmw_zenoh_cpp; ros2dds: a DDS robot behind zenoh-bridge-ros2dds",
    )
    g.add_argument(
        "--ros2dds-namespace",
        default="/",
        metavar="NS",
        help="--ros2-layout ros2dds: the bridge's namespace setting",
    )


def check_robot_name(robot: str) -> None:
    """The robot name becomes a ROS 2 topic namespace (/<robot>/odom/...): letters, digits and _."""
    from odomlearn.common.ros2.outputs import odom_topic
    from odomlearn.common.wire.keys import ODOM_SOURCES

    try:
        odom_topic(robot, ODOM_SOURCES[0])
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None


def domain(args: argparse.Namespace) -> int:
    return domain_from_env() if getattr(args, "ros_domain_id", None) is None else int(args.ros_domain_id)


def distro(args: argparse.Namespace) -> str:
    return distro_from_env() if getattr(args, "ros_distro", None) is None else str(args.ros_distro)


def layout(args: argparse.Namespace) -> Layout:
    try:
        return Layout(args.ros2_layout, domain(args), args.ros2dds_namespace, distro(args))
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from None


@dataclass(frozen=True)
class Ros2Options:
    """What a service publishes on ROS 2: the domain, the /tf source (None: no /tf), the distribution."""

    domain: int = 0
    tf_source: str | None = None
    distro: str = rmw.DEFAULT_DISTRO

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> Ros2Options | None:
        """None without --ros2; exits with one line when the robot name is no ROS 2 name."""
        if not args.ros2:
            return None
        check_robot_name(args.robot)
        return cls(domain(args), args.ros2_tf_source if args.ros2_tf else None, distro(args))

    def outputs(self, session, robot: str, counters=None):
        from odomlearn.common.ros2.outputs import Ros2Outputs

        return Ros2Outputs(session, robot, self.domain, self.tf_source, counters=counters, distro=self.distro)
