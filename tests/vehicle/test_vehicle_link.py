"""The MAVSDK vehicle link against the simulated vehicle, over real MAVLink on loopback
UDP (no mocks). Each test uses fresh ports and stops every thread and process it starts.

The simulator runs sped up, so the flights take a few seconds of wall time.
"""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from mission.scenes import load_scene
from planner import plan_scene
from planner.scene import scene_from_dict
from vehicle.errors import (
    Collision,
    CommandDenied,
    ConnectError,
    LinkLost,
    NotReady,
    TetherLimit,
    UrlError,
)
from vehicle.frames import scene_home_enu, scene_path_enu, scene_poi_enu
from vehicle.link import LinkDown, LinkUp, Progress, VehicleLink
from vehicle.testing import SimProcess, StateSampler, free_udp_port, running_sim, sim_pair_urls

#: Real MAVLink, Zenoh or processes: `pytest -m "not slow"` leaves these out.
pytestmark = pytest.mark.slow

SPEEDUP = 8.0
FAST = {"speed": 3.0, "acceleration": 3.0}  # wall m/s: the sped-up vehicle manages 8 m/s


@pytest.fixture(autouse=True)
def no_simulator_left_running():
    """Every test stops the simulator threads it starts."""
    yield
    alive = [t.name for t in threading.enumerate() if t.name.startswith("sim-vehicle")]
    assert alive == []


def run(coro, timeout: float = 45.0):
    """Run one async test body with an overall time limit."""
    return asyncio.run(asyncio.wait_for(coro, timeout))


def open_scene(max_length: float = 20.0, rows=None):
    rows = rows or [
        "..........",
        "..........",
        "....##....",
        "....##....",
        "..........",
        "..........",
    ]
    return scene_from_dict({"format": "vantage.scene/1", "resolution": 0.5, "occupancy": rows,
                            "start": [0, 0], "connectivity": 8, "tether": {"max_length": max_length}})


class Track(StateSampler):
    """Samples the simulator's true position in a thread: an oracle independent of the
    link and of the simulator's own collision check."""

    def __init__(self, sim):
        super().__init__(sim, period=0.01)

    @property
    def positions(self) -> list[tuple[float, float, float]]:
        return [s.position_enu for s in self.states]

    def blocked_cells_touched(self, scene) -> set:
        touched = set()
        origin = scene.origin_array
        for p in self.positions:
            rel = (np.asarray(p[: scene.ndim]) - origin) / scene.resolution
            cell = tuple(int(v) for v in np.floor(rel + 0.5))
            inside = all(0 <= c < n for c, n in zip(cell, scene.shape))
            if not inside or scene.blocked[cell]:
                touched.add(cell)
        return touched


async def airborne(link: VehicleLink, url: str, altitude: float) -> None:
    await link.connect(url, timeout=5)
    await link.wait_ready(5)
    await link.arm()
    await link.takeoff(altitude)


# -- the whole flight ---------------------------------------------------------------------


