"""Map ENU <-> vehicle local NED, and local NED <-> geodetic, as conversion pairs.

Conventions
-----------
* The map frame is ENU: x East, y North, z Up, metres, as in :mod:`planner.scene`.
* The vehicle's local frame is PX4's local NED: x North, y East, z Down, metres, with
  its origin at the vehicle's home (where it powered up, on the ground).
* ``home_enu`` is the map position of that origin (the map-origin-to-home offset).
  A 2-D scene's home is its start cell's centre at z = 0.
* Yaw in NED is clockwise from North; yaw in ENU is counter-clockwise from East.

Every ``*_to_*`` function has its inverse next to it; the tests check the round trips.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.geo import as_xyz

__all__ = [
    "EARTH_RADIUS",
    "enu_to_ned",
    "ned_to_enu",
    "enu_vector_to_ned",
    "ned_vector_to_enu",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
    "wrap_angle",
    "bearing_ned",
    "GeoOrigin",
    "ned_to_geodetic",
    "geodetic_to_ned",
    "LocalFrame",
    "scene_home_enu",
    "scene_path_enu",
    "scene_poi_enu",
]

#: Mean Earth radius, metres (flat-Earth approximation around the origin).
EARTH_RADIUS = 6_371_000.0


def enu_vector_to_ned(v) -> np.ndarray:
    """A direction or velocity (no offset): ENU ``(e, n, u)`` -> NED ``(n, e, -u)``.
    Accepts one vector or an ``(n, 3)`` array; 2-D input gets ``u = 0``."""
    a = as_xyz(v)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def ned_vector_to_enu(v) -> np.ndarray:
    """Inverse of :func:`enu_vector_to_ned`."""
    a = as_xyz(v)
    return np.stack([a[..., 1], a[..., 0], -a[..., 2]], axis=-1)


def enu_to_ned(p_enu, home_enu=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Map ENU point(s), metres -> local NED relative to home, metres."""
    return enu_vector_to_ned(as_xyz(p_enu) - as_xyz(home_enu))


def ned_to_enu(p_ned, home_enu=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Local NED point(s) relative to home, metres -> map ENU, metres."""
    return ned_vector_to_enu(p_ned) + as_xyz(home_enu)


def wrap_angle(angle: float) -> float:
    """``angle`` (radians) wrapped into [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def yaw_enu_to_ned(yaw_enu: float) -> float:
    """Heading in radians, counter-clockwise from East -> clockwise from North,
    wrapped to [-pi, pi)."""
    return wrap_angle(math.pi / 2 - yaw_enu)


def yaw_ned_to_enu(yaw_ned: float) -> float:
    """Inverse of :func:`yaw_enu_to_ned` (the map is its own inverse)."""
    return wrap_angle(math.pi / 2 - yaw_ned)


def bearing_ned(from_ned, to_ned) -> float | None:
    """NED yaw (radians, clockwise from North) that points from one point to another in
    the horizontal plane, or ``None`` when they are (nearly) on one vertical."""
    d = as_xyz(to_ned) - as_xyz(from_ned)
    if math.hypot(d[0], d[1]) < 1e-6:
        return None
    return math.atan2(d[1], d[0])


@dataclass(frozen=True)
class GeoOrigin:
    """Geodetic position of the local NED origin (degrees, metres above mean sea level).
    The default is PX4 SITL's usual home."""

    latitude: float = 47.397742
    longitude: float = 8.545594
    altitude: float = 488.0


def ned_to_geodetic(p_ned, origin: GeoOrigin) -> tuple[float, float, float]:
    """Local NED point, metres -> (latitude deg, longitude deg, altitude m AMSL),
    flat-Earth around ``origin`` (exact enough over a few hundred metres)."""
    n, e, d = (float(c) for c in as_xyz(p_ned))
    lat = origin.latitude + math.degrees(n / EARTH_RADIUS)
    lon = origin.longitude + math.degrees(e / (EARTH_RADIUS * math.cos(math.radians(origin.latitude))))
    return lat, lon, origin.altitude - d


def geodetic_to_ned(latitude: float, longitude: float, altitude: float, origin: GeoOrigin) -> np.ndarray:
    """Inverse of :func:`ned_to_geodetic`."""
    n = math.radians(latitude - origin.latitude) * EARTH_RADIUS
    e = math.radians(longitude - origin.longitude) * EARTH_RADIUS * math.cos(math.radians(origin.latitude))
    return np.array([n, e, origin.altitude - altitude])


@dataclass(frozen=True)
class LocalFrame:
    """The vehicle's local NED frame placed in the map: ``home_enu`` is where the local
    origin sits in map ENU (metres)."""

    home_enu: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def to_ned(self, p_enu) -> np.ndarray:
        """Map ENU point(s) -> local NED."""
        return enu_to_ned(p_enu, self.home_enu)

    def to_enu(self, p_ned) -> np.ndarray:
        """Local NED point(s) -> map ENU."""
        return ned_to_enu(p_ned, self.home_enu)


def scene_home_enu(scene) -> tuple[float, float, float]:
    """Where a vehicle standing in a scene's start cell has its home (map ENU, metres).

    In a 2-D scene: the start cell's centre on the ground, z = 0. In a 3-D scene: the
    start cell's centre, lowered to just above the cell's floor (0.45 cells), so the
    vehicle stands inside its start cell and a take-off of 0.45 cells reaches the centre.
    """
    c = np.asarray(scene.cell_to_world(scene.start), dtype=np.float64)
    if len(c) == 2:
        return float(c[0]), float(c[1]), 0.0
    return float(c[0]), float(c[1]), float(c[2] - 0.45 * scene.resolution)


def scene_path_enu(points, scene) -> np.ndarray:
    """A plan's world points as an ``(n, 3)`` map ENU path: a 2-D plan flies at the
    scene's nominal ``altitude`` (metres above the map origin)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise ValueError(f"expected an (n, 2) or (n, 3) array of points, got shape {pts.shape}")
    if pts.shape[1] == 2:
        pts = np.column_stack([pts, np.full(len(pts), float(scene.altitude))])
    return pts


def scene_poi_enu(scene) -> np.ndarray | None:
    """The scene's point of interest in map ENU (a 2-D POI at the nominal altitude)."""
    if scene.poi is None:
        return None
    p = np.asarray(scene.poi.position, dtype=np.float64)
    return np.array([p[0], p[1], float(scene.altitude)]) if len(p) == 2 else p
