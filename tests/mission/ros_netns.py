"""ROS 2 scenarios run inside a private network namespace with only loopback, so DDS
discovery (multicast on every interface) never leaves the machine (docs/ros.md, "Tests").

:func:`run_in_netns` (called by a pytest test) starts ``python -m tests.mission.ros_netns
NAME DIR`` under ``unshare -n`` after bringing ``lo`` up with multicast; the scenario runs
there in full: ``vantage sim``, ``vantage serve``, ``vantage ros`` as processes, and a test
rclpy peer plus a :class:`MissionClient` in this process. A failed assertion is a non-zero
exit with its traceback, which the pytest test shows.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
#: A domain id of the tests only (and the discovery kept on this host, in a namespace).
TEST_DOMAIN_ID = "73"

# The asymmetric grid of the tests: 6 x 4 cells of 0.5 m, one blocked cell at x=3, y=1,
# the lower-left corner of cell (0, 0) at (-2.0, 1.5) in the map frame.
W, H, RES, OX, OY = 6, 4, 0.5, -2.0, 1.5
BLOCKED = (3, 1)
#: The vehicle's home: the centre of cell (0, 0).
HOME = (OX + RES / 2, OY + RES / 2)


def netns_problem() -> str | None:
    """Why a private network namespace cannot be made here (None when it can)."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "needs unshare and ip (util-linux, iproute2)"
    if os.geteuid() != 0:
        return "needs root for unshare -n (a private network namespace keeps DDS off the network)"
    probe = subprocess.run(["unshare", "-n", "sh", "-c", "ip link set lo up && ip link set lo multicast on"],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        return f"unshare -n failed: {probe.stderr.strip()}"
    return None


def run_in_netns(name: str, folder: Path, timeout: float) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID=TEST_DOMAIN_ID, PYTHONUNBUFFERED="1")
    inner = f"ip link set lo up && ip link set lo multicast on && exec {sys.executable} -m tests.mission.ros_netns " \
            f"{name} {folder}"
    return subprocess.run(["unshare", "-n", "sh", "-c", inner], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout)


def grid_data(blocked=(BLOCKED,), unknown=()) -> list[int]:
    data = [0] * (W * H)
    for x, y in blocked:
        data[y * W + x] = 100  # ROS: row-major, data[y * width + x]
    for x, y in unknown:
        data[y * W + x] = -1
    return data


def ros_cell(x: float, y: float) -> tuple[int, int]:
    """The ROS grid cell holding map point (x, y): from the lower-left corner, ROS's way."""
    return math.floor((x - OX) / RES), math.floor((y - OY) / RES)


def sim_scene(path: Path) -> None:
    """The same world for the simulated vehicle, written out by hand in Vantage's own
    format (string i holds the cells with x index i; origin at cell (0, 0)'s centre)."""
    rows = ["".join("#" if (i, j) == BLOCKED else "." for j in range(H)) for i in range(W)]
    path.write_text(json.dumps({"format": "vantage.scene/1", "name": "ros-test", "resolution": RES,
                                "origin": [OX + RES / 2, OY + RES / 2], "occupancy": rows, "start": [0, 0]}))


#: The processes of the running scenario: a wait fails at once when one of them died.
_RUNNING: list[Processes] = []


def wait_for(what: str, predicate, timeout: float, interval: float = 0.05):
    deadline = time.monotonic() + timeout
    while True:
        for procs in _RUNNING:
            procs.check()
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