def test_fly_demo_plan_end_to_end_touching_nothing():
    scene = load_scene("demo-2d")
    plan = plan_scene(scene, algorithm="approx")
    path = scene_path_enu(plan.points, scene)
    events = []

    async def body(sim, url):
        async with VehicleLink(home_enu=scene_home_enu(scene), on_event=events.append) as link:
            await link.connect(url, timeout=5)
            assert link.telemetry.link_alive
            ready = await link.wait_ready(5)
            assert ready.armable and ready.local_position_ok
            await link.arm()
            assert link.telemetry.armed
            await link.takeoff(scene.altitude)
            assert link.telemetry.position_enu[2] == pytest.approx(scene.altitude, abs=0.15)
            result = await link.fly(path, poi_enu=scene_poi_enu(scene), acceptance_radius=0.075, **FAST)
            assert (result.reached, result.total) == (len(path), len(path))
            end = link.telemetry.position_enu
            assert np.linalg.norm(np.subtract(end, path[-1])) < 0.1
            assert sim.state().position_enu == pytest.approx(tuple(path[-1]), abs=0.1)
            # the camera looks at the point of interest from the end of the path
            poi = scene_poi_enu(scene)
            want = np.arctan2(poi[1] - end[1], poi[0] - end[0])
            assert np.cos(link.telemetry.yaw_enu - want) > np.cos(np.radians(10))
            assert link.telemetry.tether_length == pytest.approx(sim.state().tether_length, abs=0.2)
            await link.hold(0.5)
            assert sim.state().mode == "hold"
            assert await link.return_along_path(acceptance_radius=0.075, **FAST) == "path"
            assert np.linalg.norm(np.subtract(link.telemetry.position_enu, path[0])) < 0.1
            await link.land()
            await link.disarm()
            assert not link.telemetry.armed and not link.telemetry.in_air

    with running_sim(scene, speedup=SPEEDUP) as (sim, url), Track(sim) as track:
        run(body(sim, url))
    assert sim.state().collisions == ()
    assert track.blocked_cells_touched(scene) == set()
    assert not sim.state().armed
    progress = [e for e in events if isinstance(e, Progress)]
    assert [e.index for e in progress[: len(path)]] == list(range(1, len(path) + 1))


def test_cli_fly_against_simulator_process(capsys):
    from vantage.cli import main

    scene = load_scene("demo-2d")
    vehicle_url, ground_url = sim_pair_urls()
    with SimProcess(scene, vehicle_url, ["--speedup", str(SPEEDUP)]) as proc:
        code = main(["fly", "demo-2d", "--url", ground_url, "--hold", "0.2", "--speed", "2"])
        status = proc.status()
    out = capsys.readouterr().out
    assert code == 0, out
    assert "landed and disarmed; no collision" in out
    assert "waypoint 1/" in out
    assert status["collisions"] == [] and not status["armed"]


# -- protocol -----------------------------------------------------------------------------


def test_mission_upload_download_round_trip():
    scene = open_scene()
    points = np.array([[0.0, 0.0, 1.5], [1.0, 0.5, 1.5], [2.0, 2.5, 2.0], [4.5, 2.5, 1.0]])

    async def body(url):
        async with VehicleLink(home_enu=scene_home_enu(scene)) as link:
            await link.connect(url, timeout=5)
            assert len(await link.download_mission()) == 0
            assert await link.upload_mission(points) == len(points)
            back = await link.download_mission()
            assert back == pytest.approx(points, abs=0.02)  # 1e-7 degree is about 1 cm
            await link.upload_mission(points[:2])
            assert len(await link.download_mission()) == 2

    with running_sim(scene, speedup=SPEEDUP) as (sim, url):
        run(body(url))
        assert len(sim._missions[0]) == 2


def test_uploaded_mission_is_flown_and_the_vehicle_loiters_at_its_end():
    scene = open_scene()
    points = np.array([[0.0, 1.0, 1.0], [1.0, 1.0, 1.5]])

    async def body(sim, url):
        async with VehicleLink(home_enu=scene_home_enu(scene)) as link:
            await airborne(link, url, 1.0)
            await link.upload_mission(points)
            await link.start_mission()
            deadline = time.monotonic() + 10
            while sim.state().mode != "hold" and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.3)
            assert sim.state().position_enu == pytest.approx(tuple(points[-1]), abs=0.05)
            assert await link.mission_progress() == (2, 2)
            await link.land()

    with running_sim(scene, speedup=SPEEDUP) as (sim, url):
        run(body(sim, url))
    assert sim.state().collisions == ()


