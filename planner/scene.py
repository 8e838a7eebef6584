"""The ``vantage.scene/1`` format: one planning problem, as plain data and as arrays.

:func:`scene_from_dict` checks a decoded JSON object field by field and returns a
:class:`Scene`; :func:`scene_to_dict` is its inverse. Reading files and bundled scenes
is the caller's business (``mission.scenes``): this module does no I/O.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .config import RewardConfig, RiskConfig
from .errors import SceneError
from .geo import GeoReference
from .grid import CONNECTIVITIES, Grid

__all__ = [
    "FORMAT",
    "DEFAULT_MAX_CELLS",
    "DEFAULT_ALTITUDE",
    "MIN_RESOLUTION",
    "MAX_RESOLUTION",
    "MAX_COORDINATE",
    "MAX_EXTENT",
    "MAX_ALTITUDE",
    "POI_MIN_MARGIN",
    "MAX_REWARD",
    "Poi",
    "TetherSpec",
    "Scene",
    "scene_from_dict",
    "scene_to_dict",
    "occupancy_to_rows",
    "occupancy_from_rows",
    "encode_occupancy",
    "decode_occupancy",
]

FORMAT = "vantage.scene/1"
#: Largest grid accepted unless the caller says otherwise (cells).
DEFAULT_MAX_CELLS = 1_000_000
#: Nominal flight altitude of a 2-D scene, metres above the map origin (the paper's
#: physical demonstration flew at about this height).
DEFAULT_ALTITUDE = 1.5

# -- the physical envelope (docs/scene-format.md, docs/reliability.md "Input envelope") ----
# Every scene, from a file or from the wire, is checked against these before anything is
# built from it: a value outside them is a typo or an attack, and left in it makes the
# service allocate without bound (a 1e-300 m resolution), overflow (an origin of 1.7e308,
# a reward of 1e308) or fly where it must not (an altitude typed in centimetres).

#: Finest resolution accepted, metres per cell: no occupancy sensor a tethered drone carries
#: resolves less than a millimetre.
MIN_RESOLUTION = 1e-3
#: Coarsest resolution accepted, metres per cell: a 100 m cell is larger than the whole
#: space a tethered drone flies in.
MAX_RESOLUTION = 100.0
#: Largest |coordinate| of a map origin, metres: admits UTM-style coordinates (northings
#: below 10,000 km), where float64 still resolves 2 nanometres.
MAX_COORDINATE = 1e7
#: Largest extent of a map along any axis (cells x resolution), metres.
MAX_EXTENT = 1e5
#: Highest flight altitude accepted, metres above the map origin: the ceiling of small
#: drones in most airspace (EU open category, FAA part 107: 120 m / 400 ft).
MAX_ALTITUDE = 120.0
#: A POI may lie at most one map diagonal, and never less than this many metres, outside the
#: map's box: farther away it cannot be seen from the map, and the line-of-sight sampler's
#: work grows with the distance.
POI_MIN_MARGIN = 10.0
#: Largest reward of one cell. The discounted reward of any path is at most (number of
#: cells) x this (1e12 for a million cells), and its utility that over the risk floor: far
#: below the largest float (1.8e308), so no sum, product or ratio of rewards overflows.
MAX_REWARD = 1e6


@dataclass(frozen=True)
class Poi:
    """Point of interest: world position (ENU, metres) and optional facing direction."""

    position: tuple[float, ...]
    facing: tuple[float, ...] | None = None


@dataclass(frozen=True)
class TetherSpec:
    """Tether fixed at ``anchor`` (cell), at most ``max_length`` metres, laid along the
    polyline anchor -> ``contacts`` (cells, anchor side first) -> start (in 3-D the cells
    are the estimate's contact points); in 3-D ``bound_contacts``, when given, are the
    cells of the bounding curve anchor -> bound_contacts -> start the tether was laid and
    flown along (:attr:`planner.tether.TetherReplay.bound_contacts`), which the bound
    starts from instead; in 3-D ``reserve`` is the way home the vehicle owes already from
    the start (metres: the flown route back to the home, which it returns along,
    :attr:`planner.tether.TetherReplay.reserve`), which a plan's way back adds to where
    the bound is the route (docs/risk-model.md, "3-D: the bound")."""

    anchor: tuple[int, ...]
    max_length: float
    contacts: tuple[tuple[int, ...], ...] = ()
    bound_contacts: tuple[tuple[int, ...], ...] = ()
    reserve: float = 0.0

    @property
    def bound_polyline(self) -> tuple[tuple[int, ...], ...]:
        """The cells of the bounding curve between the anchor and the start:
        ``bound_contacts`` if given, else ``contacts``."""
        return self.bound_contacts or self.contacts


@dataclass(frozen=True, eq=False)
class Scene:
    """One planning problem. Build it with :func:`scene_from_dict` or directly from
    arrays (then call :meth:`validate`).

    Attributes
    ----------
    blocked : ndarray of bool
        ``True`` where a cell is occupied, shape ``(nx, ny)`` or ``(nx, ny, nz)``.
    resolution : float
        Metres per cell.
    origin : tuple of float
        World position (ENU, metres) of the centre of cell (0, 0[, 0]).
    start : tuple of int
        The vehicle's cell.
    rewards : ndarray of float or None
        Viewpoint quality per cell (>= 0); ``None`` means "derive from ``poi``".
    geo : GeoReference or None
        The WGS-84 position of the map frame's ENU origin (the point at ENU (0, 0[, 0]),
        not cell 0's centre), for geodetic exports; ``None`` when the map is not placed
        on the Earth.
    """

    blocked: np.ndarray
    resolution: float = 1.0
    origin: tuple[float, ...] | None = None
    start: tuple[int, ...] = (0, 0)
    connectivity: int = 4
    gamma: float = 0.9
    rewards: np.ndarray | None = None
    poi: Poi | None = None
    risk: RiskConfig = field(default_factory=RiskConfig)
    reward_config: RewardConfig = field(default_factory=RewardConfig)
    tether: TetherSpec | None = None
    altitude: float = DEFAULT_ALTITUDE
    geo: GeoReference | None = None
    name: str = ""
    description: str = ""

    # -- derived -----------------------------------------------------------------------
    @property
    def ndim(self) -> int:
        return self.blocked.ndim

    @property
    def shape(self) -> tuple[int, ...]:
        return self.blocked.shape

    @cached_property
    def origin_array(self) -> np.ndarray:
        if self.origin is None:
            return np.zeros(self.ndim)
        return np.asarray(self.origin, dtype=np.float64)

    @cached_property
    def grid(self) -> Grid:
        return Grid(self.blocked, self.connectivity)

    @cached_property
    def risk_params(self) -> RiskConfig:
        """The risk config with resolution-scaled defaults filled in."""
        return self.risk.resolved(self.resolution)

    @cached_property
    def viewpoint_quality(self) -> np.ndarray:
        """Reward per cell: the given ``rewards``, else derived from the POI, else zero.
        Blocked cells are 0."""
        from .reward import poi_rewards

        if self.rewards is not None:
            q = np.asarray(self.rewards, dtype=np.float64).copy()
        elif self.poi is not None:
            q = poi_rewards(self)
        else:
            q = np.zeros(self.shape)
        q[self.blocked] = 0.0
        return q

    def cell_to_world(self, cell) -> np.ndarray:
        """World position (ENU, metres) of a cell's centre."""
        return self.origin_array + self.resolution * np.asarray(cell, dtype=np.float64)

    def world_to_cell(self, point) -> tuple[int, ...]:
        """The cell containing a world point (ENU, metres); may lie outside the grid."""
        rel = (np.asarray(point, dtype=np.float64)[: self.ndim] - self.origin_array) / self.resolution
        return tuple(int(v) for v in np.floor(rel + 0.5))

    def with_start(self, start, contacts=None, bound_contacts=None, reserve=None) -> Scene:
        """The same scene with the vehicle at another cell (and the tether's contact
        points, bounding curve and reserve as given, metres: a replay's
        ``scene_contacts``, ``bound_contacts`` and ``reserve``), validated. New ``contacts``
        or ``bound_contacts`` drop what is not given of the old bounding curve and
        reserve, which ended at the old start."""
        tether = self.tether
        if tether is not None and (contacts is not None or bound_contacts is not None or reserve is not None):
            changes = {"bound_contacts": tuple(tuple(c) for c in (bound_contacts or ())),
                       "reserve": float(reserve or 0.0)}
            if contacts is not None:
                changes["contacts"] = tuple(tuple(c) for c in contacts)
            tether = dataclasses.replace(tether, **changes)
        scene = dataclasses.replace(self, start=tuple(int(c) for c in start), tether=tether)
        scene.validate()
        return scene

    def validate(self, max_cells: int = DEFAULT_MAX_CELLS) -> Scene:
        """Check the arrays' consistency; raise :class:`SceneError` naming the field."""
        b = self.blocked
        if b.ndim not in (2, 3):
            raise SceneError("occupancy", f"must be 2-D or 3-D, got {b.ndim}-D")
        if min(b.shape) < 1:
            raise SceneError("occupancy", f"must have at least one cell per axis, got shape {b.shape}")
        if b.size > max_cells:
            raise SceneError("occupancy", f"{b.size} cells exceed the limit of {max_cells}")
        if not (isinstance(self.resolution, (int, float)) and math.isfinite(self.resolution)) or self.resolution <= 0:
            raise SceneError("resolution", f"must be a number > 0, got {self.resolution!r}")
        if not MIN_RESOLUTION <= self.resolution <= MAX_RESOLUTION:
            raise SceneError("resolution", f"must be within [{MIN_RESOLUTION:g}, {MAX_RESOLUTION:g}] metres per cell, "
                             f"got {self.resolution!r}")
        if self.origin is not None and (len(self.origin) != b.ndim or not all(math.isfinite(v) for v in self.origin)):
            raise SceneError("origin", f"must be {b.ndim} finite numbers, got {list(self.origin)!r}")
        for k, v in enumerate(self.origin or ()):
            if abs(v) > MAX_COORDINATE:
                raise SceneError(f"origin[{k}]", f"must be within +-{MAX_COORDINATE:g} m, got {v!r}")
        for axis, n in zip("xyz", b.shape):
            if n * self.resolution > MAX_EXTENT:
                raise SceneError("resolution", f"the map spans {n * self.resolution:g} m along {axis} ({n} cells of "
                                 f"{self.resolution!r} m), more than {MAX_EXTENT:g} m")
        if self.connectivity not in CONNECTIVITIES[b.ndim]:
            allowed = " or ".join(map(str, CONNECTIVITIES[b.ndim]))
            raise SceneError("connectivity", f"must be {allowed} in {b.ndim}-D, got {self.connectivity!r}")
        if not (isinstance(self.gamma, (int, float)) and 0 <= self.gamma <= 1):
            raise SceneError("gamma", f"must be in [0, 1], got {self.gamma!r}")
        _check_cell("start", self.start, b)
        if self.rewards is not None:
            r = np.asarray(self.rewards)
            if r.shape != b.shape:
                raise SceneError("rewards", f"shape {r.shape} does not match occupancy shape {b.shape}")
            bad = ~np.isfinite(r) | (r < 0) | (r > MAX_REWARD)
            if bad.any():
                where = tuple(int(c) for c in np.argwhere(bad)[0])
                raise SceneError("rewards", f"cell {list(where)} is {r[where]!r}; rewards must be finite, >= 0 and "
                                 f"<= {MAX_REWARD:g}")
        if self.poi is not None:
            if len(self.poi.position) != b.ndim and not (b.ndim == 2 and len(self.poi.position) == 3):
                raise SceneError("poi.position", f"must have {b.ndim} coordinates, got {list(self.poi.position)!r}")
            if self.poi.facing is not None:
                f = np.asarray(self.poi.facing, dtype=np.float64)
                if len(f) not in (b.ndim, 3) or not np.all(np.isfinite(f)) or not np.any(f[:2] if b.ndim == 2 else f):
                    raise SceneError("poi.facing", f"must be a non-zero direction, got {list(self.poi.facing)!r}")
                if np.any(np.abs(f) > MAX_COORDINATE):
                    raise SceneError("poi.facing", f"components must be within +-{MAX_COORDINATE:g} (a direction; "
                                     f"its length does not matter), got {list(self.poi.facing)!r}")
            self._check_poi_distance()
        risk = self.risk_params
        for name, message in risk.validate():
            raise SceneError(f"risk.{name}", message)
        if not (isinstance(self.altitude, (int, float)) and math.isfinite(self.altitude)):
            raise SceneError("altitude", f"must be a finite number of metres, got {self.altitude!r}")
        if not self.altitude > 0:
            raise SceneError("altitude", f"must be > 0 m above the map origin, got {self.altitude!r}")
        if self.tether is not None:
            self._check_tether(b)
        if self.altitude > MAX_ALTITUDE:
            raise SceneError("altitude", f"must be <= {MAX_ALTITUDE:g} m above the map origin, got {self.altitude!r}")
        if self.geo is not None:
            self.geo.validate()
        return self

    def _check_tether(self, b: np.ndarray) -> None:
        """The tether's anchor, length and contacts, and its shape at the start (part of
        :meth:`validate`)."""
        t = self.tether
        _check_cell("tether.anchor", t.anchor, b)
        if not (isinstance(t.max_length, (int, float)) and math.isfinite(t.max_length)) or t.max_length <= 0:
            raise SceneError("tether.max_length", f"must be a number of metres > 0, got {t.max_length!r}")
        if t.max_length > MAX_EXTENT:
            raise SceneError("tether.max_length", f"must be <= {MAX_EXTENT:g} m, got {t.max_length!r}")
        if b.ndim == 2 and self.altitude > t.max_length:
            # the anchor is on the ground: a tether shorter than the flight altitude
            # cannot reach it (an altitude typed in centimetres, say)
            raise SceneError("altitude", f"{self.altitude!r} m is above the tether's max_length of "
                             f"{t.max_length!r} m; the vehicle could not reach it")
        for k, c in enumerate(t.contacts):
            _check_cell(f"tether.contacts[{k}]", c, b)
        if t.bound_contacts and b.ndim == 2:
            raise SceneError("tether.bound_contacts", "is for 3-D scenes only: a 2-D tether is exact (give its "
                             "shape in tether.contacts)")
        for k, c in enumerate(t.bound_contacts):
            _check_cell(f"tether.bound_contacts[{k}]", c, b)
        if not (isinstance(t.reserve, (int, float)) and math.isfinite(t.reserve)) or t.reserve < 0:
            raise SceneError("tether.reserve", f"must be a number of metres >= 0, got {t.reserve!r}")
        if t.reserve and b.ndim == 2:
            raise SceneError("tether.reserve", "is for 3-D scenes only: a 2-D tether is exact, and coming back "
                             "along the flown path never makes it longer than it was there")
        from .tether import TetherModel

        try:
            replay = TetherModel.for_scene(self, b).replay([self.start], t.contacts, bound_contacts=t.bound_polyline,
                                                           reserve=t.reserve)
        except ValueError as e:
            raise SceneError("tether", f"{e}; the tether's shape at the start is unknown") from None
        length = replay.longest_bound
        if length > t.max_length + 1e-9:
            what = "the tether" if b.ndim == 2 else "the tether's bound"
            raise SceneError(
                "tether.max_length",
                f"{what} at the start is already {length:.3f} m, beyond {t.max_length} m",
            )
        home = replay.longest_home_bound
        if home > t.max_length + 1e-9:
            raise SceneError("tether.reserve", f"the tether's bound at the start, {length:.3f} m, and the way home, "
                             f"{t.reserve:.3f} m, make {home:.3f} m, beyond {t.max_length} m: the vehicle could "
                             "not come back")

    def _check_poi_distance(self) -> None:
        """The POI lies within :data:`MAX_COORDINATE` and at most one map diagonal (at
        least :data:`POI_MIN_MARGIN`) from the map's box (a 2-D map's box spans heights
        from the origin to the flight altitude)."""
        p = np.asarray(self.poi.position, dtype=np.float64)
        limit = 2 * MAX_COORDINATE
        for k, v in enumerate(p):
            if not math.isfinite(v) or abs(v) > limit:
                raise SceneError("poi.position", f"coordinate {k} must be finite and within +-{limit:g} m, "
                                 f"got {list(self.poi.position)!r}")
        half = 0.5 * self.resolution
        lo = self.origin_array - half
        hi = self.origin_array + self.resolution * (np.asarray(self.shape) - 1) + half
        if self.ndim == 2 and len(p) == 3:
            lo, hi = np.append(lo, 0.0), np.append(hi, self.altitude)
        p = p[: len(lo)]
        outside = float(np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0)))
        margin = max(float(np.linalg.norm(hi[: self.ndim] - lo[: self.ndim])), POI_MIN_MARGIN)
        if outside > margin:
            raise SceneError("poi.position", f"{list(self.poi.position)!r} is {outside:.4g} m outside the map, more "
                             f"than {margin:.4g} m (one map diagonal, at least {POI_MIN_MARGIN:g} m)")