class Processes:
    """Processes of one scenario, their output in files; all stopped on exit."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args: str) -> subprocess.Popen:
        out = open(self.folder / f"{name}.log", "w")  # noqa: SIM115 (closed with the process)
        p = subprocess.Popen([sys.executable, "-m", "vantage", *args], cwd=ROOT, stdin=subprocess.PIPE,
                             stdout=out, stderr=subprocess.STDOUT)
        self.procs[name] = p
        return p

    def stop(self, name: str, sig=signal.SIGTERM) -> int:
        p = self.procs.pop(name)
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        return p.returncode

    def check(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is not None:
                raise AssertionError(f"{name} exited with {p.returncode}: {self.log(name)[-3000:]}")

    def log(self, name: str) -> str:
        return (self.folder / f"{name}.log").read_text()

    def close(self) -> None:
        _RUNNING.remove(self)
        for name in reversed(list(self.procs)):
            self.stop(name)

    def __enter__(self):
        _RUNNING.append(self)
        return self

    def __exit__(self, *exc):
        self.close()


class Peer:
    """A separate rclpy node: the robot's side (map_server, RViz, an operator)."""

    def __init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PointStamped, PoseStamped
        from nav_msgs.msg import OccupancyGrid, Path
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        rclpy.init()
        self.rclpy = rclpy
        self.node = rclpy.create_node("vantage_test_peer")
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL,
                             reliability=ReliabilityPolicy.RELIABLE)
        self.map_pub = self.node.create_publisher(OccupancyGrid, "/map", latched)
        self.poi_pub = self.node.create_publisher(PointStamped, "/vantage/poi", 10)
        self.poi_pose_pub = self.node.create_publisher(PoseStamped, "/vantage/poi_pose", 10)
        self.rewards_pub = self.node.create_publisher(OccupancyGrid, "/vantage/rewards", latched)
        self.lock = threading.Lock()
        self.plans: list = []
        self.flown: list = []
        self.diagnostics: list = []
        self.viewpoints: list = []
        self.vehicle_poses: list = []
        self.node.create_subscription(PoseStamped, "/vantage/viewpoint", self._keep(self.viewpoints), latched)
        self.node.create_subscription(PoseStamped, "/vantage/vehicle_pose", self._keep(self.vehicle_poses), 10)
        self.node.create_subscription(Path, "/vantage/plan", self._keep(self.plans), latched)
        self.node.create_subscription(Path, "/vantage/flown", self._keep(self.flown), latched)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._keep(self.diagnostics), 50)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.running = True
        self.thread.start()

    def _spin(self):
        while self.running:
            self.executor.spin_once(timeout_sec=0.05)

    def _keep(self, target):
        def cb(msg):
            with self.lock:
                target.append(msg)

        return cb

    def publish_grid(self, data, yaw: float = 0.0, frame: str = "map", publisher=None):
        from nav_msgs.msg import OccupancyGrid

        msg = OccupancyGrid()
        msg.header.frame_id = frame
        msg.info.width, msg.info.height, msg.info.resolution = W, H, RES
        msg.info.origin.position.x, msg.info.origin.position.y = OX, OY
        msg.info.origin.orientation.z, msg.info.origin.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
        msg.data = list(data)
        (publisher or self.map_pub).publish(msg)

    def publish_poi(self, x: float, y: float):
        from geometry_msgs.msg import PointStamped

        msg = PointStamped()
        msg.header.frame_id = "map"
        msg.point.x, msg.point.y = x, y
        self.poi_pub.publish(msg)

    def mission(self, name: str = "vantage: mission") -> dict | None:
        """The key/values of the last diagnostics status of that name."""
        with self.lock:
            for arr in reversed(self.diagnostics):
                for s in arr.status:
                    if s.name == name:
                        return {"message": s.message, **{kv.key: kv.value for kv in s.values}}
        return None

    def call(self, client, request, timeout: float = 20.0):
        wait_for(f"the service {client.srv_name}", lambda: client.service_is_ready(), timeout)
        future = client.call_async(request)
        wait_for(f"a reply from {client.srv_name}", future.done, timeout)
        return future.result()

    def close(self):
        self.running = False
        self.thread.join(5)
        self.node.destroy_node()
        self.rclpy.shutdown()


def scene_in_force(client) -> dict:
    """The service's ``scene`` queryable's answer (``{}`` when none came)."""
    replies = [r for r in client.session.get(client.prefix + "scene", timeout=2) if r.ok is not None]
    return json.loads(replies[0].ok.payload.to_bytes()) if replies else {}


def scene_map(client):
    """The map in force at the service, None while it has none."""
    return scene_in_force(client).get("map")


def _poses(path_msg):
    return [(p.pose.position.x, p.pose.position.y, p.pose.position.z, p.pose.orientation.z, p.pose.orientation.w)
            for p in path_msg.poses]


# -- scenarios ----------------------------------------------------------------------------------