def test_params_and_takeoff_altitude_over_param_protocol():
    scene = open_scene()

    async def body(sim, url):
        async with VehicleLink(home_enu=scene_home_enu(scene)) as link:
            await airborne(link, url, 1.2)
            assert sim.params["MIS_TAKEOFF_ALT"] == pytest.approx(1.2)
            assert sim.state().position_enu[2] == pytest.approx(1.2, abs=0.1)
            snapshots = []
            async for t in link.telemetry_stream():
                snapshots.append(t)
                if len(snapshots) == 3:
                    break
            assert all(t.armed and t.in_air and t.link_alive and t.mode == "hold" for t in snapshots)
            assert snapshots[-1].position_enu[2] == pytest.approx(1.2, abs=0.1)
            assert 0.9 < snapshots[-1].battery <= 1.0
            await link.land()

    with running_sim(scene, speedup=SPEEDUP) as (sim, url):
        run(body(sim, url))


# -- failures -----------------------------------------------------------------------------


def test_a_lossy_link_still_flies_the_path():
    scene = open_scene()
    path = np.array([[0.0, 0.0, 1.5], [1.5, 0.0, 1.5], [1.5, 1.0, 1.5]])

    async def body(url):
        async with VehicleLink(home_enu=scene_home_enu(scene)) as link:
            await airborne(link, url, 1.5)  # commands survive loss: MAVSDK resends them
            result = await link.fly(path, **FAST)
            assert result.reached == len(path)
            await link.land()

    with running_sim(scene, speedup=SPEEDUP, faults=["packet-loss=20"], seed=3) as (sim, url):
        run(body(url))
        assert sim.packets_lost > 0
    assert sim.state().collisions == ()


def test_link_drop_mid_flight_is_detected_within_2_s_and_the_vehicle_holds():
    scene = open_scene()
    path = np.array([[0.0, 0.0, 1.5], [4.5, 0.0, 1.5], [4.5, 2.5, 1.5]])
    events = []

    async def body(sim, url):
        async with VehicleLink(on_event=events.append) as link:
            await airborne(link, url, 1.5)
            fly = asyncio.create_task(link.fly(path, speed=0.4, acceleration=1.0))
            while sim.state().position_enu[0] < 0.5:
                await asyncio.sleep(0.02)
            dropped = time.monotonic()
            sim.inject("link-drop=2.0")
            with pytest.raises(LinkLost) as err:
                await fly
            detected = time.monotonic() - dropped
            assert detected < 2.0
            assert "waypoint" in str(err.value)
            assert any(isinstance(e, LinkDown) for e in events)
            await asyncio.sleep(0.7)  # past the offboard timeout: the vehicle holds
            s1 = sim.state()
            assert s1.mode == "hold" and s1.in_air
            await asyncio.sleep(0.5)
            assert np.linalg.norm(np.subtract(sim.state().position_enu, s1.position_enu)) < 0.05
            # the link comes back by itself and the vehicle obeys again
            deadline = time.monotonic() + 5
            while not link.link_alive and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            assert any(isinstance(e, LinkUp) for e in events[events.index(next(
                e for e in events if isinstance(e, LinkDown))):])
            await link.land()
            assert not sim.state().in_air

    with running_sim(scene, speedup=4.0) as (sim, url):
        run(body(sim, url))
    assert sim.state().collisions == ()


def test_refused_arm_raises_command_denied_with_the_vehicle_reason():
    scene = open_scene()

    async def body(url):
        async with VehicleLink() as link:
            await link.connect(url, timeout=5)
            with pytest.raises(NotReady, match="pre-arm"):
                await link.wait_ready(1.0)
            with pytest.raises(CommandDenied) as err:
                await link.arm()
            assert err.value.step == "arm"
            assert "denied" in str(err.value) and "preflight" in str(err.value).lower()
            assert not link.telemetry.armed

    with running_sim(scene, speedup=SPEEDUP, faults=["refuse-arm"]) as (sim, url):
        run(body(url))
        assert not sim.state().armed


@pytest.mark.parametrize("url", ["udp://127.0.0.1:14540", "http://x", "udpin://127.0.0.1", "14540",
                                 "udpout://0.0.0.0:14540", ""])
