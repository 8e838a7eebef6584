"""The ROS 2 bridge (``vantage ros``): standard ROS 2 topics in, the mission protocol over
Zenoh out, and the service's plans, state and flight back as standard ROS 2 messages
(docs/ros.md).

A client of the protocol like the console: it opens its Zenoh session through
:class:`mission.client.MissionClient` (made by the caller, so the command line's connection
options reach it) and sends every command with :meth:`MissionClient.command`.

Two halves:

* Pure conversions on plain data, in pairs (``*_from_ros`` / ``*_to_ros``), usable and
  tested without ROS installed: :class:`Grid` (an OccupancyGrid's fields) <-> ``vantage.map/1``
  and ``vantage.rewards/1``, points and poses <-> ``vantage.poi/1`` and ``vantage.pose/1``,
  ``vantage.plan/2`` -> the poses of a ``nav_msgs/Path``, ``vantage.state/2`` -> the key/values
  of a ``diagnostic_msgs/DiagnosticStatus``.
* :class:`RosBridge`, the rclpy node, and :func:`run`. This module is the only one that
  imports rclpy (tests/test_architecture.py), and only inside functions, so importing it
  needs no ROS.

Frames: the ROS map frame (ENU, REP 103/105) is Vantage's map ENU frame, axis for axis, metre
for metre. A ROS grid's ``data[y * width + x]`` is Vantage's cell ``[x][y]``; the ROS origin
is the lower-left *corner* of cell (0, 0), Vantage's origin its *centre*, half a cell apart.
"""

from __future__ import annotations

import contextlib
import json
import math
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from planner.errors import VantageError
from planner.scene import DEFAULT_ALTITUDE, DEFAULT_MAX_CELLS, encode_occupancy

from . import protocol as P

__all__ = [
    "RosInputRefused", "Grid", "MapSettings", "BridgeOptions",
    "yaw_to_quaternion", "quaternion_to_rpy",
    "blocked_from_ros", "blocked_to_ros", "map_from_ros", "map_to_ros", "rewards_from_ros", "rewards_to_ros",
    "poi_from_ros", "poi_to_ros", "pose_from_ros", "pose_to_ros", "path_from_plan", "plan_points_from_path",
    "diagnostic_values", "require_ros", "RosBridge", "run",
]

#: map_server's ``occupied_thresh`` 0.65 and ``free_thresh`` 0.25, as OccupancyGrid values.
OCCUPIED_THRESHOLD = 65
FREE_THRESHOLD = 25
#: How close to 0 an origin's yaw (and roll, pitch) must be, radians.
ANGLE_TOLERANCE = 1e-6


class RosInputRefused(VantageError):
    """A ROS message the bridge will not pass on: ``field`` names the message field
    (``info.origin.orientation``), ``message`` says what is wrong and quotes the value."""

    exit_code = 2

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


# -- plain data ---------------------------------------------------------------------------------


@dataclass
class Grid:
    """The fields of a ``nav_msgs/OccupancyGrid`` as plain data.

    ``origin`` is ``info.origin.position`` (x, y, z metres: the lower-left corner of cell
    (0, 0)), ``orientation`` ``info.origin.orientation`` (x, y, z, w), ``data`` row-major,
    ``data[y * width + x]``, values 0..100 or -1 (unknown).
    """

    width: int
    height: int
    resolution: float
    data: object  # a sequence of ints, bytes or an int8 array
    origin: tuple = (0.0, 0.0, 0.0)
    orientation: tuple = (0.0, 0.0, 0.0, 1.0)
    frame: str = "map"


@dataclass
class MapSettings:
    """What the bridge adds to a grid to make a ``vantage.map/1`` message, and how it reads
    the cells."""

    frame: str = "map"
    occupied: int = OCCUPIED_THRESHOLD
    free: int = FREE_THRESHOLD
    unknown_blocked: bool = True
    altitude: float = DEFAULT_ALTITUDE
    connectivity: int = 8
    start: tuple | None = None  # (x, y) map metres: the vehicle's home; None: the service's default
    tether_length: float = 0.0  # metres; 0: no tether in the map
    max_cells: int = DEFAULT_MAX_CELLS
    max_bytes: int = P.DEFAULT_MAX_BYTES["map"]
    name: str = "ros"


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """A rotation of ``yaw`` radians about z (from East, counter-clockwise) as (x, y, z, w)."""
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