def full_flow(folder: Path) -> None:
    """The real stack: sim, serve, vantage ros, and the peer. The map is latched before the
    bridge starts; the plan comes back in free cells from the vehicle's start; a stale id is
    refused; the approval by Trigger flies it and the flown path comes back."""
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from std_srvs.srv import Trigger

    from mission.client import MissionClient
    from vehicle.loopback import sim_pair_urls

    endpoint = "tcp/127.0.0.1:7447"
    vehicle_url, ground_url = sim_pair_urls(vehicle_listens=True)
    scene = folder / "scene.json"
    sim_scene(scene)
    data = grid_data()
    with Processes(folder) as procs:
        procs.start("sim", "sim", str(scene), "--url", vehicle_url, "--speedup", "4")
        procs.start("serve", "serve", "--vehicle-url", ground_url, "--listen", endpoint, "--journal",
                    str(folder / "journal.sqlite"), "--set", "planner.worker=thread", "--set", "vehicle.id=ros",
                    "--set", "vehicle.speed=1.5")
        peer = Peer()
        try:
            peer.publish_grid(data)  # latched, before the bridge exists
            procs.start("ros", "ros", "--connect", endpoint, "--vehicle-id", "ros",
                        f"--start={HOME[0]},{HOME[1]}")
            with MissionClient("vantage/ros/", [endpoint]) as watcher:
                watcher.wait_service(60)
                wait_for("the map at the service", lambda: scene_map(watcher), 60)
                wait_for("the bridge's POI subscription", lambda: peer.poi_pub.get_subscription_count() > 0, 30)
                peer.publish_poi(-1.75, 2.75)  # cell (0, 2): the best views are east, by the blocked cell
                first = wait_for("a proposed plan in the diagnostics", lambda: (peer.mission() or {}).get(
                    "pending_plan_id"), 60)
                plan = wait_for("a non-empty Path", lambda: [p for p in peer.plans if p.poses], 30)[-1]
                poses = _poses(plan)
                assert plan.header.frame_id == "map"
                assert len(poses) >= 2, poses
                for x, y, z, _, _ in poses:
                    cx, cy = ros_cell(x, y)
                    assert 0 <= cx < W and 0 <= cy < H, (x, y)
                    assert data[cy * W + cx] == 0, f"pose ({x}, {y}) lies in ROS cell ({cx}, {cy}), not free"
                    # cell centres, in map coordinates, at the flight altitude
                    assert math.isclose(x, OX + (cx + 0.5) * RES, abs_tol=1e-9), x
                    assert math.isclose(y, OY + (cy + 0.5) * RES, abs_tol=1e-9), y
                    assert math.isclose(z, 1.5), z
                assert math.isclose(poses[0][0], HOME[0]) and math.isclose(poses[0][1], HOME[1]), poses[0]
                # each pose faces the next one, the last one the POI
                for a, b in zip(poses, poses[1:]):
                    assert math.isclose(2 * math.atan2(a[3], a[4]), math.atan2(b[1] - a[1], b[0] - a[0]),
                                        abs_tol=1e-6)
                end = poses[-1]
                assert math.isclose(2 * math.atan2(end[3], end[4]), math.atan2(2.75 - end[1], -1.75 - end[0]),
                                    abs_tol=1e-6)
                view = wait_for("the viewpoint", lambda: peer.viewpoints, 10)[-1].pose.position
                assert (view.x, view.y, view.z) == end[:3]
                mission = wait_for("the plan in the diagnostics", lambda: (peer.mission() or {}).get("utility")
                                   and peer.mission(), 10)
                assert mission["pending_plan_id"] == first == mission["plan"] and "risk.state" in mission, mission
                assert float(mission["utility"]) > 0 and mission["state"] == "awaiting_approval"
                vehicle = wait_for("the vehicle's pose", lambda: peer.vehicle_poses, 10)[-1].pose.position
                assert math.hypot(vehicle.x - HOME[0], vehicle.y - HOME[1]) < 0.2, vehicle

                # a second POI makes a new plan: the first one's id is stale now
                peer.publish_poi(-1.25, 1.75)  # cell (1, 0): now north
                # the bridge has published it once the diagnostics carry its numbers
                second = wait_for("a second proposed plan", lambda: (peer.mission() or {}).get("plan") not in (
                    None, "", first) and peer.mission()["plan_state"] == "proposed" and peer.mission()["plan"], 60)
                params = peer.node.create_client(SetParameters, "/vantage/set_parameters")
                stale = peer.call(params, SetParameters.Request(parameters=[Parameter(
                    name="approve_plan_id", value=ParameterValue(type=ParameterType.PARAMETER_STRING,
                                                                 string_value=first))]))
                result = stale.results[0]
                assert not result.successful and "stale" in result.reason, result
                approve = peer.node.create_client(Trigger, "/vantage/approve")
                reply = peer.call(approve, Trigger.Request())
                assert reply.success and second in reply.message, reply.message
                wait_for("the mission to execute", lambda: watcher.states and watcher.states[-1]["state"] in (
                    "executing", "holding", "returning", "landing", "done"), 30)
                flown_plan = [p for p in watcher.plans if p["id"] == second][-1]
                end = flown_plan["points"][-1]

                def reached(f):
                    last = f.poses[-1].pose.position if f.poses else None
                    return last is not None and math.hypot(last.x - end[0], last.y - end[1]) < 0.3

                flown = wait_for("the flown path to the viewpoint on /vantage/flown",
                                 lambda: [f for f in peer.flown if reached(f)], 90)[-1]
                assert flown.header.frame_id == "map"
                assert len(flown.poses) >= len(flown_plan["path"]) - 1, _poses(flown)
                for p in flown.poses:  # flown over free cells only
                    cx, cy = ros_cell(p.pose.position.x, p.pose.position.y)
                    assert data[cy * W + cx] == 0, (p.pose.position, cx, cy)
            assert procs.procs["ros"].poll() is None, procs.log("ros")
            assert procs.stop("ros") == 0, procs.log("ros")
        finally:
            peer.close()