def test_bad_url_raises_url_error(url):
    async def body():
        async with VehicleLink() as link:
            await link.connect(url, timeout=1)

    with pytest.raises(UrlError) as err:
        run(body())
    assert err.value.exit_code == 2 and url in str(err.value)


def test_cli_bad_url_exits_2_with_one_line(capsys):
    from vantage.cli import main

    assert main(["sim", "demo-2d", "--url", "udp://127.0.0.1:14540"]) == 2
    assert main(["fly", "demo-2d", "--url", "http://127.0.0.1:14540"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all("not a MAVLink URL" in line for line in err)


def test_no_vehicle_raises_connect_error_after_the_timeout():
    url = f"udpin://127.0.0.1:{free_udp_port()}"

    async def body():
        async with VehicleLink() as link:
            with pytest.raises(ConnectError, match="no vehicle answered .* within 0.7 s"):
                await link.connect(url, timeout=0.7)

    run(body())


def test_tether_limit_stops_the_vehicle_and_is_reported():
    # the tether is taut from the anchor on the floor to the vehicle 1.5 m up: 1.5 m
    # out, it is hypot(1.5, 1.5) m long
    limit = float(np.hypot(1.5, 1.5))
    scene = open_scene(max_length=limit)
    path = np.array([[0.0, 0.0, 1.5], [0.0, 2.5, 1.5]])

    async def body(sim, url):
        async with VehicleLink(home_enu=scene_home_enu(scene)) as link:
            await airborne(link, url, 1.5)
            with pytest.raises(TetherLimit, match="maximum length"):
                await link.fly(path, stall_timeout=5, **FAST)
            await asyncio.sleep(0.5)
            s = sim.state()
            assert s.tether_at_limit
            assert s.tether_length == pytest.approx(limit, abs=0.02)
            assert s.position_enu[1] == pytest.approx(1.5, abs=0.05)
            assert s.position_enu[2] == pytest.approx(1.5, abs=0.05)
            assert link.telemetry.tether_at_limit
            assert link.telemetry.tether_length == pytest.approx(limit, abs=0.05)
            await link.land()

    with running_sim(scene, speedup=SPEEDUP) as (sim, url):
        run(body(sim, url))


@pytest.mark.parametrize("ending", ["land", "return", "offboard to the ground"])
def test_the_vehicle_disarms_by_itself_after_landing(ending):
    # PX4 disarms COM_DISARM_LAND (2 s) after its land detector says landed, whatever
    # ended the flight; the link sends no disarm here.
    scene = open_scene()
    path = np.array([[0.0, 0.0, 1.0], [1.0, 0.5, 1.0]])

    async def body(sim, url):
        async with VehicleLink(home_enu=scene_home_enu(scene)) as link:
            await airborne(link, url, 1.0)
            await link.fly(path, **FAST)
            if ending == "land":
                await link.land()  # returns once on the ground
            elif ending == "return":
                await link.return_to_launch()
            else:  # the flight's last waypoint is on the ground
                await link.fly(np.array([[1.0, 0.5, 0.0]]), **FAST)
            deadline = time.monotonic() + 20
            while link.telemetry.in_air and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            assert not link.telemetry.in_air
            landed = time.monotonic()
            while link.telemetry.armed and time.monotonic() < landed + 5:
                await asyncio.sleep(0.05)
            assert not link.telemetry.armed, "still armed 5 s after landing"
            assert not link.telemetry.in_air

    with running_sim(scene, speedup=SPEEDUP) as (sim, url):
        run(body(sim, url))
        s = sim.state()
    assert not s.armed and not s.in_air and s.position_enu[2] == pytest.approx(0.0, abs=1e-6)
    assert s.collisions == ()


def test_low_battery_fault_reaches_the_link_as_its_percentage():
    scene = open_scene()

    async def body(sim, url):
        async with VehicleLink(home_enu=scene_home_enu(scene)) as link:
            await airborne(link, url, 1.0)
            assert link.telemetry.battery > 0.9
            sim.inject("low-battery=12")
            deadline = time.monotonic() + 5
            while link.telemetry.battery > 0.5 and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            assert link.telemetry.battery == pytest.approx(0.12, abs=0.005)
            assert link.telemetry.in_air and link.telemetry.mode == "hold"  # 12 %: a warning only
            await link.land()
            sim.inject("low-battery=1")  # 1 % must read 0.01, not full (it once read 1.0)
            deadline = time.monotonic() + 5
            while link.telemetry.battery > 0.05 and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            assert link.telemetry.battery == pytest.approx(0.01, abs=0.005)

    with running_sim(scene, speedup=SPEEDUP) as (sim, url):
        run(body(sim, url))


def test_flying_into_a_blocked_cell_is_a_collision_and_the_vehicle_lands():
    scene = open_scene()
    path = np.array([[0.0, 2.0, 1.5], [2.5, 2.0, 1.5]])  # through blocked cells (2, 4), (3, 4)

    async def body(sim, url):
        async with VehicleLink(home_enu=scene_home_enu(scene)) as link:
            await airborne(link, url, 1.5)
            with pytest.raises(Collision, match="blocked cell"):
                await link.fly(path, **FAST)
            deadline = time.monotonic() + 10
            while sim.state().armed and time.monotonic() < deadline:
                await asyncio.sleep(0.05)

    with running_sim(scene, speedup=SPEEDUP) as (sim, url):
        run(body(sim, url))
        s = sim.state()
    assert len(s.collisions) == 1 and s.collisions[0].cell == (2, 4)
    assert not s.armed and not s.in_air


def test_a_connect_cancelled_at_any_point_releases_mavsdk():
    # A Mavsdk left to the garbage collector is destroyed on whichever thread collects it
    # and aborts the process; a service shutting down cancels connects mid-way.
    import gc

    scene = open_scene()

    async def attempt(url, delay):
        link = VehicleLink()
        task = asyncio.create_task(link.connect(url, timeout=5.0))
        await asyncio.sleep(delay)
        task.cancel()
        try:
            await task
        except asyncio.CancelledError:
            assert link._sdk is None  # released by connect itself
        else:  # connected before the cancel arrived: close as usual
            await link.close()
        return link

    with running_sim(scene, speedup=SPEEDUP) as (sim, url):
        for delay in (0.0, 0.05, 0.3, 0.8):
            link = run(attempt(url, delay))
            assert link._sdk is None
            del link
            gc.collect()


_CANCEL_RACE = r"""
import asyncio, random, socket
from vehicle.link import VehicleLink

busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
busy.bind(("127.0.0.1", 0))  # MAVSDK cannot bind it: its failure path runs on the thread
url = f"udpin://127.0.0.1:{busy.getsockname()[1]}"

async def once(delay):
    link = VehicleLink()
    task = asyncio.create_task(link.connect(url, timeout=5))
    await asyncio.sleep(delay)
    task.cancel()
    try:
        await task
    except BaseException:
        pass
    await link.close()

async def main():
    rng = random.Random(1)
    for _ in range(300):
        await once(rng.random() * 0.003)

asyncio.run(main())
print("survived")
"""


@pytest.mark.slow
def test_a_connect_cancelled_mid_call_never_destroys_mavsdk_under_its_thread():
    """connect() cancelled while MAVSDK's add_any_connection runs on its thread (a service
    stopping while it connects), then close(): close waits for that call before it
    destroys MAVSDK. Before, 300 such rounds on a port MAVSDK cannot bind ended in a
    segmentation fault (exit -11)."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-c", _CANCEL_RACE], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0 and "survived" in r.stdout, (r.returncode, r.stderr[-2000:])