def _check_cell(name: str, cell, blocked: np.ndarray) -> None:
    if (
        not isinstance(cell, (tuple, list))
        or len(cell) != blocked.ndim
        or not all(isinstance(c, (int, np.integer)) and not isinstance(c, bool) for c in cell)
    ):
        raise SceneError(name, f"must be a cell index of {blocked.ndim} integers, got {cell!r}")
    if not all(0 <= c < n for c, n in zip(cell, blocked.shape)):
        raise SceneError(name, f"cell {list(cell)} is outside the grid of shape {list(blocked.shape)}")
    if blocked[tuple(cell)]:
        raise SceneError(name, f"cell {list(cell)} is blocked")


# -- decoding ----------------------------------------------------------------------------

_TOP_FIELDS = {
    "format", "name", "description", "resolution", "origin", "occupancy", "rewards", "poi",
    "start", "connectivity", "gamma", "risk", "reward", "tether", "altitude", "geo",
}

_GEO_FIELDS = ("latitude", "longitude", "altitude")


def _number(name, value, *, integer=False):
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if integer:
        ok = ok and float(value).is_integer()
    if not ok or not math.isfinite(value):
        kind = "an integer" if integer else "a finite number"
        raise SceneError(name, f"must be {kind}, got {value!r}")
    return int(value) if integer else float(value)


