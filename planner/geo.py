"""WGS-84 geodetic coordinates of the map's ENU frame, as conversion pairs (no I/O).

A scene may carry a geo-reference (:class:`GeoReference`): the WGS-84 position of the
point at ENU ``(0, 0, 0)`` of its map frame (not of cell 0's centre, which sits at the
scene's ``origin``). East, North and Up are those of the ellipsoid's tangent plane at
that point. The conversions here are exact, not flat-Earth: ENU is rotated into
Earth-centred, Earth-fixed (ECEF) coordinates and ECEF is turned into latitude,
longitude and height by a fixed-point iteration run until it stops moving (below a
micrometre anywhere from the Earth's centre to far above it; the tests check a round
trip and points whose coordinates are known in closed form).

Heights are ellipsoidal heights in metres. A ground station reads the exported home
altitude as above mean sea level; the two differ by the geoid undulation (tens of
metres, nearly constant over a map), which cancels in the relative altitudes the
exported waypoints carry.

>>> ref = GeoReference(47.397742, 8.545594, 488.0)
>>> [round(float(v), 6) for v in enu_to_geodetic([0.0, 0.0, 10.0], ref)]
[47.397742, 8.545594, 498.0]
>>> [round(float(v), 6) for v in enu_to_geodetic([0.0, 111.2, 0.0], ref)]  # 0.001 degrees of latitude
[47.398742, 8.545594, 488.000971]
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import SceneError

__all__ = [
    "WGS84_A",
    "WGS84_F",
    "WGS84_E2",
    "GeoReference",
    "geodetic_to_ecef",
    "ecef_to_geodetic",
    "enu_to_geodetic",
    "as_xyz",
    "geodetic_to_enu",
]

#: WGS-84 semi-major axis, metres.
WGS84_A = 6_378_137.0
#: WGS-84 flattening.
WGS84_F = 1.0 / 298.257223563
#: WGS-84 first eccentricity squared.
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)

#: Largest |altitude| of a geo-reference, metres: from the Dead Sea shore (-430 m) to far
#: above any place a tethered drone is flown from; beyond it the value is a typo (feet,
#: millimetres) or garbage.
MAX_GEO_ALTITUDE = 1e5


@dataclass(frozen=True)
class GeoReference:
    """The WGS-84 position of the map's ENU origin.

    Attributes
    ----------
    latitude, longitude : float
        Degrees, in [-90, 90] and [-180, 180].
    altitude : float
        Height of the ENU origin, metres (ellipsoidal in the conversions; see the module
        docstring).
    """

    latitude: float
    longitude: float
    altitude: float = 0.0

    def validate(self) -> GeoReference:
        """Raise :class:`SceneError` naming ``geo.<field>`` and the value when a field is
        not a finite number in its range."""
        for name, low, high in (("latitude", -90.0, 90.0), ("longitude", -180.0, 180.0),
                                ("altitude", -MAX_GEO_ALTITUDE, MAX_GEO_ALTITUDE)):
            value = getattr(self, name)
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            if not ok:
                raise SceneError(f"geo.{name}", f"must be a finite number, got {value!r}")
            if not low <= value <= high:
                unit = "m" if name == "altitude" else "degrees"
                raise SceneError(f"geo.{name}", f"must be within [{low:g}, {high:g}] {unit}, got {value!r}")
        return self

    def to_dict(self) -> dict:
        """The scene format's ``geo`` object."""
        return {"latitude": float(self.latitude), "longitude": float(self.longitude),
                "altitude": float(self.altitude)}


def geodetic_to_ecef(latitude, longitude, height) -> np.ndarray:
    """Geodetic (degrees, degrees, metres) -> ECEF ``(x, y, z)`` metres; arrays of equal
    shape give an array of shape ``(..., 3)``.

    >>> geodetic_to_ecef(0.0, 0.0, 0.0).tolist()
    [6378137.0, 0.0, 0.0]
    """
    lat = np.radians(np.asarray(latitude, dtype=np.float64))
    lon = np.radians(np.asarray(longitude, dtype=np.float64))
    h = np.asarray(height, dtype=np.float64)
    sin_lat = np.sin(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)  # prime vertical radius
    x = (n + h) * np.cos(lat) * np.cos(lon)
    y = (n + h) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + h) * sin_lat
    return np.stack([x, y, z], axis=-1)


def ecef_to_geodetic(ecef) -> np.ndarray:
    """ECEF ``(x, y, z)`` metres (one point or ``(n, 3)``) -> ``(latitude, longitude,
    height)`` in degrees, degrees, metres, the inverse of :func:`geodetic_to_ecef`.

    The latitude is the fixed point of ``tan(lat) = (z + e2 N(lat) sin(lat)) / p``
    (``p`` the distance from the axis), which contracts by about e2 per step; the
    height is ``p cos(lat) + z sin(lat) - a sqrt(1 - e2 sin^2(lat))``, which stays exact at
    the poles, where ``p / cos(lat) - N`` would divide by zero.
    """
    xyz = np.asarray(ecef, dtype=np.float64)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    p = np.hypot(x, y)
    lon = np.arctan2(y, x)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    for _ in range(50):
        sin_lat = np.sin(lat)
        n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)
        new = np.arctan2(z + WGS84_E2 * n * sin_lat, p)
        done = np.all(np.abs(new - lat) < 1e-15)
        lat = new
        if done:
            break
    sin_lat, cos_lat = np.sin(lat), np.cos(lat)
    h = p * cos_lat + z * sin_lat - WGS84_A * np.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)
    return np.stack([np.degrees(lat), np.degrees(lon), h], axis=-1)


def _enu_axes(ref: GeoReference) -> np.ndarray:
    """Rows: the East, North and Up unit vectors at ``ref`` in ECEF."""
    lat, lon = math.radians(ref.latitude), math.radians(ref.longitude)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]])


def as_xyz(p) -> np.ndarray:
    """Points as float arrays of 3 coordinates (2-D points get z = 0)."""
    a = np.asarray(p, dtype=np.float64)
    if a.shape[-1] == 2:
        a = np.concatenate([a, np.zeros(a.shape[:-1] + (1,))], axis=-1)
    if a.shape[-1] != 3:
        raise ValueError(f"expected points with 2 or 3 coordinates, got shape {a.shape}")
    return a


def enu_to_geodetic(p_enu, ref: GeoReference) -> np.ndarray:
    """Map ENU point(s), metres (``(3,)`` or ``(n, 3)``; 2-D points get ``z = 0``) ->
    ``(latitude, longitude, height)`` degrees, degrees, metres, shaped alike."""
    origin = geodetic_to_ecef(ref.latitude, ref.longitude, ref.altitude)
    return ecef_to_geodetic(origin + as_xyz(p_enu) @ _enu_axes(ref))


def geodetic_to_enu(geodetic, ref: GeoReference) -> np.ndarray:
    """``(latitude, longitude, height)`` (one or ``(n, 3)``) -> map ENU metres, the
    inverse of :func:`enu_to_geodetic`."""
    g = np.asarray(geodetic, dtype=np.float64)
    ecef = geodetic_to_ecef(g[..., 0], g[..., 1], g[..., 2])
    origin = geodetic_to_ecef(ref.latitude, ref.longitude, ref.altitude)
    return (ecef - origin) @ _enu_axes(ref).T
