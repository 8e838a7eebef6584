"""Map ENU <-> local NED <-> geodetic conversions: known values and round trips."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from planner.scene import scene_from_dict
from vehicle.frames import (
    GeoOrigin,
    LocalFrame,
    bearing_ned,
    enu_to_ned,
    enu_vector_to_ned,
    geodetic_to_ned,
    ned_to_enu,
    ned_to_geodetic,
    ned_vector_to_enu,
    scene_home_enu,
    scene_path_enu,
    scene_poi_enu,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)

coord = st.floats(-1e4, 1e4, allow_nan=False)
point = st.tuples(coord, coord, coord)


def test_enu_to_ned_known_values():
    # 1 m East, 2 m North, 3 m Up of a home at (10, 20, 0.5)
    assert enu_to_ned([11.0, 22.0, 3.5], [10.0, 20.0, 0.5]) == pytest.approx([2.0, 1.0, -3.0])
    assert ned_to_enu([2.0, 1.0, -3.0], [10.0, 20.0, 0.5]) == pytest.approx([11.0, 22.0, 3.5])


def test_two_d_points_are_on_the_ground_plane():
    assert enu_to_ned([1.0, 2.0]) == pytest.approx([2.0, 1.0, 0.0])


def test_arrays_convert_row_by_row():
    pts = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 2.0]])
    ned = enu_to_ned(pts, (0.5, 0.5, 0.0))
    assert ned.shape == (3, 3)
    assert ned[2] == pytest.approx([0.5, 0.5, -2.0])


@given(point, point)
def test_enu_ned_round_trip_both_ways(p, home):
    assert ned_to_enu(enu_to_ned(p, home), home) == pytest.approx(p, abs=1e-9)
    assert enu_to_ned(ned_to_enu(p, home), home) == pytest.approx(p, abs=1e-9)


@given(point)
def test_vector_round_trip(v):
    assert ned_vector_to_enu(enu_vector_to_ned(v)) == pytest.approx(v)


@given(st.floats(-math.pi, math.pi - 1e-9))
def test_yaw_round_trip(yaw):
    back = yaw_ned_to_enu(yaw_enu_to_ned(yaw))
    assert math.cos(back - yaw) == pytest.approx(1.0)


def test_yaw_known_values():
    assert yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)  # facing East
    assert yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)  # facing North
    assert bearing_ned([0, 0, 0], [0, 1, 0]) == pytest.approx(math.pi / 2)  # East of us
    assert bearing_ned([0, 0, 0], [0, 0, -3]) is None


@given(st.floats(-500, 500), st.floats(-500, 500), st.floats(-50, 50))
def test_geodetic_round_trip(n, e, d):
    o = GeoOrigin()
    lat, lon, alt = ned_to_geodetic([n, e, d], o)
    assert geodetic_to_ned(lat, lon, alt, o) == pytest.approx([n, e, d], abs=1e-6)


def test_local_frame_pair():
    f = LocalFrame((1.0, 2.0, 0.0))
    assert f.to_enu(f.to_ned([3.0, 4.0, 1.5])) == pytest.approx([3.0, 4.0, 1.5])


def test_scene_helpers_2d_and_3d():
    s2 = scene_from_dict({"format": "vantage.scene/1", "resolution": 0.5, "origin": [1.0, 2.0],
                          "occupancy": ["...", "..."], "start": [1, 2], "altitude": 2.0,
                          "poi": {"position": [0.0, 0.0]}})
    assert scene_home_enu(s2) == pytest.approx((1.5, 3.0, 0.0))
    assert scene_path_enu(np.array([[1.5, 3.0]]), s2).tolist() == [[1.5, 3.0, 2.0]]
    assert scene_poi_enu(s2).tolist() == [0.0, 0.0, 2.0]
    s3 = scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0,
                          "occupancy": [[[0, 0], [0, 0]], [[0, 0], [0, 0]]], "start": [0, 0, 1]})
    home = scene_home_enu(s3)
    assert home[2] == pytest.approx(0.55)
    assert s3.world_to_cell(home) == (0, 0, 1)  # the vehicle stands inside its start cell