def _numbers(name, value, length=None):
    if not isinstance(value, (list, tuple)) or (length is not None and len(value) not in length):
        want = f" of {' or '.join(map(str, length))}" if length else ""
        raise SceneError(name, f"must be a list{want} numbers, got {value!r}")
    return tuple(_number(f"{name}[{k}]", v) for k, v in enumerate(value))


def _cell(name, value):
    if not isinstance(value, (list, tuple)) or len(value) not in (2, 3):
        raise SceneError(name, f"must be a cell index [i, j] or [i, j, k], got {value!r}")
    return tuple(_number(f"{name}[{k}]", v, integer=True) for k, v in enumerate(value))


def occupancy_to_rows(blocked) -> list[str]:
    """A 2-D occupancy grid as the scene format's text rows: ``'#'`` blocked, ``'.'`` free.

    Row ``i`` holds the cells ``blocked[i, :]`` (one character per cell). The inverse of
    :func:`occupancy_from_rows`.

    >>> occupancy_to_rows(np.array([[True, False], [False, False]]))
    ['#.', '..']
    """
    blocked = np.asarray(blocked, dtype=bool)
    if blocked.ndim != 2:
        raise ValueError(f"text rows hold a 2-D grid, got {blocked.ndim}-D")
    # one byte per cell, then a string per row: the same text, ~50x faster on big maps
    chars = np.where(blocked, ord("#"), ord(".")).astype(np.uint8)
    return [row.tobytes().decode("ascii") for row in chars]


