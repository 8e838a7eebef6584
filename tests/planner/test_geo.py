"""ENU <-> WGS-84 geodetic: round trips, and points whose coordinates are known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.geo import (
    WGS84_A,
    WGS84_E2,
    WGS84_F,
    GeoReference,
    ecef_to_geodetic,
    enu_to_geodetic,
    geodetic_to_ecef,
    geodetic_to_enu,
)
from vehicle.frames import GeoOrigin, enu_to_ned, ned_to_geodetic

WGS84_B = WGS84_A * (1 - WGS84_F)  # semi-minor axis, metres


def test_the_ellipsoid_constants_are_wgs84():
    assert WGS84_A == 6_378_137.0 and math.isclose(1 / WGS84_F, 298.257223563)
    assert math.isclose(WGS84_B, 6_356_752.314245, abs_tol=1e-6)  # the published semi-minor axis
    assert math.isclose(WGS84_E2, 0.00669437999014, rel_tol=1e-12)


def test_known_ecef_points():
    assert np.allclose(geodetic_to_ecef(0.0, 0.0, 0.0), [WGS84_A, 0, 0], atol=1e-9)
    assert np.allclose(geodetic_to_ecef(0.0, 90.0, 100.0), [0, WGS84_A + 100, 0], atol=1e-8)
    assert np.allclose(geodetic_to_ecef(90.0, 0.0, 0.0), [0, 0, WGS84_B], atol=1e-8)
    assert np.allclose(geodetic_to_ecef(-90.0, 45.0, 10.0), [0, 0, -WGS84_B - 10], atol=1e-8)
    assert np.allclose(ecef_to_geodetic([0.0, 0.0, WGS84_B + 5.0]), [90.0, 0.0, 5.0], atol=1e-9)
    assert np.allclose(ecef_to_geodetic([0.0, -WGS84_A - 7.0, 0.0]), [0.0, -90.0, 7.0], atol=1e-9)


def test_enu_east_at_the_equator_is_a_chord_of_the_equator():
    # On the equator the East axis lies in the equatorial plane: ECEF (a, e, 0), so the
    # longitude is atan(e / a) and the height hypot(a, e) - a, exactly.
    ref = GeoReference(0.0, 0.0, 0.0)
    for east in (1.0, 1000.0, 50_000.0):
        lat, lon, h = enu_to_geodetic([east, 0.0, 0.0], ref)
        assert abs(lat) < 1e-12
        assert math.isclose(lon, math.degrees(math.atan2(east, WGS84_A)), abs_tol=1e-12)
        assert math.isclose(h, math.hypot(WGS84_A, east) - WGS84_A, abs_tol=1e-6)


def test_up_keeps_latitude_and_longitude_and_adds_height():
    ref = GeoReference(47.397742, 8.545594, 488.0)
    lat, lon, h = enu_to_geodetic([0.0, 0.0, 120.0], ref)
    assert math.isclose(lat, ref.latitude, abs_tol=1e-12) and math.isclose(lon, ref.longitude, abs_tol=1e-12)
    assert math.isclose(h, 608.0, abs_tol=1e-7)


def test_north_along_a_meridian_matches_the_meridian_arc():
    # 1 km north of the equator on the surface: the meridian arc length from latitude 0 to
    # phi is a(1 - e2) * integral of (1 - e2 sin^2)^-1.5; integrate it independently.
    ref = GeoReference(0.0, 0.0, 0.0)
    target = 1000.0
    lat, lon, h = enu_to_geodetic([0.0, target, 0.0], ref)
    phi = np.linspace(0.0, math.radians(lat), 20_001)
    integrand = WGS84_A * (1 - WGS84_E2) / (1 - WGS84_E2 * np.sin(phi) ** 2) ** 1.5
    arc = float(np.sum((integrand[1:] + integrand[:-1]) / 2 * np.diff(phi)))
    # the ENU point lies on the tangent plane, h above the ellipsoid; its foot is at arc
    # length target minus the sagitta's tiny lean (below 1 mm at 1 km)
    assert abs(lon) < 1e-12 and 0 < h < 0.1
    assert math.isclose(arc, target, abs_tol=1e-3)


@pytest.mark.parametrize("lat,lon,alt", [(47.397742, 8.545594, 488.0), (-33.86, 151.21, 20.0), (89.9999, -120.0, 0.0),
                                         (0.0, 179.9999, -50.0), (-89.5, 0.0, 3000.0)])
def test_round_trip_enu_geodetic_enu(lat, lon, alt):
    ref = GeoReference(lat, lon, alt)
    pts = np.random.default_rng(7).uniform(-5000, 5000, size=(200, 3))
    back = geodetic_to_enu(enu_to_geodetic(pts, ref), ref)
    assert np.abs(back - pts).max() < 1e-6  # metres


def test_round_trip_ecef_geodetic_everywhere():
    rng = np.random.default_rng(11)
    lat, lon, h = rng.uniform(-90, 90, 5000), rng.uniform(-180, 180, 5000), rng.uniform(-1e4, 1e6, 5000)
    g = ecef_to_geodetic(geodetic_to_ecef(lat, lon, h))
    assert np.abs(g[:, 0] - lat).max() < 1e-11 and np.abs(g[:, 2] - h).max() < 1e-6
    assert np.abs(((g[:, 1] - lon) + 180) % 360 - 180).max() < 1e-11


def test_flat_earth_conversion_agrees_where_it_holds():
    # vehicle.frames' flat-Earth conversion (a sphere of mean radius) differs from the
    # ellipsoid by the ratio of the radii of curvature, ~0.3 % of the offset at 47 degrees.
    ref = GeoReference(47.397742, 8.545594, 488.0)
    origin = GeoOrigin(ref.latitude, ref.longitude, ref.altitude)
    for enu in ([30.0, 40.0, 2.0], [-80.0, 10.0, 5.0]):
        exact = enu_to_geodetic(enu, ref)
        flat = ned_to_geodetic(enu_to_ned(enu), origin)
        metres = geodetic_to_enu(flat, ref) - np.asarray(enu)
        assert np.linalg.norm(metres[:2]) < 0.005 * np.linalg.norm(enu[:2])
        assert abs(exact[2] - flat[2]) < 1e-3
