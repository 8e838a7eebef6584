"""The one flight choreography (vehicle/flight.py): the way back computed on its own, and
the sequence flown on the simulated vehicle over real MAVLink on loopback UDP (no mocks),
its hooks called in order."""

from __future__ import annotations

import asyncio
import threading

import numpy as np
import pytest

from planner.scene import scene_from_dict
from vehicle.errors import FlightAborted
from vehicle.flight import Flight, FlightHooks, return_route
from vehicle.frames import scene_home_enu
from vehicle.link import VehicleLink
from vehicle.testing import running_sim

FLOWN = [(0.5, 0.0, 1.5), (1.0, 0.0, 1.5), (1.5, 0.5, 1.5)]


def test_return_route_reverses_the_flown_path():
    back = return_route(FLOWN, None, acceptance_radius=0.1)
    assert back.tolist() == [list(p) for p in reversed(FLOWN)]


def test_return_route_skips_the_point_the_vehicle_is_at_and_ends_above_home():
    here = (1.52, 0.49, 1.5)  # within 0.1 m of the last point flown
    back = return_route(FLOWN, here, acceptance_radius=0.1, home_enu=(0.0, 0.0, 0.0))
    assert back.tolist() == [[1.0, 0.0, 1.5], [0.5, 0.0, 1.5], [0.0, 0.0, 1.5]]
    # further away than the radius: the way back starts at the last point flown
    assert return_route(FLOWN, (1.8, 0.5, 1.5), acceptance_radius=0.1)[0].tolist() == [1.5, 0.5, 1.5]
    # a single point is kept even when the vehicle is on it
    assert return_route(FLOWN[:1], FLOWN[0], acceptance_radius=0.1).tolist() == [list(FLOWN[0])]


def test_return_route_without_a_flown_path_names_the_step():
    with pytest.raises(FlightAborted) as e:
        return_route([], None, acceptance_radius=0.1)
    assert e.value.step == "return" and "no flown path" in e.value.reason


class Recorder(FlightHooks):
    def __init__(self, refuse: str = ""):
        self.calls: list[tuple] = []
        self.refuse = refuse

    def taking_off(self, altitude):
        self.calls.append(("taking_off", round(altitude, 2)))

    def took_off(self, altitude):
        self.calls.append(("took_off", round(altitude, 2)))
        return True

    def at_viewpoint(self, hold_seconds):
        self.calls.append(("at_viewpoint", hold_seconds))

    def check_return(self, route):
        self.calls.append(("check_return", len(route)))
        return self.refuse

    def return_refused(self, problem):
        self.calls.append(("return_refused", problem))
        return True  # land where it is

    def returning(self):
        self.calls.append(("returning",))

    def note(self, text):
        self.calls.append(("note", text))

    def returned(self, how):
        self.calls.append(("returned", how))

    def landing(self, returned):
        self.calls.append(("landing", returned))


@pytest.mark.slow
@pytest.mark.parametrize("refuse", ["", "the way back is blocked"])
def test_out_and_back_on_the_simulator_calls_every_hook_in_order(refuse):
    scene = scene_from_dict({"format": "vantage.scene/1", "resolution": 0.5, "occupancy": ["......"] * 6,
                             "start": [0, 0], "connectivity": 8, "tether": {"max_length": 20.0}})
    home = scene_home_enu(scene)
    path = np.array([[0.5, 0.0, 1.0], [1.0, 0.0, 1.0], [1.5, 0.5, 1.0]])
    hooks = Recorder(refuse)

    async def body(url):
        async with VehicleLink(home_enu=home) as link:
            await link.connect(url, timeout=5)
            await link.wait_ready(5)
            flight = Flight(link, speed=3.0, acceptance_radius=0.075, home_enu=home, hooks=hooks)
            assert await flight.out_and_back(path, hold_seconds=0.2, home_enu=home)
            end = link.telemetry.position_enu
            assert not link.telemetry.in_air
            return end

    with running_sim(scene, speedup=8.0) as (_sim, url):
        end = asyncio.run(asyncio.wait_for(body(url), 60))
    assert [c for c in hooks.calls[:3]] == [("taking_off", 1.0), ("took_off", 1.0), ("at_viewpoint", 0.2)]
    if refuse:  # landed where it was, at the viewpoint
        assert hooks.calls[3:] == [("check_return", 3), ("return_refused", refuse), ("landing", False)]
        assert np.linalg.norm(np.subtract(end[:2], path[-1][:2])) < 0.2
    else:  # back above home along the path (its last point skipped: the vehicle is on it), then down
        assert hooks.calls[3:] == [("check_return", 3), ("returning",), ("returned", "path"), ("landing", True)]
        assert np.linalg.norm(np.subtract(end[:2], home[:2])) < 0.2
    assert [t.name for t in threading.enumerate() if t.name.startswith("sim-vehicle")] == []


@pytest.mark.slow
def test_back_without_a_flown_path_falls_back_to_the_autopilot_return():
    scene = scene_from_dict({"format": "vantage.scene/1", "resolution": 0.5, "occupancy": ["......"] * 6,
                             "start": [0, 0], "connectivity": 8, "tether": {"max_length": 20.0}})
    home = scene_home_enu(scene)
    hooks = Recorder()

    async def body(url):
        async with VehicleLink(home_enu=home) as link:
            await link.connect(url, timeout=5)
            await link.wait_ready(5)
            flight = Flight(link, speed=3.0, acceptance_radius=0.075, home_enu=home, hooks=hooks)
            assert await flight.take_off(1.0)
            assert await flight.back([], fallback=True)
            assert not link.telemetry.in_air

    with running_sim(scene, speedup=8.0) as (_sim, url):
        asyncio.run(asyncio.wait_for(body(url), 60))
    assert hooks.calls == [("taking_off", 1.0), ("took_off", 1.0),
                           ("note", "return along path failed (return: no flown path to return along); "
                                    "autopilot return"),
                           ("returned", "autopilot"), ("landing", True)]