def occupancy_from_rows(rows) -> np.ndarray:
    """The boolean grid (True blocked) of the scene format's text rows.

    Raises
    ------
    SceneError
        ``occupancy`` when the rows differ in length, ``occupancy[i]`` naming a character
        other than ``'#'`` or ``'.'``.

    >>> occupancy_from_rows(["#.", ".."]).tolist()
    [[True, False], [False, False]]
    """
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise SceneError("occupancy", f"rows must have equal length, got lengths {sorted(widths)}")
    for i, row in enumerate(rows):
        bad = set(row) - {"#", "."}
        if bad:
            raise SceneError(f"occupancy[{i}]", f"unknown cell character {sorted(bad)[0]!r}; use '#' or '.'")
    return np.array([[ch == "#" for ch in row] for row in rows], dtype=bool)


def encode_occupancy(blocked) -> list:
    """The scene format's ``occupancy`` value of a grid: text rows in 2-D
    (:func:`occupancy_to_rows`), nested 0/1 lists in 3-D."""
    blocked = np.asarray(blocked, dtype=bool)
    return occupancy_to_rows(blocked) if blocked.ndim == 2 else blocked.astype(int).tolist()


def decode_occupancy(value) -> np.ndarray:
    """The boolean grid of an ``occupancy`` value in either form (text rows or nested
    0/1 lists), without the scene's checks of the 0/1 form (:func:`scene_from_dict`
    checks them); the inverse of :func:`encode_occupancy`.

    Raises
    ------
    SceneError, ValueError, TypeError
        When the value is not a grid.
    """
    if value and isinstance(value[0], str):
        return occupancy_from_rows(value)
    return np.array(value, dtype=bool)