def restart(folder: Path) -> None:
    """A grid the bridge refuses changes nothing at the service; a POI with a facing and a
    reward grid reach it; the service killed and started again on a new journal gets the
    map, the POI and the rewards again from the bridge."""
    from geometry_msgs.msg import PoseStamped

    from mission import protocol as P
    from mission.client import MissionClient

    endpoint = "tcp/127.0.0.1:7447"
    serve = ["serve", "--vehicle-url", "udpout://127.0.0.1:9", "--listen", endpoint, "--set",
             "planner.worker=thread", "--set", "vehicle.id=ros"]

    def blocked_cells(map_msg):
        from planner.scene import decode_occupancy

        occ = P.map_from_payload(map_msg)["occupancy"]
        b = decode_occupancy(occ)
        return {(int(i), int(j)) for i, j in zip(*b.nonzero())}

    with Processes(folder) as procs:
        procs.start("serve1", *serve, "--journal", str(folder / "one.sqlite"))
        peer = Peer()
        try:
            peer.publish_grid(grid_data())
            procs.start("ros", "ros", "--connect", endpoint, "--vehicle-id", "ros", "--ros-args", "-p",
                        "altitude:=2.5")
            with MissionClient("vantage/ros/", [endpoint]) as watcher:
                watcher.wait_service(60)
                first = wait_for("the map at the service", lambda: scene_map(watcher), 60)
                assert blocked_cells(first) == {BLOCKED}
                assert first["altitude"] == 2.5  # the ROS parameter given after --ros-args
                # refused by the bridge: rotated, in another frame, all unknown
                for kwargs, words in (({"yaw": 0.3}, "rotated"), ({"frame": "odom"}, "odom")):
                    peer.publish_grid(grid_data(blocked=[(0, 3)]), **kwargs)
                    wait_for(f"the refusal ({words})", lambda w=words: w in (peer.mission("vantage: ros inputs") or {})
                             .get("message", ""), 30)
                peer.publish_grid([-1] * (W * H))
                wait_for("the refusal (unknown)", lambda: "unknown" in (peer.mission("vantage: ros inputs") or {})
                         .get("message", ""), 30)
                assert blocked_cells(scene_map(watcher)) == {BLOCKED}, "the scene in force changed"
                # a POI with a facing (PoseStamped) and a reward grid
                wait_for("the POI pose subscription", lambda: peer.poi_pose_pub.get_subscription_count() > 0, 30)
                poi = PoseStamped()
                poi.header.frame_id = "map"
                poi.pose.position.x, poi.pose.position.y = -0.75, 2.25
                poi.pose.orientation.z, poi.pose.orientation.w = math.sin(math.pi / 4), math.cos(math.pi / 4)
                peer.poi_pose_pub.publish(poi)
                rewards = [0] * (W * H)
                rewards[2 * W + 5] = 100  # cell (5, 2)
                peer.publish_grid(rewards, publisher=peer.rewards_pub)

                def full_scene():
                    scene = scene_in_force(watcher)
                    return scene if scene.get("poi") and scene.get("rewards") else None

                def check(scene):
                    assert scene["poi"]["position"] == [-0.75, 2.25]
                    assert all(math.isclose(a, b, abs_tol=1e-9) for a, b in zip(scene["poi"]["facing"], [0.0, 1.0]))
                    values = P.rewards_from_payload(scene["rewards"])
                    assert values.shape == (W, H) and values[5, 2] == 1.0 and values.sum() == 1.0
                    assert blocked_cells(scene["map"]) == {BLOCKED}

                check(wait_for("the POI and rewards at the service", full_scene, 30))
                # the service goes and comes back with an empty journal
                os.kill(procs.procs["serve1"].pid, signal.SIGKILL)
                procs.stop("serve1")
                procs.start("serve2", *serve, "--journal", str(folder / "two.sqlite"))
                # the bridge sends the map, then the POI and the rewards again
                check(wait_for("the scene at the new service", full_scene, 60, interval=0.2))
            assert "the mission service is up: sending the scene again" in procs.log("ros")
            assert procs.stop("ros") == 0, procs.log("ros")
        finally:
            peer.close()


SCENARIOS = {"full_flow": full_flow, "restart": restart}

if __name__ == "__main__":
    name, folder = sys.argv[1], Path(sys.argv[2])
    with contextlib.ExitStack():
        SCENARIOS[name](folder)
    print(f"{name}: ok")