def quaternion_to_rpy(q) -> tuple[float, float, float]:
    """(roll, pitch, yaw) radians of a quaternion (x, y, z, w); it need not be normalised."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if n == 0 or not math.isfinite(n):
        raise RosInputRefused("orientation", f"is not a rotation: {[x, y, z, w]}")
    x, y, z, w = x / n, y / n, z / n, w / n
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def _check_frame(field_name: str, frame: str, expected: str) -> None:
    if frame != expected:
        raise RosInputRefused(field_name, f"frame {frame!r} is not the map frame {expected!r} (no tf lookups: "
                              "publish in the map frame)")


def _finite(field_name: str, values) -> list[float]:
    out = [float(v) for v in values]
    if not all(math.isfinite(v) for v in out):
        raise RosInputRefused(field_name, f"must be finite, got {out}")
    return out


def _grid_values(grid: Grid, settings: MapSettings) -> np.ndarray:
    """The grid's values as an int array of shape (width, height), indexed [x][y], after
    the frame, geometry and size checks."""
    _check_frame("header.frame_id", grid.frame, settings.frame)
    w, h = int(grid.width), int(grid.height)
    if w < 1 or h < 1:
        raise RosInputRefused("info.width", f"an empty grid ({w} x {h} cells)")
    if w * h > settings.max_cells:
        raise RosInputRefused("info.width", f"{w} x {h} = {w * h} cells exceed the limit of {settings.max_cells}")
    res = float(grid.resolution)
    if not math.isfinite(res) or res <= 0:
        raise RosInputRefused("info.resolution", f"must be a positive number of metres, got {grid.resolution!r}")
    roll, pitch, yaw = quaternion_to_rpy(grid.orientation)
    if max(abs(roll), abs(pitch), abs(yaw)) > ANGLE_TOLERANCE:
        raise RosInputRefused("info.origin.orientation", f"the grid is rotated (roll {roll:.6g}, pitch {pitch:.6g}, "
                              f"yaw {yaw:.6g} rad); Vantage needs a grid aligned with the map frame's axes")
    ox, oy, oz = _finite("info.origin.position", grid.origin)
    if oz != 0:
        raise RosInputRefused("info.origin.position.z", f"must be 0 (a 2-D map lies in the map frame's z = 0 plane, "
                              f"altitudes are above it), got {oz!r}")
    data = grid.data
    values = np.frombuffer(data, dtype=np.int8) if isinstance(data, (bytes, bytearray)) else np.asarray(data)
    if values.ndim != 1 or values.size != w * h:
        raise RosInputRefused("data", f"has {values.size} values; width x height is {w} x {h} = {w * h}")
    values = values.astype(np.int16)
    bad = (values < -1) | (values > 100)
    if bad.any():
        k = int(np.argmax(bad))
        raise RosInputRefused(f"data[{k}]", f"{int(values[k])} is not an occupancy (0..100, or -1 unknown)")
    return values.reshape(h, w).T  # data[y * w + x] -> [x][y]


def blocked_from_ros(values, settings: MapSettings) -> np.ndarray:
    """Blocked cells (bool, [x][y]) of grid values indexed [x][y]: occupied at or above
    ``settings.occupied``, free at or below ``settings.free``; unknown (-1) and the values
    between the two thresholds are blocked when ``settings.unknown_blocked`` (default)."""
    values = np.asarray(values)
    occupied = values >= settings.occupied
    free = (values >= 0) & (values <= settings.free)
    unknown = ~occupied & ~free
    return occupied | (unknown & bool(settings.unknown_blocked))


def blocked_to_ros(blocked) -> list[int]:
    """The ``data`` of an OccupancyGrid (row-major, 100 blocked, 0 free) of blocked cells
    indexed [x][y]: the inverse of :func:`blocked_from_ros`."""
    b = np.asarray(blocked, dtype=bool)
    return [int(v) for v in np.where(b.T, 100, 0).ravel()]


def _cell_of(grid: Grid, point, field_name: str) -> list[int]:
    res = float(grid.resolution)
    cell = [int(math.floor((float(point[k]) - float(grid.origin[k])) / res)) for k in range(2)]
    if not (0 <= cell[0] < grid.width and 0 <= cell[1] < grid.height):
        raise RosInputRefused(field_name, f"{list(point)} m lies outside the grid (cell {cell} of "
                              f"{grid.width} x {grid.height})")
    return cell


def map_from_ros(grid: Grid, settings: MapSettings | None = None) -> dict:
    """An OccupancyGrid's fields as a ``vantage.map/1`` message, checked as the service
    will check it.

    Raises
    ------
    RosInputRefused
        Another frame than ``settings.frame``; a rotated origin (yaw, roll or pitch not 0) or
        one off the z = 0 plane; more cells than ``settings.max_cells`` or a message longer
        than ``settings.max_bytes``; every cell unknown; no free cell; anything else the
        service would refuse (named by the protocol's field).
    """
    s = settings or MapSettings()
    values = _grid_values(grid, s)
    if (values == -1).all():
        raise RosInputRefused("data", f"every one of the {values.size} cells is unknown (-1): nothing to plan on yet")
    blocked = blocked_from_ros(values, s)
    if blocked.all():
        raise RosInputRefused("data", f"no free cell (free: value <= {s.free}"
                              f"{'' if s.unknown_blocked else ' or unknown'}); nothing to plan on")
    res = float(grid.resolution)
    fields = {
        "name": s.name,
        "resolution": res,
        "origin": [float(grid.origin[0]) + res / 2, float(grid.origin[1]) + res / 2],
        "occupancy": encode_occupancy(blocked),
        "connectivity": int(s.connectivity),
        "altitude": float(s.altitude),
    }
    if s.start is not None:
        cell = _cell_of(grid, s.start, "start")
        if blocked[tuple(cell)]:
            raise RosInputRefused("start", f"the vehicle's home {list(s.start)} m is in cell {cell}, which is blocked")
        fields["start"] = cell
    if s.tether_length > 0:
        fields["tether"] = {"max_length": float(s.tether_length)}
    msg = P.map_to_payload(fields, binary=blocked.size > P.BINARY_CELLS)
    raw = P.encode(msg)
    if len(raw) > s.max_bytes:
        raise RosInputRefused("data", f"the map message would be {len(raw)} bytes, over the limit of {s.max_bytes}")
    try:
        P.map_from_payload(P.decode_input("map", raw, s.max_bytes), max_cells=s.max_cells)
    except P.ProtocolError as e:
        raise RosInputRefused(e.field, f"{e.reason}: {e.message}") from None
    return msg


def map_to_ros(msg: dict, frame: str = "map") -> Grid:
    """A ``vantage.map/1`` message (2-D) as OccupancyGrid fields, 100 blocked and 0 free:
    the inverse of :func:`map_from_ros`."""
    fields = P.map_from_payload(msg)
    from planner.scene import decode_occupancy

    blocked = decode_occupancy(fields["occupancy"])
    if blocked.ndim != 2:
        raise RosInputRefused("occupancy", f"an OccupancyGrid is 2-D; this map is {blocked.ndim}-D")
    res = float(fields["resolution"])
    origin = fields.get("origin", [0.0, 0.0])
    return Grid(width=blocked.shape[0], height=blocked.shape[1], resolution=res, data=blocked_to_ros(blocked),
                origin=(float(origin[0]) - res / 2, float(origin[1]) - res / 2, 0.0), frame=frame)


def rewards_from_ros(grid: Grid, map_grid: Grid, settings: MapSettings | None = None, scale: float = 1.0) -> dict:
    """A reward grid (an OccupancyGrid on the map's cells: 0..100, -1 none) as a
    ``vantage.rewards/1`` message, each value ``value / 100 * scale``; -1 is 0."""
    s = settings or MapSettings()
    if not (math.isfinite(scale) and 0 < scale <= P.MAX_REWARD):
        raise RosInputRefused("reward_scale", f"must be in (0, {P.MAX_REWARD:g}], got {scale!r}")
    values = _grid_values(grid, s)
    same = (grid.width == map_grid.width and grid.height == map_grid.height
            and math.isclose(grid.resolution, map_grid.resolution, rel_tol=1e-9)
            and all(math.isclose(float(a), float(b), abs_tol=1e-9)
                    for a, b in zip(grid.origin[:2], map_grid.origin[:2])))
    if not same:
        raise RosInputRefused("info", f"the reward grid ({grid.width} x {grid.height} at {grid.resolution} m from "
                              f"{list(grid.origin[:2])}) is not on the map's cells ({map_grid.width} x "
                              f"{map_grid.height} at {map_grid.resolution} m from {list(map_grid.origin[:2])})")
    rewards = np.where(values < 0, 0.0, values / 100.0 * scale)
    return P.rewards_to_payload(rewards, binary=rewards.size > P.BINARY_CELLS)


def rewards_to_ros(msg: dict, map_grid: Grid, scale: float = 1.0) -> Grid:
    """A ``vantage.rewards/1`` message as a reward grid on the map's cells (values
    ``round(100 * reward / scale)``, clipped to 0..100): the inverse of :func:`rewards_from_ros`."""
    values = P.rewards_from_payload(msg)
    data = np.clip(np.rint(values / scale * 100.0), 0, 100).astype(int)
    return Grid(width=map_grid.width, height=map_grid.height, resolution=map_grid.resolution,
                data=[int(v) for v in data.T.ravel()], origin=tuple(map_grid.origin), frame=map_grid.frame)


def poi_from_ros(frame: str, position, orientation=None, *, expected_frame: str = "map") -> dict:
    """A ``geometry_msgs/PointStamped`` (``orientation`` None) or ``PoseStamped`` as a
    ``vantage.poi/1`` message; a pose's yaw is the POI's facing."""
    _check_frame("header.frame_id", frame, expected_frame)
    x, y, z = _finite("point", position)
    msg = {"format": P.format_of("poi"), "position": [x, y]}
    if orientation is not None:
        _, _, yaw = quaternion_to_rpy(orientation)
        msg["facing"] = [math.cos(yaw), math.sin(yaw)]
    P.poi_from_payload(msg)
    return msg


def poi_to_ros(msg: dict) -> tuple[tuple, tuple | None]:
    """``(position (x, y, z), orientation or None)`` of a ``vantage.poi/1`` message: the
    inverse of :func:`poi_from_ros`."""
    poi = P.poi_from_payload(msg)
    pos = tuple(poi.position) + (0.0,) * (3 - len(poi.position))
    if poi.facing is None:
        return pos, None
    return pos, yaw_to_quaternion(math.atan2(poi.facing[1], poi.facing[0]))


def pose_from_ros(frame: str, position, orientation, stamp: float | None = None, *,
                  expected_frame: str = "map") -> dict:
    """A ``PoseStamped`` (or an ``Odometry``'s pose) as a ``vantage.pose/1`` message;
    ``stamp`` (seconds, when not 0) becomes ``time``."""
    _check_frame("header.frame_id", frame, expected_frame)
    pos = _finite("pose.position", position)
    _, _, yaw = quaternion_to_rpy(orientation)
    msg = P.pose_to_payload(pos, yaw=yaw, time=stamp if stamp else None)
    P.pose_from_payload(msg)
    return msg


def pose_to_ros(msg: dict) -> tuple[tuple, tuple, float | None]:
    """``(position, orientation, stamp)`` of a ``vantage.pose/1`` message: the inverse of
    :func:`pose_from_ros`."""
    pos = P.pose_from_payload(msg)
    return pos, yaw_to_quaternion(float(msg.get("yaw", 0.0))), msg.get("time")


def path_from_plan(plan: dict, altitude: float = DEFAULT_ALTITUDE, poi=None) -> list[tuple]:
    """The poses of a ``nav_msgs/Path`` for a ``vantage.plan/2`` message: one
    ``(x, y, z, qx, qy, qz, qw)`` per waypoint, at the cell centres (map metres), a 2-D plan
    at ``altitude``; each facing the next waypoint, the last facing ``poi`` (x, y) when
    given (else as the one before)."""
    points = [[float(v) for v in p] for p in plan["points"]]
    points = [p if len(p) == 3 else p + [float(altitude)] for p in points]
    yaws = []
    for k, p in enumerate(points):
        if k + 1 < len(points):
            q = points[k + 1]
            yaws.append(math.atan2(q[1] - p[1], q[0] - p[0]))
        elif poi is not None and (poi[0] != p[0] or poi[1] != p[1]):
            yaws.append(math.atan2(poi[1] - p[1], poi[0] - p[0]))
        else:
            yaws.append(yaws[-1] if yaws else 0.0)
    return [tuple(p) + yaw_to_quaternion(y) for p, y in zip(points, yaws)]


def plan_points_from_path(poses, ndim: int = 2) -> list[list[float]]:
    """The waypoints (``points`` of the plan, 2-D by default) of Path poses: the inverse
    of :func:`path_from_plan` for the positions."""
    return [[float(v) for v in p[:ndim]] for p in poses]


def diagnostic_values(state: dict, plan: dict | None) -> tuple[int, str, list[tuple[str, str]]]:
    """``(level, message, [(key, value)])`` of a ``diagnostic_msgs/DiagnosticStatus`` for
    a ``vantage.state/2`` message and the current plan: the state, the plan ids, utility,
    reward, risk and each risk element's contribution (``risk.<element>``; its raw measure
    as ``risk.<element>.measure``), the vehicle's
    link and battery. Level 0 OK, 1 WARN (holding, or no vehicle link), 2 ERROR (failed)."""
    name = state["state"]
    vehicle = state.get("vehicle") or {}
    level = 2 if name == "failed" else 1 if name == "holding" or (vehicle and not vehicle.get("link_alive")) else 0
    message = name + (f": {state['reason']}" if state.get("reason") else "")
    values = [("state", name), ("reason", state.get("reason", "")), ("plan_id", state.get("plan_id") or ""),
              ("pending_plan_id", state.get("pending_plan_id") or ""),
              ("scene_revision", state.get("scene_revision") or "")]
    if state.get("progress"):
        values.append(("progress", f"{state['progress'][0]}/{state['progress'][1]}"))
    if plan is not None:
        values += [("plan", plan["id"]), ("plan_state", plan["state"]), ("utility", f"{plan['utility']:.6g}"),
                   ("reward", f"{plan['reward']:.6g}"), ("risk", f"{plan['risk']:.6g}")]
        for row in plan.get("risk_breakdown", []):
            element = row.get("element", row.get("name"))
            values.append((f"risk.{element}", f"{float(row.get('contribution', 0.0)):.6g}"))
            if "value" in row:
                values.append((f"risk.{element}.measure", f"{float(row['value']):.6g} {row.get('unit', '')}".strip()))
            if row.get("note"):
                values.append((f"risk.{element}.note", str(row["note"])))
    if vehicle:
        values += [("link_alive", str(bool(vehicle.get("link_alive")))), ("armed", str(bool(vehicle.get("armed")))),
                   ("in_air", str(bool(vehicle.get("in_air")))), ("mode", str(vehicle.get("mode", "")))]
        if vehicle.get("battery") is not None:
            values.append(("battery", f"{float(vehicle['battery']):.3f}"))
    rejected = state.get("rejected") or {}
    if any(rejected.values()):
        values.append(("rejected", json.dumps(rejected, sort_keys=True)))
    return level, message, values


# -- the node -----------------------------------------------------------------------------------


@dataclass
class BridgeOptions:
    """Every topic, frame and setting of the bridge (each also a ROS parameter of the same
    name; docs/ros.md)."""

    node_name: str = "vantage"
    map_topic: str = "/map"
    poi_topic: str = "/vantage/poi"
    poi_pose_topic: str = "/vantage/poi_pose"
    pose_topic: str = "/vantage/pose"
    odom_topic: str = "/vantage/odom"
    rewards_topic: str = "/vantage/rewards"
    plan_topic: str = "/vantage/plan"
    viewpoint_topic: str = "/vantage/viewpoint"
    flown_topic: str = "/vantage/flown"
    vehicle_pose_topic: str = "/vantage/vehicle_pose"
    diagnostics_topic: str = "/diagnostics"
    map_frame: str = "map"
    occupied_threshold: int = OCCUPIED_THRESHOLD
    free_threshold: int = FREE_THRESHOLD
    unknown_blocked: bool = True
    altitude: float = DEFAULT_ALTITUDE
    connectivity: int = 8
    start: list = field(default_factory=list)  # [x, y] map metres, or empty
    tether_length: float = 0.0
    reward_scale: float = 1.0
    max_cells: int = DEFAULT_MAX_CELLS
    pose_rate: float = 10.0  # Hz, at most, to the service

    def map_settings(self) -> MapSettings:
        return MapSettings(frame=self.map_frame, occupied=self.occupied_threshold, free=self.free_threshold,
                           unknown_blocked=self.unknown_blocked, altitude=self.altitude,
                           connectivity=self.connectivity, start=tuple(self.start) if self.start else None,
                           tether_length=self.tether_length, max_cells=self.max_cells)


#: Commands offered as ``std_srvs/Trigger`` services (``~/<name>``); ``approve`` and
#: ``reject`` act on the plan the bridge last published as proposed.
TRIGGERS = ("approve", "reject", "hold", "land", "return", "abort", "replan")
#: How long the bridge waits for the service to accept a map before it sends the POI and
#: rewards anyway (Zenoh orders one key's messages, not two: docs/protocol.md).
MAP_SETTLE_S = 5.0


def require_ros() -> None:
    """Import rclpy and the message packages the bridge uses; ImportError when ROS 2 (or
    its middleware, rmw_fastrtps_cpp) is not installed."""
    import diagnostic_msgs.msg  # noqa: F401
    import geometry_msgs.msg  # noqa: F401
    import nav_msgs.msg  # noqa: F401
    import rclpy  # noqa: F401
    import std_srvs.srv  # noqa: F401


def _stamp_seconds(stamp) -> float:
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def grid_from_msg(msg) -> Grid:
    """The :class:`Grid` of a ``nav_msgs/OccupancyGrid``."""
    info = msg.info
    p, q = info.origin.position, info.origin.orientation
    return Grid(width=int(info.width), height=int(info.height), resolution=float(info.resolution),
                data=np.asarray(msg.data, dtype=np.int8), origin=(p.x, p.y, p.z), orientation=(q.x, q.y, q.z, q.w),
                frame=msg.header.frame_id)


def _stamped(msg, frame: str, stamp=None):
    """``msg`` with its header's frame and (when given) stamp set."""
    msg.header.frame_id = frame
    if stamp is not None:
        msg.header.stamp = stamp
    return msg


def grid_to_msg(grid: Grid, stamp=None):
    """A ``nav_msgs/OccupancyGrid`` of a :class:`Grid`."""
    from nav_msgs.msg import OccupancyGrid

    msg = _stamped(OccupancyGrid(), grid.frame, stamp)
    msg.info.width, msg.info.height, msg.info.resolution = int(grid.width), int(grid.height), float(grid.resolution)
    msg.info.origin.position.x, msg.info.origin.position.y, msg.info.origin.position.z = (float(v) for v in grid.origin)
    o = msg.info.origin.orientation
    o.x, o.y, o.z, o.w = (float(v) for v in grid.orientation)
    msg.data = [int(v) for v in np.asarray(grid.data).ravel()]
    return msg


def pose_to_msg(frame: str, pose7, stamp=None):
    """A ``geometry_msgs/PoseStamped`` of ``(x, y, z, qx, qy, qz, qw)``."""
    from geometry_msgs.msg import PoseStamped

    msg = _stamped(PoseStamped(), frame, stamp)
    p, o = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = (float(v) for v in pose7)
    return msg


def path_to_msg(frame: str, poses, stamp=None):
    """A ``nav_msgs/Path`` of ``(x, y, z, qx, qy, qz, qw)`` poses."""
    from nav_msgs.msg import Path

    msg = _stamped(Path(), frame, stamp)
    msg.poses = [pose_to_msg(frame, p, stamp) for p in poses]
    return msg


def poses_from_path_msg(msg) -> list[tuple]:
    return [(p.pose.position.x, p.pose.position.y, p.pose.position.z, p.pose.orientation.x, p.pose.orientation.y,
             p.pose.orientation.z, p.pose.orientation.w) for p in msg.poses]


class RosBridge:
    """The ``vantage`` ROS 2 node: subscriptions turned into protocol inputs, the service's
    outputs turned into ROS messages, commands as ``std_srvs/Trigger`` services.

    Parameters
    ----------
    client : MissionClient
        Opened by the caller (with ``collect=False``); the bridge subscribes on its session
        and sends commands with :meth:`MissionClient.command`. Closed by the caller.
    options : BridgeOptions
        Defaults of the ROS parameters.
    """

    def __init__(self, client, options: BridgeOptions | None = None):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PointStamped, PoseStamped
        from nav_msgs.msg import OccupancyGrid, Odometry, Path
        from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
        from rclpy.node import Node
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_srvs.srv import Trigger

        self.client = client
        opts = options or BridgeOptions()
        self.node = Node(opts.node_name)
        self.log = self.node.get_logger()
        self.options = self._declare_parameters(opts)
        o = self.options
        self.settings = o.map_settings()
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                             reliability=ReliabilityPolicy.RELIABLE)
        self._inputs = MutuallyExclusiveCallbackGroup()
        commands = ReentrantCallbackGroup()
        n = self.node
        n.create_subscription(OccupancyGrid, o.map_topic, self._on_map, latched, callback_group=self._inputs)
        n.create_subscription(OccupancyGrid, o.rewards_topic, self._on_rewards, latched, callback_group=self._inputs)
        n.create_subscription(PointStamped, o.poi_topic, self._on_poi_point, 10, callback_group=self._inputs)
        n.create_subscription(PoseStamped, o.poi_pose_topic, self._on_poi_pose, 10, callback_group=self._inputs)
        n.create_subscription(PoseStamped, o.pose_topic, self._on_pose, 10, callback_group=self._inputs)
        n.create_subscription(Odometry, o.odom_topic, self._on_odom, 10, callback_group=self._inputs)
        self.pub_plan = n.create_publisher(Path, o.plan_topic, latched)
        self.pub_viewpoint = n.create_publisher(PoseStamped, o.viewpoint_topic, latched)
        self.pub_flown = n.create_publisher(Path, o.flown_topic, latched)
        self.pub_vehicle = n.create_publisher(PoseStamped, o.vehicle_pose_topic, 10)
        self.pub_diag = n.create_publisher(DiagnosticArray, o.diagnostics_topic, 10)
        for name in TRIGGERS:
            n.create_service(Trigger, f"~/{name}", self._trigger(name), callback_group=commands)
        n.add_on_set_parameters_callback(self._on_set_parameters)

        # what the bridge last sent, to send again to a service that (re)appears
        self._map_msg: dict | None = None
        self._map_grid: Grid | None = None
        self._poi_msg: dict | None = None
        self._rewards_msg: dict | None = None
        self._map_sent_at: float | None = None  # waiting for the service to take the map
        self._held: dict[str, dict] = {}  # poi/rewards waiting for the map
        self._last_pose = 0.0
        self._last_refusal = ""
        # the service's side
        self._plans: dict[str, dict] = {}
        self._current: str | None = None  # the plan shown on plan_topic
        self._proposed: str | None = None  # the plan approve/reject act on
        self._state: dict | None = None
        self._flown: list[list[float]] = []
        self._last_diag = 0.0
        self._alive = False
        self._from_zenoh: queue.SimpleQueue = queue.SimpleQueue()
        s = client.session
        p = client.prefix
        self._subs = [
            s.declare_subscriber(p + "plan", self._zenoh_handler("plan")),
            s.declare_subscriber(p + "state", self._zenoh_handler("state")),
            s.declare_subscriber(p + "events", self._zenoh_handler("event")),
            s.liveliness().declare_subscriber(p + "alive/service", self._liveliness_handler, history=True),
        ]
        n.create_timer(0.05, self._drain, callback_group=self._inputs)
        self._rclpy = rclpy
        self.log.info(f"bridging ROS 2 <-> {p} (map {o.map_topic}, poi {o.poi_topic}, plan {o.plan_topic})")

    # -- parameters

    def _declare_parameters(self, opts: BridgeOptions) -> BridgeOptions:
        from rcl_interfaces.msg import ParameterDescriptor

        values = {}
        for f in opts.__dataclass_fields__.values():
            if f.name == "node_name":
                continue
            default = getattr(opts, f.name)
            if f.name == "start":  # an empty list has no ROS type: a string "x,y", or ""
                default = ",".join(repr(float(v)) for v in default)
            desc = ParameterDescriptor(read_only=True)
            values[f.name] = self.node.declare_parameter(f.name, default, desc).value
        start = values.pop("start")
        try:
            values["start"] = [float(v) for v in start.split(",")] if start else []
        except ValueError:
            raise RosInputRefused("start", f"must be 'x,y' metres or empty, got {start!r}") from None
        self.node.declare_parameter("approve_plan_id", "", ParameterDescriptor(
            description="set to a plan id to approve that plan; refused (with the service's reason) when stale"))
        return BridgeOptions(node_name=opts.node_name, **values)

    def _on_set_parameters(self, params):
        from rcl_interfaces.msg import SetParametersResult

        for p in params:
            if p.name == "approve_plan_id" and p.value:
                reply = self._command("approve", str(p.value))
                if not reply.get("ok"):
                    return SetParametersResult(successful=False, reason=reply.get("reason", "refused"))
        return SetParametersResult(successful=True)

    # -- commands

    def _command(self, name: str, plan_id: str | None = None) -> dict:
        try:
            reply = self.client.command(name, plan_id)
        except TimeoutError as e:
            reply = {"ok": False, "reason": str(e)}
        self.log.info(f"{name}{' ' + plan_id if plan_id else ''}: "
                      f"{'ok' if reply.get('ok') else 'refused: ' + reply.get('reason', '')}")
        return reply

    def _trigger(self, name: str):
        def handler(request, response):
            plan_id = None
            if name in ("approve", "reject"):
                plan_id = self._proposed
                if plan_id is None:
                    response.success, response.message = False, "no plan awaiting approval has been published"
                    return response
            reply = self._command(name, plan_id)
            response.success = bool(reply.get("ok"))
            what = f"{name} {plan_id}" if plan_id else name
            response.message = f"{what}: {'ok' if response.success else reply.get('reason', 'refused')}" \
                               f" (mission {reply.get('state', '?')})"
            return response

        return handler

    # -- ROS inputs (the inputs group: one at a time, with the drain)

    def _refuse(self, topic: str, error: RosInputRefused) -> None:
        self._last_refusal = f"{topic}: {error}"
        self.log.error(f"refused {topic}: {error}; the scene in force is kept")

    def _on_map(self, msg) -> None:
        grid = grid_from_msg(msg)
        try:
            payload = map_from_ros(grid, self.settings)
        except RosInputRefused as e:
            self._refuse("map", e)
            return
        self._map_msg, self._map_grid = payload, grid
        self._send_map()
        self.log.info(f"map {grid.width} x {grid.height} at {grid.resolution:g} m sent")

    def _send_map(self) -> None:
        self.client.publish("map", self._map_msg)
        self._map_sent_at = time.monotonic()

    def _on_rewards(self, msg) -> None:
        if self._map_grid is None:
            self._refuse("rewards", RosInputRefused("info", "no map yet: a reward grid is read on the map's cells"))
            return
        try:
            payload = rewards_from_ros(grid_from_msg(msg), self._map_grid, self.settings, self.options.reward_scale)
        except RosInputRefused as e:
            self._refuse("rewards", e)
            return
        self._rewards_msg = payload
        self._send_after_map("rewards", payload)

    def _on_poi_point(self, msg) -> None:
        self._on_poi(msg.header.frame_id, (msg.point.x, msg.point.y, msg.point.z), None)

    def _on_poi_pose(self, msg) -> None:
        p, q = msg.pose.position, msg.pose.orientation
        self._on_poi(msg.header.frame_id, (p.x, p.y, p.z), (q.x, q.y, q.z, q.w))

    def _on_poi(self, frame, position, orientation) -> None:
        try:
            payload = poi_from_ros(frame, position, orientation, expected_frame=self.options.map_frame)
        except (RosInputRefused, P.ProtocolError) as e:
            self._refuse("poi", e if isinstance(e, RosInputRefused) else RosInputRefused(e.field, e.message))
            return
        self._poi_msg = payload
        self._send_after_map("poi", payload)

    def _send_after_map(self, topic: str, payload: dict) -> None:
        if self._map_msg is None or self._map_sent_at is not None:
            self._held[topic] = payload  # sent when the service has taken the map
        else:
            self.client.publish(topic, payload)

    def _on_pose(self, msg) -> None:
        p, q = msg.pose.position, msg.pose.orientation
        self._forward_pose(msg.header, (p.x, p.y, p.z), (q.x, q.y, q.z, q.w))

    def _on_odom(self, msg) -> None:
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        self._forward_pose(msg.header, (p.x, p.y, p.z), (q.x, q.y, q.z, q.w))

    def _forward_pose(self, header, position, orientation) -> None:
        now = time.monotonic()
        if self.options.pose_rate > 0 and now - self._last_pose < 1.0 / self.options.pose_rate:
            return
        try:
            payload = pose_from_ros(header.frame_id, position, orientation, _stamp_seconds(header.stamp) or None,
                                    expected_frame=self.options.map_frame)
        except (RosInputRefused, P.ProtocolError) as e:
            self._refuse("pose", e if isinstance(e, RosInputRefused) else RosInputRefused(e.field, e.message))
            return
        self._last_pose = now
        self.client.publish("pose", payload)

    # -- the service's side: Zenoh threads hand over to the drain timer

    def _zenoh_handler(self, kind: str):
        def handler(sample) -> None:
            with contextlib.suppress(ValueError):
                self._from_zenoh.put((kind, json.loads(sample.payload.to_bytes())))

        return handler

    def _liveliness_handler(self, sample) -> None:
        import zenoh

        self._from_zenoh.put(("alive", sample.kind == zenoh.SampleKind.PUT))

    def _drain(self) -> None:
        while True:
            try:
                kind, msg = self._from_zenoh.get_nowait()
            except queue.Empty:
                break
            try:
                getattr(self, f"_on_{kind}_message")(msg)
            except Exception as e:  # a message we cannot show must not stop the bridge
                self.log.error(f"could not handle a {kind} message: {type(e).__name__}: {e}")
        if self._map_sent_at is not None and time.monotonic() - self._map_sent_at > MAP_SETTLE_S:
            self._map_settled()

    def _map_settled(self) -> None:
        self._map_sent_at = None
        for topic in ("rewards", "poi"):
            if topic in self._held:
                self.client.publish(topic, self._held.pop(topic))

    def _on_alive_message(self, up: bool) -> None:
        if up and not self._alive:
            self.log.info("the mission service is up" + (": sending the scene again" if self._map_msg else ""))
            if self._map_msg is not None:
                for topic, msg in (("poi", self._poi_msg), ("rewards", self._rewards_msg)):
                    if msg is not None:
                        self._held[topic] = msg
                self._send_map()
        elif not up and self._alive:
            self.log.warning("the mission service is gone; waiting for it")
        self._alive = up

    def _on_event_message(self, e: dict) -> None:
        kind, data = e.get("kind"), e.get("data") or {}
        took_map = kind == "scene" and "map" in data.get("changed", [])
        if self._map_sent_at is not None and (took_map or (kind == "rejected" and data.get("topic") == "map")):
            self._map_settled()
        if kind == "rejected":
            self.log.warning(f"the service refused {data.get('topic')}: {data.get('reason')}: "
                             f"{data.get('field')}: {data.get('message')}")
        elif kind == "takeoff":
            self._flown = []
            self._publish_flown()
        elif kind == "progress" and isinstance(data.get("position"), list):
            self._flown.append([float(v) for v in data["position"]])
            self._publish_flown()

    def _publish_flown(self) -> None:
        poses = [tuple(p if len(p) == 3 else p + [self.options.altitude]) + (0.0, 0.0, 0.0, 1.0) for p in self._flown]
        self.pub_flown.publish(path_to_msg(self.options.map_frame, poses, self._now()))

    def _on_plan_message(self, plan: dict) -> None:
        pid, st = plan["id"], plan["state"]
        self._plans[pid] = plan
        if st == "proposed":
            self._proposed = pid
        elif self._proposed == pid:
            self._proposed = None
        if st in ("proposed", "approved"):
            self._current = pid
        if pid != self._current:
            return  # an older plan's change: the current one stays on screen
        stamp = self._now()
        frame = self.options.map_frame
        if st in ("proposed", "approved", "flown"):
            poi = self._poi_msg["position"] if self._poi_msg else None
            poses = path_from_plan(plan, self.options.altitude, poi)
            self.pub_plan.publish(path_to_msg(frame, poses, stamp))
            self.pub_viewpoint.publish(pose_to_msg(frame, poses[-1], stamp))
        else:  # rejected, superseded, aborted: nothing to fly
            self.pub_plan.publish(path_to_msg(frame, [], stamp))
        for old in [k for k in self._plans if k not in (self._current, self._proposed)]:
            del self._plans[old]
        if self._state is not None:  # the state may have named this plan before it arrived
            self._publish_diagnostics(self._state, stamp)

    def _on_state_message(self, state: dict) -> None:
        changed = self._state is None or any(state.get(k) != self._state.get(k)
                                             for k in ("state", "plan_id", "pending_plan_id", "reason"))
        self._state = state
        vehicle = state.get("vehicle")
        stamp = self._now()
        if vehicle and vehicle.get("position"):
            pos = [float(v) for v in vehicle["position"]]
            self.pub_vehicle.publish(pose_to_msg(self.options.map_frame,
                                                 tuple(pos) + yaw_to_quaternion(float(vehicle.get("yaw") or 0.0)),
                                                 stamp))
        now = time.monotonic()
        if changed or now - self._last_diag >= 1.0:
            self._last_diag = now
            self._publish_diagnostics(state, stamp)

    def _publish_diagnostics(self, state: dict, stamp) -> None:
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

        plan_id = state.get("pending_plan_id") or state.get("plan_id")
        level, message, values = diagnostic_values(state, self._plans.get(plan_id) if plan_id else None)
        status = DiagnosticStatus(level=bytes([level]), name="vantage: mission", message=message,
                                  hardware_id=self.client.prefix.rstrip("/"),
                                  values=[KeyValue(key=k, value=v) for k, v in values])
        inputs = DiagnosticStatus(level=bytes([1 if self._last_refusal else 0]), name="vantage: ros inputs",
                                  message=self._last_refusal or "ok", hardware_id=self.client.prefix.rstrip("/"),
                                  values=[KeyValue(key="service_alive", value=str(self._alive))])
        arr = DiagnosticArray(status=[status, inputs])
        arr.header.stamp = stamp
        self.pub_diag.publish(arr)

    def _now(self):
        return self.node.get_clock().now().to_msg()

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        self.node.destroy_node()


def run(client, options: BridgeOptions | None = None, ros_args=None, stop: threading.Event | None = None) -> int:
    """Run the bridge until SIGINT/SIGTERM (or ``stop``); ``ros_args`` are rclpy's
    (``--ros-args -p altitude:=2.0``). The caller closes ``client``."""
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor

    rclpy.init(args=["vantage-ros", *(ros_args or [])])
    bridge = None
    try:
        bridge = RosBridge(client, options)
        executor = MultiThreadedExecutor(num_threads=4)
        executor.add_node(bridge.node)
        try:
            while rclpy.ok() and not (stop is not None and stop.is_set()):
                executor.spin_once(timeout_sec=0.2)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        finally:
            executor.shutdown()
    finally:
        if bridge is not None:
            bridge.close()
        if rclpy.ok():
            rclpy.shutdown()
    return 0
