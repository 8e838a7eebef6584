"""Where the vehicle's home is: the sources, their order and their agreement
(:mod:`mission.service.home`), on plain scenes and telemetry snapshots."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mission.scenes import load_scene
from mission.service.home import SOURCES, HomeClaim, HomeWatch, gps_claim, locate, pose_claim
from planner.geo import enu_to_geodetic
from vehicle.frames import enu_vector_to_ned, scene_home_enu
from vehicle.link import Telemetry


@pytest.fixture(scope="module")
def demo():
    return load_scene("demo-2d")


def _gps_telemetry(scene, vehicle_enu, local_enu=(0.0, 0.0, 0.0), *, uncertainty=0.02, fix=3, velocity=(0, 0, 0)):
    """What a vehicle at ``vehicle_enu`` (map), ``local_enu`` from its local origin, reports."""
    lat, lon, alt = enu_to_geodetic(np.asarray(vehicle_enu, dtype=float), scene.geo)
    return Telemetry(position_ned=tuple(enu_vector_to_ned(local_enu)), global_position=(lat, lon, alt), gps_fix=fix,
                     gps_uncertainty=uncertainty, velocity_enu=tuple(float(v) for v in velocity))


def test_no_source_is_no_home_and_says_what_is_missing(demo):
    home = locate(demo, [], waiting="the map has no start")
    assert not home.located and home.cell is None
    assert home.problem == "waiting for a home: the map has no start"


def test_the_first_source_by_precedence_is_the_home(demo):
    at = scene_home_enu(dataclasses.replace(demo, start=(3, 2)))
    near = (at[0] + 0.1, at[1], 0.0)  # within a cell (0.25 m)
    claims = [HomeClaim("gps", near, vertical=False), HomeClaim("map", at), HomeClaim("vehicle.home", near)]
    home = locate(demo, claims)
    assert home.source == "vehicle.home" and home.enu == near and home.cell == (3, 2)
    assert [c.source for c in home.claims] == [s for s in SOURCES if s in ("gps", "map", "vehicle.home")]


def test_two_sources_a_cell_apart_agree_and_further_apart_refuse_naming_both(demo):
    a = scene_home_enu(dataclasses.replace(demo, start=(0, 0)))
    one_cell = (a[0] + demo.resolution, a[1], 0.0)
    assert locate(demo, [HomeClaim("map", a), HomeClaim("gps", one_cell, vertical=False)]).located
    three = scene_home_enu(dataclasses.replace(demo, start=(3, 2)))
    home = locate(demo, [HomeClaim("map", a), HomeClaim("gps", three, vertical=False)])
    assert not home.located
    assert "the map's start (0.00, 0.00, 0.00)" in home.problem
    assert "the vehicle's GPS position (0.75, 0.50)" in home.problem
    assert "disagree by 0.90 m, more than a cell (0.25 m)" in home.problem


def test_a_gps_claim_states_no_height_so_only_the_horizontal_counts(demo):
    a = (0.0, 0.0, 0.0)
    assert locate(demo, [HomeClaim("map", a), HomeClaim("gps", (0.0, 0.0, 5.0), vertical=False)]).located
    assert not locate(demo, [HomeClaim("map", a), HomeClaim("vehicle.home", (0.0, 0.0, 5.0))]).located


def test_a_home_outside_the_map_or_in_a_blocked_cell_is_no_home(demo):
    outside = locate(demo, [HomeClaim("vehicle.home", (-3.0, 0.0, 0.0))])
    assert not outside.located
    assert "vehicle.home in the config (-3.00, 0.00, 0.00) is outside the map" in outside.problem
    blocked = tuple(int(c) for c in np.argwhere(demo.blocked)[0])
    at = scene_home_enu(dataclasses.replace(demo, start=blocked))
    inside = locate(demo, [HomeClaim("vehicle.home", at)])
    assert not inside.located and f"is in blocked cell {list(blocked)}" in inside.problem


def test_the_journal_home_stands_in_only_when_nothing_else_speaks(demo):
    a = scene_home_enu(dataclasses.replace(demo, start=(0, 0)))
    b = scene_home_enu(dataclasses.replace(demo, start=(3, 2)))
    alone = locate(demo, [HomeClaim("journal", a)])
    assert alone.source == "journal"
    # the map now says otherwise: the map's word, not a conflict with the old home
    assert locate(demo, [HomeClaim("journal", a), HomeClaim("map", b)]).source == "map"


def test_the_gps_home_is_the_fix_less_the_local_position(demo):
    here = (2.0, 1.0, 1.5)  # in the air, 1.25 m east, 0.5 m north and 1.5 m up from home
    t = _gps_telemetry(demo, here, local_enu=(1.25, 0.5, 1.5))
    claim, why = gps_claim(demo, t)
    assert why == "" and claim.source == "gps" and not claim.vertical
    assert claim.enu == pytest.approx((0.75, 0.5, 0.0), abs=1e-6)


@pytest.mark.parametrize("change, why", [
    (dict(gps_fix=2), "no 3-D fix"),
    (dict(gps_fix=None), "no 3-D fix"),
    (dict(gps_uncertainty=2.5), "uncertain by 2.50 m, more than a cell (0.25 m)"),
    (dict(gps_uncertainty=None), "does not report its accuracy"),
    (dict(velocity_enu=(1.0, 0.0, 0.0)), "moving"),
    (dict(global_position=None), "reports no GPS position"),
])
def test_a_gps_fix_that_cannot_place_a_cell_is_not_used(demo, change, why):
    t = dataclasses.replace(_gps_telemetry(demo, (0.75, 0.5, 0.0)), **change)
    claim, reason = gps_claim(demo, t)
    assert claim is None and why in reason


def test_a_map_without_geo_takes_no_gps_home(demo):
    claim, why = gps_claim(dataclasses.replace(demo, geo=None), _gps_telemetry(demo, (0.75, 0.5, 0.0)))
    assert claim is None and "no geo reference" in why


def test_the_pose_home_is_the_pose_less_the_local_position(demo):
    t = Telemetry(position_ned=tuple(enu_vector_to_ned((0.5, 0.0, 0.0))), velocity_enu=(0.0, 0.0, 0.0))
    claim, why = pose_claim(demo, ((1.25, 0.5, 0.0), 0.1), t)
    assert why == "" and claim.enu == pytest.approx((0.75, 0.5, 0.0))
    stale, why = pose_claim(demo, ((1.25, 0.5, 0.0), 5.0), t)
    assert stale is None and "stale" in why


def test_a_3d_gps_home_stands_on_the_floor_of_its_column():
    scene = load_scene("demo-3d")
    if scene.geo is None:
        scene = dataclasses.replace(scene, geo=load_scene("demo-2d").geo)
    start = tuple(int(c) for c in scene.start)
    at = scene_home_enu(scene)
    claim, why = gps_claim(scene, _gps_telemetry(scene, at))
    assert why == ""
    free = np.flatnonzero(~scene.blocked[start[0], start[1], :])
    floor = scene_home_enu(dataclasses.replace(scene, start=(start[0], start[1], int(free[0]))))
    assert claim.enu == pytest.approx(floor, abs=1e-6)


def test_the_watch_keeps_a_measured_claim_made_on_the_ground_once_in_the_air(demo):
    watch = HomeWatch()
    fields = {"resolution": demo.resolution}  # a map without a start
    on_ground = _gps_telemetry(demo, (0.75, 0.5, 0.0))
    assert watch.observe(demo, fields, on_ground, None, on_ground=True).source == "gps"
    flying_elsewhere = _gps_telemetry(demo, (3.0, 3.0, 1.5), local_enu=(0.0, 0.0, 1.5))
    home = watch.observe(demo, fields, flying_elsewhere, None, on_ground=False)
    assert home.enu == pytest.approx((0.75, 0.5, 0.0), abs=1e-6)


def test_the_watch_says_why_it_waits(demo):
    watch = HomeWatch()
    fields = {"resolution": demo.resolution}
    home = watch.observe(dataclasses.replace(demo, geo=None), fields, None, None, on_ground=True)
    assert not home.located
    assert home.problem.startswith("waiting for a home: the map has no start; vehicle.home is not set and no "
                                   "--start was given; the map has no geo reference")
