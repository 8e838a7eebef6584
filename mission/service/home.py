"""Where the vehicle's home is in the map: the sources that can say, their order, and
whether they agree.

The *home* is the map ENU position (metres) of the vehicle's local NED origin: where it
powered up, standing on the ground (:mod:`vehicle.frames`). Everything the service knows
of where the vehicle is in the map goes through it: the link turns the vehicle's local
position into map coordinates with it, and the first plan starts from its cell. A wrong
home flies a plan shifted by the error into whatever is there, so the service never
guesses one. It takes a home only from a source that says where the vehicle is
(:data:`SOURCES`, in order of precedence):

``--start``
    ``vantage serve --start X,Y[,Z]``: the operator, for this run.
``vehicle.home``
    The config: the operator, for this site.
``map``
    The map's ``start`` cell: its publisher (a ground robot carrying the vehicle knows
    where it launched it).
``pose``
    An accepted pose on the ``pose`` topic (external localisation) while the vehicle is
    on the ground, less the vehicle's own local position at that moment.
``gps``
    The vehicle's GPS position through the map's ``geo`` reference, less its local
    position, when the fix reports a horizontal uncertainty within one cell. A GPS fix
    does not say how high the floor is: in 3-D the home stands on the floor of its
    column (the lowest free cell).
``journal``
    The home in force before a restart (journaled); used only when no other source says
    anything, and, while the vehicle may be in the air, checked against them.

The first source in that order is the home. Every two sources must agree within one
cell (horizontally; vertically too where both state a height): when two disagree by more
than that, there is no home, and :attr:`Home.problem` says which two and by how much. A
home outside the map or in a blocked cell is no home either. Without a home the service
does not plan, refuses ``approve`` and says why (docs/mission.md, "The home").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["SOURCES", "HomeClaim", "Home", "HomeWatch", "locate", "gps_claim", "pose_claim", "floor_height"]

#: The sources of a home, in order of precedence (the first that says anything wins).
SOURCES = ("--start", "vehicle.home", "map", "pose", "gps", "journal")

#: How each source is named in a message to the operator.
_NAMES = {
    "--start": "the --start option",
    "vehicle.home": "vehicle.home in the config",
    "map": "the map's start",
    "pose": "the external pose",
    "gps": "the vehicle's GPS position",
    "journal": "the home before the restart",
}


@dataclass(frozen=True)
class HomeClaim:
    """One source's word on where the home is.

    Attributes
    ----------
    source : str
        One of :data:`SOURCES`.
    enu : tuple of float
        The home, map ENU metres.
    vertical : bool
        Whether the source states the height too (a GPS fix does not: its height is the
        floor's).
    """

    source: str
    enu: tuple[float, float, float]
    vertical: bool = True

    def __post_init__(self):
        if self.source not in SOURCES:
            raise ValueError(f"unknown home source {self.source!r}")

    def describe(self) -> str:
        return f"{_NAMES[self.source]} {_fmt(self.enu if self.vertical else self.enu[:2])}"

    def to_payload(self) -> dict:
        return {"source": self.source, "enu": [float(v) for v in self.enu], "vertical": self.vertical}


@dataclass(frozen=True)
class Home:
    """What the sources make of the home.

    Attributes
    ----------
    claim : HomeClaim or None
        The home in force (the first source by precedence); None when there is none.
    cell : tuple of int or None
        Its cell.
    problem : str
        Why there is no home ('' when there is one).
    claims : tuple of HomeClaim
        Every source that said something.
    """

    claim: HomeClaim | None
    cell: tuple[int, ...] | None
    problem: str = ""
    claims: tuple[HomeClaim, ...] = field(default_factory=tuple)

    @property
    def located(self) -> bool:
        return self.claim is not None

    @property
    def enu(self) -> tuple[float, float, float] | None:
        return None if self.claim is None else self.claim.enu

    @property
    def source(self) -> str | None:
        return None if self.claim is None else self.claim.source

    def to_payload(self) -> dict:
        """The ``home`` object of the ``state`` message (docs/protocol.md)."""
        return {
            "enu": None if self.claim is None else [float(v) for v in self.claim.enu],
            "cell": None if self.cell is None else [int(c) for c in self.cell],
            "source": self.source,
            "problem": self.problem or None,
            "claims": [c.to_payload() for c in self.claims],
        }


def locate(scene, claims, *, waiting: str = "") -> Home:
    """The home the ``claims`` make on ``scene`` (the map in force, or None before one).

    Parameters
    ----------
    scene : planner.scene.Scene or None
        The map: its resolution is the tolerance, its grid where a home may be.
    claims : iterable of HomeClaim
        What the sources said (at most one per source; any order).
    waiting : str
        Why the sources that are silent are (for the message when none said anything).
    """
    by_source = {c.source: c for c in claims}
    ordered = tuple(by_source[s] for s in SOURCES if s in by_source)
    if not ordered:
        return Home(None, None, "waiting for a home: " + (waiting or "no source says where the vehicle is"), ordered)
    if scene is None:
        return Home(None, None, "waiting for a map to place the home in", ordered)
    # the journal's home only stands in for the others
    checked = [c for c in ordered if c.source != "journal"] or list(ordered)
    tolerance = float(scene.resolution)
    for i, a in enumerate(checked):
        for b in checked[i + 1:]:
            d = _disagreement(a, b)
            if d > tolerance + 1e-9:
                return Home(None, None, (
                    f"{a.describe()} and {b.describe()} disagree by {d:.2f} m, more than a cell "
                    f"({tolerance:g} m): not planning until they agree"), ordered)
    claim = checked[0]
    cell = scene.world_to_cell(np.asarray(claim.enu[: scene.ndim], dtype=np.float64))
    if not all(0 <= c < n for c, n in zip(cell, scene.shape)):
        return Home(None, None, f"the home from {claim.describe()} is outside the map", ordered)
    if scene.grid.is_blocked(cell):
        return Home(None, None, f"the home from {claim.describe()} is in blocked cell {list(cell)}", ordered)
    return Home(claim, tuple(int(c) for c in cell), "", ordered)


def _disagreement(a: HomeClaim, b: HomeClaim) -> float:
    """Metres between two claims: horizontally, and vertically too when both state it."""
    n = 3 if a.vertical and b.vertical else 2
    return float(math.dist(a.enu[:n], b.enu[:n]))


def floor_height(scene, xy) -> float:
    """Height (map ENU z, metres) of a home standing on the floor at horizontal position
    ``xy`` of a 3-D ``scene``: its column's lowest free cell, as
    :func:`vehicle.frames.scene_home_enu` puts a home in a start cell (0.45 cells below
    its centre); 0 in 2-D, where the ground is z = 0."""
    if scene.ndim == 2:
        return 0.0
    i, j = scene.world_to_cell(np.asarray([xy[0], xy[1], float(scene.origin_array[2])]))[:2]
    if not (0 <= i < scene.shape[0] and 0 <= j < scene.shape[1]):
        return float(scene.origin_array[2])
    free = np.flatnonzero(~np.asarray(scene.blocked[i, j, :], dtype=bool))
    k = int(free[0]) if len(free) else 0
    centre = float(scene.cell_to_world((i, j, k))[2])
    return centre - 0.45 * float(scene.resolution)


def gps_claim(scene, telemetry, *, max_speed: float = 0.2) -> tuple[HomeClaim | None, str]:
    """The home the vehicle's GPS makes (its geodetic position through the map's ``geo``,
    less its local position), or None and why not.

    Only a 3-D fix (or better) with a reported horizontal uncertainty within one cell,
    taken while the vehicle moves slower than ``max_speed`` m/s (the global and the local
    position arrive in separate messages)."""
    if scene is None:
        return None, "no map to place a GPS position in"
    if scene.geo is None:
        return None, "the map has no geo reference to place a GPS position in"
    t = telemetry
    if t is None or t.global_position is None or t.position_ned is None:
        return None, "the vehicle reports no GPS position"
    if t.gps_fix is None or t.gps_fix < 3:
        return None, "the vehicle's GPS has no 3-D fix"
    res = float(scene.resolution)
    if t.gps_uncertainty is None:
        return None, "the vehicle's GPS does not report its accuracy"
    if t.gps_uncertainty > res:
        return None, (f"the vehicle's GPS is uncertain by {t.gps_uncertainty:.2f} m, more than a cell "
                      f"({res:g} m)")
    if t.velocity_enu is not None and math.hypot(*t.velocity_enu) > max_speed:
        return None, "the vehicle is moving"
    from planner.geo import geodetic_to_enu
    from vehicle.frames import ned_vector_to_enu

    here = np.asarray(geodetic_to_enu(np.asarray(t.global_position, dtype=np.float64), scene.geo), dtype=np.float64)
    origin = here - ned_vector_to_enu(np.asarray(t.position_ned, dtype=np.float64))
    z = floor_height(scene, origin[:2])
    return HomeClaim("gps", (float(origin[0]), float(origin[1]), z), vertical=False), ""


def pose_claim(scene, pose, telemetry, *, max_speed: float = 0.2) -> tuple[HomeClaim | None, str]:
    """The home an external pose makes (the pose less the vehicle's local position at
    about the same time), or None and why not. ``pose`` is ``(position, age seconds)``."""
    if pose is None:
        return None, "no external pose has come"
    position, age = pose
    if age > 2.0:
        return None, "the last external pose is stale"
    t = telemetry
    if t is None or t.position_ned is None:
        return None, "the vehicle reports no local position to tie the pose to"
    if t.velocity_enu is not None and math.hypot(*t.velocity_enu) > max_speed:
        return None, "the vehicle is moving"
    from vehicle.frames import ned_vector_to_enu

    local = ned_vector_to_enu(np.asarray(t.position_ned, dtype=np.float64))
    p = np.asarray(position, dtype=np.float64)
    vertical = len(p) == 3 and scene is not None and scene.ndim == 3
    p3 = np.array([p[0], p[1], p[2] if len(p) == 3 else 0.0])
    origin = p3 - local
    z = float(origin[2]) if vertical else (0.0 if scene is None or scene.ndim == 2 else floor_height(scene, origin))
    return HomeClaim("pose", (float(origin[0]), float(origin[1]), z), vertical=vertical), ""


def _fmt(p) -> str:
    return "(" + ", ".join(f"{float(v):.2f}" for v in p) + ")"


class HomeWatch:
    """The service's home: the sources' claims gathered, the home they make, and whether
    it may change now (a collaborator of :class:`~mission.service.MissionService`).

    Parameters
    ----------
    config_home : sequence of float, optional
        ``vehicle.home`` (map ENU metres), or empty.
    option : sequence of float, optional
        ``vantage serve --start`` (map ENU metres; 2 or 3 numbers), or None.
    journal_home : sequence of float, optional
        The home journaled before a restart.
    """

    def __init__(self, config_home=None, option=None, journal_home=None):
        self._fixed = []
        if option:
            self._fixed.append(HomeClaim("--start", _xyz(option)))
        if config_home:
            self._fixed.append(HomeClaim("vehicle.home", _xyz(config_home)))
        self.journal = HomeClaim("journal", _xyz(journal_home)) if journal_home else None
        self._measured: dict[str, HomeClaim] = {}  # the last pose and GPS claims
        self._silent: dict[str, str] = {}  # why a measured source says nothing
        self.home = Home(None, None, "waiting for a home: no map yet")

    def observe(self, scene, map_fields, telemetry, pose, *, on_ground: bool) -> Home:
        """What the sources make of the home now (nothing is changed here).

        ``scene`` is the map in force (None before one), ``map_fields`` its fields as
        received (a ``start`` there is the map's word), ``telemetry`` the link's snapshot
        (None without a link), ``pose`` the last accepted external pose as ``(position,
        age s)`` or None. Measured claims (pose, GPS) are taken only ``on_ground``: in the
        air the vehicle's frame stays the one it took off in, and only their last word on
        the ground counts."""
        if on_ground:
            for name, (claim, why) in (("pose", pose_claim(scene, pose, telemetry)),
                                       ("gps", gps_claim(scene, telemetry))):
                if claim is not None:
                    self._measured[name] = claim
                    self._silent.pop(name, None)
                else:
                    self._silent[name] = why
                    if name == "gps" or pose is None:
                        self._measured.pop(name, None)
        claims = list(self._fixed)
        if map_fields is not None and map_fields.get("start") is not None and scene is not None:
            from vehicle.frames import scene_home_enu

            claims.append(HomeClaim("map", scene_home_enu(scene)))
        claims.extend(self._measured.values())
        if self.journal is not None:
            claims.append(self.journal)
        return locate(scene, claims, waiting=self.waiting(map_fields))

    def waiting(self, map_fields) -> str:
        """Why no source says where the vehicle is (for the operator)."""
        parts = []
        if map_fields is None:
            return "no map yet"
        if map_fields.get("start") is None:
            parts.append("the map has no start")
        if not self._fixed:
            parts.append("vehicle.home is not set and no --start was given")
        parts.extend(self._silent[k] for k in ("gps", "pose") if k in self._silent)
        return "; ".join(parts) or "no source says where the vehicle is"


def _xyz(values) -> tuple[float, float, float]:
    v = [float(x) for x in values]
    if len(v) == 2:
        v.append(0.0)
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ValueError(f"a home is 2 or 3 finite metres, got {list(values)!r}")
    return v[0], v[1], v[2]
