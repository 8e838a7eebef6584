"""The path-following geometry of vehicle/follow.py on its own: no MAVSDK, no clock.
A point vehicle that goes exactly to each setpoint (or lags behind it) is simulated
here, and the carrot's rules are checked: it stops on every turn, waits there for the
vehicle, never goes faster than the speed, and every waypoint is counted once, in order."""

from __future__ import annotations

import doctest

import numpy as np
import pytest

from planner.geometry import point_segment_distance as segment_point_distance
from vehicle import follow
from vehicle.follow import Follower, advance_carrot, stop_vertices, yaw_towards


def test_doctests():
    assert doctest.testmod(follow).failed == 0


def test_segment_point_distance_clamps_to_the_ends():
    a, b = np.zeros(3), np.array([2.0, 0.0, 0.0])
    assert segment_point_distance(a, b, np.array([1.0, 0.5, 0.0])) == pytest.approx(0.5)
    assert segment_point_distance(a, b, np.array([3.0, 0.0, 0.0])) == pytest.approx(1.0)
    assert segment_point_distance(a, b, np.array([-1.0, 1.0, 0.0])) == pytest.approx(2**0.5)
    assert segment_point_distance(a, a, np.array([0.0, 3.0, 4.0])) == pytest.approx(5.0)


def test_stop_vertices_are_the_turns_and_the_end():
    straight = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0.01, 0], [3, 0.02, 0]])  # bends < 2 degrees
    assert stop_vertices(straight) == {3}
    square = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    assert stop_vertices(square) == {1, 2, 3}
    repeated = np.array([[0.0, 0, 0], [1, 0, 0], [1, 0, 0], [2, 0, 0]])  # a zero-length segment stops too
    assert 1 in stop_vertices(repeated) and 2 in stop_vertices(repeated)


def test_the_carrot_waits_on_a_turn_until_the_vehicle_is_there():
    route = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0]])
    stops = stop_vertices(route)
    carrot, v, seg = route[1].copy(), 0.0, 0
    far = np.array([0.5, 0.0, 0.0])  # 0.5 m behind the carrot
    for _ in range(10):
        carrot, v, seg = advance_carrot(route, stops, carrot, v, seg, 0.05, 0.5, 0.5, 0.1, far)
    assert np.allclose(carrot, route[1]) and v == 0.0 and seg == 0
    near = route[1] + np.array([0.05, 0.0, 0.0])
    carrot, v, seg = advance_carrot(route, stops, carrot, v, seg, 0.05, 0.5, 0.5, 0.1, near)
    assert seg == 1 and carrot[1] > 0.0  # on the next segment, moving towards (1, 1)


def test_the_carrot_waits_for_a_vehicle_that_fell_behind():
    route = np.array([[0.0, 0, 0], [5, 0, 0]])
    stops = stop_vertices(route)
    carrot = np.array([1.0, 0.0, 0.0])
    lagging = np.array([0.2, 0.0, 0.0])  # 0.8 m behind: more than max(4 * 0.1, 0.3)
    new, v, _ = advance_carrot(route, stops, carrot, 0.5, 0, 0.05, 0.5, 0.5, 0.1, lagging)
    assert v == 0.0 and np.allclose(new, carrot)


def _fly(route, *, lag=1.0, speed=0.5, acceleration=0.5, radius=0.1, dt=0.05, ticks=4000):
    """A point vehicle that moves ``lag`` of the way to each setpoint per tick; returns the
    waypoints reached in order, the setpoints and their speeds."""
    f = Follower(route, speed=speed, acceleration=acceleration, acceptance_radius=radius)
    vehicle = route[0].copy()
    reached, setpoints, speeds = [], [], []
    for _ in range(ticks):
        reached.extend(f.reached_since(vehicle))
        if f.reached == f.total:
            break
        p, v = f.advance(dt, vehicle)
        setpoints.append(p.copy())
        speeds.append(float(np.linalg.norm(v)))
        vehicle = vehicle + lag * (p - vehicle)
    return f, reached, np.array(setpoints), speeds


@pytest.mark.parametrize("lag", [1.0, 0.3, 0.05])
def test_a_follower_reaches_every_waypoint_once_in_order(lag):
    route = np.array([[0.0, 0, -1], [2, 0, -1], [2, 2, -1], [2, 2, -2], [0, 0, -1]])
    f, reached, setpoints, speeds = _fly(route, lag=lag)
    assert reached == [1, 2, 3, 4] and f.reached == f.total == 4
    assert max(speeds) <= 0.5 + 1e-9
    # every setpoint lies on the route (the carrot never cuts a corner)
    gaps = [min(segment_point_distance(route[k], route[k + 1], p) for k in range(len(route) - 1)) for p in setpoints]
    assert max(gaps) < 1e-9


def test_the_carrot_stops_on_each_turn():
    route = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0]])
    _, _, setpoints, speeds = _fly(route)
    at_turn = [k for k, p in enumerate(setpoints) if np.allclose(p, route[1])]
    # it arrives slowed down (braking at 0.5 m/s^2 from up to 0.5 m/s)
    assert at_turn and speeds[at_turn[0]] < 0.05 and max(speeds) == pytest.approx(0.5)
    # a vehicle that lags behind finds it resting on the turn until it gets there
    _, _, setpoints, speeds = _fly(route, lag=0.05)
    resting = [k for k, p in enumerate(setpoints) if np.allclose(p, route[1]) and speeds[k] == 0.0]
    assert len(resting) >= 2


def test_yaw_towards_a_poi_and_keeps_it_when_above_it():
    assert yaw_towards(np.array([1.0, 0, 0]), np.zeros(3), 45.0) == pytest.approx(0.0)
    assert yaw_towards(np.array([0.0, -1, 0]), np.zeros(3), 45.0) == pytest.approx(-90.0)
    assert yaw_towards(np.array([0.01, 0, -3]), np.zeros(3), 45.0) == 45.0
    assert yaw_towards(None, np.zeros(3), 12.0) == 12.0