def _occupancy(value) -> np.ndarray:
    if isinstance(value, list) and value and all(isinstance(r, str) for r in value):
        return occupancy_from_rows(value)
    try:
        arr = np.array(value, dtype=object)
    except (ValueError, TypeError):
        arr = None
    if arr is None or arr.ndim not in (2, 3) or arr.size == 0:
        raise SceneError("occupancy", "must be a list of strings ('#' blocked, '.' free) or nested 0/1 lists of "
                         f"equal lengths in 2-D or 3-D, got {_short(value)}")
    flat = arr.ravel()
    for k, v in enumerate(flat):
        if v not in (0, 1) or isinstance(v, float) and not v.is_integer():
            where = [int(c) for c in np.unravel_index(k, arr.shape)]
            raise SceneError("occupancy", f"cell {where} is {v!r}; cells must be 0 (free) or 1 (blocked)")
    return arr.astype(np.int64).astype(bool)


def _short(value, n=60):
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."


def _rewards(value, shape) -> np.ndarray:
    try:
        arr = np.array(value, dtype=object)
    except (ValueError, TypeError):
        raise SceneError("rewards", f"must be nested lists of numbers of shape {list(shape)}") from None
    if arr.shape != shape:
        raise SceneError("rewards", f"shape {list(arr.shape)} does not match occupancy shape {list(shape)}")
    out = np.zeros(shape)
    for k, v in enumerate(arr.ravel()):
        where = [int(c) for c in np.unravel_index(k, shape)]
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise SceneError("rewards", f"cell {where} is {v!r}; rewards must be numbers")
        if not math.isfinite(v) or v < 0 or v > MAX_REWARD:
            raise SceneError("rewards", f"cell {where} is {v!r}; rewards must be finite, >= 0 and <= {MAX_REWARD:g}")
        out.flat[k] = v
    return out


