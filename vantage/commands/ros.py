"""``vantage ros``: the ROS 2 bridge (docs/ros.md). ROS 2 is optional: rclpy is imported
only when the command runs, and its absence is one line and exit 2."""

from __future__ import annotations

import argparse

from planner.errors import VantageError

from .common import add_client_args, client_settings

__all__ = ["register", "RosNotInstalled"]

INSTALL_HINT = "ROS 2 is not installed: pip install -e '.[ros]'"


class RosNotInstalled(VantageError):
    exit_code = 2


def _xy(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) != 2:
        raise argparse.ArgumentTypeError(f"expected X,Y metres, got {text!r}")
    return values


def register(sub) -> None:
    r = sub.add_parser(
        "ros", help="the ROS 2 bridge: OccupancyGrid, POI and pose in; Path, state and commands out",
        description="A ROS 2 node (rclpy) between standard ROS 2 topics and a running mission service "
        "(docs/ros.md): nav_msgs/OccupancyGrid, geometry_msgs/PointStamped and PoseStamped or nav_msgs/Odometry "
        "in; nav_msgs/Path, PoseStamped and diagnostic_msgs/DiagnosticArray out; commands as std_srvs/Trigger "
        "services. Every option is also a ROS parameter of the same name (with _ for -), settable after "
        "--ros-args. Runs until interrupted.")
    add_client_args(r)
    r.add_argument("--node-name", default="vantage", help="the ROS node name (default vantage)")
    for name, default, what in (
            ("map-topic", "/map", "nav_msgs/OccupancyGrid in, TRANSIENT_LOCAL"),
            ("poi-topic", "/vantage/poi", "geometry_msgs/PointStamped in"),
            ("poi-pose-topic", "/vantage/poi_pose", "geometry_msgs/PoseStamped in: a POI with its facing"),
            ("pose-topic", "/vantage/pose", "geometry_msgs/PoseStamped in: external localisation"),
            ("odom-topic", "/vantage/odom", "nav_msgs/Odometry in: external localisation"),
            ("rewards-topic", "/vantage/rewards", "nav_msgs/OccupancyGrid in: rewards 0..100, TRANSIENT_LOCAL"),
            ("plan-topic", "/vantage/plan", "nav_msgs/Path out, TRANSIENT_LOCAL"),
            ("viewpoint-topic", "/vantage/viewpoint", "geometry_msgs/PoseStamped out, TRANSIENT_LOCAL"),
            ("flown-topic", "/vantage/flown", "nav_msgs/Path out, TRANSIENT_LOCAL"),
            ("vehicle-pose-topic", "/vantage/vehicle_pose", "geometry_msgs/PoseStamped out"),
            ("diagnostics-topic", "/diagnostics", "diagnostic_msgs/DiagnosticArray out"),
            ("map-frame", "map", "the frame every message must be in")):
        r.add_argument(f"--{name}", default=default, help=f"{what} (default {default})")
    r.add_argument("--occupied-threshold", type=int, default=65, metavar="V",
                   help="a cell of value >= V is blocked (default 65, map_server's 0.65)")
    r.add_argument("--free-threshold", type=int, default=25, metavar="V",
                   help="a cell of value <= V is free (default 25, map_server's 0.25)")
    r.add_argument("--unknown-free", action="store_true",
                   help="treat unknown cells (-1, and values between the thresholds) as free (default: blocked)")
    r.add_argument("--altitude", type=float, default=1.5, metavar="M", help="flight altitude, metres (default 1.5)")
    r.add_argument("--connectivity", type=int, choices=(4, 8), default=8, help="moves between cells (default 8)")
    r.add_argument("--start", type=_xy, metavar="X,Y",
                   help="the vehicle's home in the map frame, metres (default: the service's, docs/protocol.md)")
    r.add_argument("--tether-length", type=float, default=0.0, metavar="M",
                   help="the tether's maximum length, metres, anchored at the start (default: no tether)")
    r.add_argument("--reward-scale", type=float, default=1.0, help="reward of a reward-grid value of 100 (default 1)")
    r.add_argument("--ros-args", dest="ros_args", nargs=argparse.REMAINDER, default=[], metavar="ARG",
                   help="last: rclpy's own arguments (-p NAME:=VALUE sets a parameter, -r FROM:=TO remaps)")
    r.set_defaults(func=_ros)


def _ros(args) -> int:
    from mission import ros_bridge

    try:
        ros_bridge.require_ros()
    except ImportError:
        raise RosNotInstalled(INSTALL_HINT) from None
    connect, prefix, security = client_settings(args)
    options = ros_bridge.BridgeOptions(
        node_name=args.node_name, map_topic=args.map_topic, poi_topic=args.poi_topic,
        poi_pose_topic=args.poi_pose_topic, pose_topic=args.pose_topic, odom_topic=args.odom_topic,
        rewards_topic=args.rewards_topic, plan_topic=args.plan_topic, viewpoint_topic=args.viewpoint_topic,
        flown_topic=args.flown_topic, vehicle_pose_topic=args.vehicle_pose_topic,
        diagnostics_topic=args.diagnostics_topic, map_frame=args.map_frame,
        occupied_threshold=args.occupied_threshold, free_threshold=args.free_threshold,
        unknown_blocked=not args.unknown_free, altitude=args.altitude, connectivity=args.connectivity,
        start=list(args.start or []), tether_length=args.tether_length, reward_scale=args.reward_scale)
    ros_args = ["--ros-args", *args.ros_args] if args.ros_args else []
    from mission.client import MissionClient

    with MissionClient(prefix, connect, security=security, name="ros", collect=False) as client:
        print(f"vantage ros: bridging to {', '.join(connect)}, prefix {prefix}, as {client.identity}"
              f"{' (authenticated)' if client.authenticated else ''}", flush=True)
        return ros_bridge.run(client, options, ros_args)