def _config(cls, name, value, resolution):
    if value is None:
        return cls()
    if not isinstance(value, dict):
        raise SceneError(name, f"must be an object, got {_short(value)}")
    known = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, v in value.items():
        if key not in known:
            raise SceneError(f"{name}.{key}", f"unknown field; known fields: {', '.join(known)}")
        if key == "combination":
            if not isinstance(v, str):
                raise SceneError(f"{name}.{key}", f"must be a string, got {v!r}")
            kwargs[key] = v
        elif key == "angle_table":
            if not isinstance(v, list) or len(v) < 2 or not all(isinstance(p, list) and len(p) == 2 for p in v):
                raise SceneError(f"{name}.{key}", f"must be a list of [degrees, score] pairs, got {_short(v)}")
            table = tuple((_number(f"{name}.{key}", a), _number(f"{name}.{key}", s)) for a, s in v)
            angles = [a for a, _ in table]
            if angles != sorted(angles) or angles[0] < 0 or angles[-1] > 180 or any(s < 0 for _, s in table):
                raise SceneError(f"{name}.{key}", "angles must rise within [0, 180] and scores be >= 0")
            kwargs[key] = table
        else:
            kwargs[key] = _number(f"{name}.{key}", v)
    return cls(**kwargs)


def scene_from_dict(data, *, max_cells: int = DEFAULT_MAX_CELLS, name: str | None = None) -> Scene:
    """Decode and check a ``vantage.scene/1`` object.

    Parameters
    ----------
    data : dict
        The decoded JSON.
    max_cells : int
        Largest grid accepted, cells.
    name : str, optional
        Name to give the scene when the data has none.

    Raises
    ------
    SceneError
        Naming the first offending field and its value.
    """
    if not isinstance(data, dict):
        raise SceneError("scene", f"must be a JSON object, got {_short(data)}")
    fmt = data.get("format")
    if fmt != FORMAT:
        raise SceneError("format", f"must be {FORMAT!r}, got {fmt!r}")
    for key in data:
        if key not in _TOP_FIELDS:
            raise SceneError(key, f"unknown field; known fields: {', '.join(sorted(_TOP_FIELDS))}")
    if "occupancy" not in data:
        raise SceneError("occupancy", "is required")
    # Check the size before building anything proportional to it.
    _precheck_size(data["occupancy"], max_cells)
    blocked = _occupancy(data["occupancy"])
    if blocked.size > max_cells:
        raise SceneError("occupancy", f"{blocked.size} cells exceed the limit of {max_cells}")
    if "resolution" not in data:
        raise SceneError("resolution", "is required (metres per cell)")
    resolution = _number("resolution", data["resolution"])
    if resolution <= 0:
        raise SceneError("resolution", f"must be > 0 metres per cell, got {data['resolution']!r}")
    origin = _numbers("origin", data["origin"], (blocked.ndim,)) if "origin" in data else None
    if "start" not in data:
        raise SceneError("start", "is required (the vehicle's cell)")
    start = _cell("start", data["start"])
    default_conn = 8 if blocked.ndim == 2 else 26
    connectivity = _number("connectivity", data.get("connectivity", default_conn), integer=True)
    gamma = _number("gamma", data.get("gamma", 0.9))
    rewards = _rewards(data["rewards"], blocked.shape) if data.get("rewards") is not None else None
    poi = None
    if data.get("poi") is not None:
        p = data["poi"]
        if not isinstance(p, dict) or "position" not in p:
            raise SceneError("poi", f"must be an object with a position, got {_short(p)}")
        for key in p:
            if key not in ("position", "facing"):
                raise SceneError(f"poi.{key}", "unknown field; known fields: position, facing")
        position = _numbers("poi.position", p["position"], (2, 3))
        facing = _numbers("poi.facing", p["facing"], (2, 3)) if p.get("facing") is not None else None
        poi = Poi(position, facing)
    risk = _config(RiskConfig, "risk", data.get("risk"), resolution)
    reward_config = _config(RewardConfig, "reward", data.get("reward"), resolution)
    tether = None
    if data.get("tether") is not None:
        t = data["tether"]
        if not isinstance(t, dict):
            raise SceneError("tether", f"must be an object, got {_short(t)}")
        for key in t:
            if key not in ("anchor", "max_length", "contacts", "bound_contacts", "reserve"):
                raise SceneError(f"tether.{key}",
                                 "unknown field; known fields: anchor, max_length, contacts, bound_contacts, reserve")
        if "max_length" not in t:
            raise SceneError("tether.max_length", "is required (metres)")
        anchor = _cell("tether.anchor", t["anchor"]) if t.get("anchor") is not None else start
        contacts = t.get("contacts", [])
        if not isinstance(contacts, list):
            raise SceneError("tether.contacts", f"must be a list of cells, got {_short(contacts)}")
        contacts = tuple(_cell(f"tether.contacts[{k}]", c) for k, c in enumerate(contacts))
        bound_contacts = t.get("bound_contacts", [])
        if not isinstance(bound_contacts, list):
            raise SceneError("tether.bound_contacts", f"must be a list of cells, got {_short(bound_contacts)}")
        bound_contacts = tuple(_cell(f"tether.bound_contacts[{k}]", c) for k, c in enumerate(bound_contacts))
        reserve = _number("tether.reserve", t.get("reserve", 0.0))
        tether = TetherSpec(anchor, _number("tether.max_length", t["max_length"]), contacts, bound_contacts, reserve)
    altitude = _number("altitude", data.get("altitude", DEFAULT_ALTITUDE))
    if blocked.ndim == 3 and "altitude" in data:
        # 3-D scenes fly their cells' heights; an altitude given anyway must be one of them
        top = (blocked.shape[2] - 0.5) * resolution
        if altitude > top:
            raise SceneError("altitude", f"{altitude!r} m is above the 3-D map's top at {top:g} m over the origin")
    geo = _geo(data["geo"]) if data.get("geo") is not None else None
    text = data.get("name", name or "")
    if not isinstance(text, str):
        raise SceneError("name", f"must be a string, got {_short(text)}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise SceneError("description", f"must be a string, got {_short(description)}")
    scene = Scene(
        blocked=blocked, resolution=resolution, origin=origin, start=start,
        connectivity=connectivity, gamma=gamma, rewards=rewards, poi=poi, risk=risk,
        reward_config=reward_config, tether=tether, altitude=altitude, geo=geo, name=text,
        description=description,
    )
    return scene.validate(max_cells=max_cells)


def _geo(value) -> GeoReference:
    """The ``geo`` object: the WGS-84 latitude, longitude (degrees) and altitude (metres)
    of the map's ENU origin, every field required and checked."""
    if not isinstance(value, dict):
        raise SceneError("geo", f"must be an object with latitude, longitude and altitude, got {_short(value)}")
    for key in value:
        if key not in _GEO_FIELDS:
            raise SceneError(f"geo.{key}", f"unknown field; known fields: {', '.join(_GEO_FIELDS)}")
    for key in _GEO_FIELDS:
        if key not in value:
            unit = "metres" if key == "altitude" else "degrees"
            raise SceneError(f"geo.{key}", f"is required ({unit}, WGS-84, of the map's ENU origin)")
    return GeoReference(*(_number(f"geo.{k}", value[k]) for k in _GEO_FIELDS)).validate()


def _precheck_size(value, max_cells):
    """Reject an oversized occupancy from its outer lengths, before decoding it."""
    size = 1
    probe = value
    for _ in range(3):
        if isinstance(probe, (list, str)) and len(probe) > 0:
            size *= len(probe)
            probe = probe[0]
        else:
            break
    if size > max_cells:
        raise SceneError("occupancy", f"{size} cells exceed the limit of {max_cells}")


def scene_to_dict(scene: Scene) -> dict:
    """Encode a scene as a ``vantage.scene/1`` object (the inverse of
    :func:`scene_from_dict`; 2-D occupancy is written as strings)."""
    occupancy = encode_occupancy(scene.blocked)
    out = {"format": FORMAT}
    if scene.name:
        out["name"] = scene.name
    if scene.description:
        out["description"] = scene.description
    out.update(
        resolution=scene.resolution,
        origin=[float(v) for v in scene.origin_array],
        occupancy=occupancy,
        start=list(scene.start),
        connectivity=scene.connectivity,
        gamma=scene.gamma,
    )
    if scene.ndim == 2 or scene.altitude != DEFAULT_ALTITUDE:  # 3-D scenes fly their cells' heights
        out["altitude"] = scene.altitude
    if scene.rewards is not None:
        out["rewards"] = np.asarray(scene.rewards, dtype=float).tolist()
    if scene.poi is not None:
        out["poi"] = {"position": list(scene.poi.position)}
        if scene.poi.facing is not None:
            out["poi"]["facing"] = list(scene.poi.facing)
    risk = {f.name: getattr(scene.risk, f.name) for f in dataclasses.fields(RiskConfig)
            if getattr(scene.risk, f.name) != f.default}
    if risk:
        out["risk"] = risk
    reward = {}
    for f in dataclasses.fields(RewardConfig):
        v = getattr(scene.reward_config, f.name)
        if v != f.default:
            reward[f.name] = [list(p) for p in v] if f.name == "angle_table" else v
    if reward:
        out["reward"] = reward
    if scene.tether is not None:
        out["tether"] = {"anchor": list(scene.tether.anchor), "max_length": scene.tether.max_length}
        if scene.tether.contacts:
            out["tether"]["contacts"] = [list(c) for c in scene.tether.contacts]
        if scene.tether.bound_contacts:
            out["tether"]["bound_contacts"] = [list(c) for c in scene.tether.bound_contacts]
        if scene.tether.reserve:
            out["tether"]["reserve"] = scene.tether.reserve
    if scene.geo is not None:
        out["geo"] = scene.geo.to_dict()
    return out
