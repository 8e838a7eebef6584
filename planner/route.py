"""The check before any setpoint: is a whole route safe on a scene?

A route is where the vehicle really is (its own measured position) followed by every
waypoint it is about to fly through. The planner's own legs are safe by construction, but
the leg from the measured position to the first waypoint is not: a plan made from a
wrong start (a bad pose, a stale position, a changed map) may put a wall between the two.
:func:`route_problem` checks every straight leg, the first one included, against the map
(every cell it passes through free and inside the grid), the tether (never longer than
its maximum along the route: in 2-D the taut string of :mod:`planner.tether`, in 3-D its
bound, which is never shorter than the real tether; on a route out, where that bound is the
route, with the way home along the route and the reserve added, so that the vehicle can
come back along itself) and the altitude. It is pure: the mission service and
``vantage fly`` call it before sending anything to the vehicle (``returning=True`` for the
way home itself).
"""

from __future__ import annotations

import math

import numpy as np

from .geometry import line_cells, segment_cells
from .tether import TetherModel

__all__ = ["route_problem"]

#: Samples per cell along a leg that starts off a cell centre (the measured position).
_SAMPLES_PER_CELL = 8


def _inside(cell, shape) -> bool:
    return all(0 <= c < n for c, n in zip(cell, shape))


def _fmt(point) -> str:
    return "(" + ", ".join(f"{float(v):.2f}" for v in point) + ")"


def route_problem(scene, points, *, contacts=None, bound_contacts=None, reserve: float | None = None,
                  returning: bool = False, altitude: float | None = None) -> str:
    """Why flying the straight legs through ``points`` is unsafe on ``scene`` ('' if safe).

    Parameters
    ----------
    scene : planner.scene.Scene
        The scene in force. Its tether (if any) is anchored at ``scene.tether.anchor``.
    points : sequence of sequence of float
        World positions (map ENU, metres): the vehicle's measured position first, then
        every waypoint in flying order. Coordinates past the scene's dimension (the z of
        a 2-D scene) are ignored here; see ``altitude``.
    contacts : sequence of cells, optional
        The tether's contact points (anchor side first) with the vehicle at
        ``points[0]``; default: the scene's ``tether.contacts`` if the vehicle is at the
        start cell, else none (the tether straight from the anchor).
    bound_contacts : sequence of cells, optional
        3-D: the cells of the bounding curve between the anchor and ``points[0]`` (the laid
        polyline and the route flown since, :attr:`planner.tether.TetherReplay.bound_contacts`),
        which the bound starts from; default: the scene's ``tether.bound_contacts`` or
        ``contacts`` (as ``contacts``) when ``contacts`` is not given, else ``contacts``.
        A vehicle that has flown since the tether was laid must say so here: the laid
        polyline alone bounds the tether only until the vehicle moves.
    reserve : float, optional
        3-D: the way home from ``points[0]`` the vehicle owes already, metres (the length of
        the flown route back to the home, :attr:`planner.tether.TetherReplay.reserve`);
        default: the scene's ``tether.reserve`` when ``contacts`` is not given and the
        vehicle is at the start cell, else 0. A vehicle away from its home must say so here.
    returning : bool
        Whether the route is the way home itself (the flown path retraced). An outbound
        route (False, the default) must leave the tether enough to come back along itself:
        where the bound is the route (3-D, not extruded) it is checked with the way home,
        the route back and ``reserve`` (:meth:`planner.tether.TetherModel.home_bound`); the
        way home is checked on its own bound. In 2-D and extruded worlds the two are the
        same check: retracing a route never lengthens the tether beyond what it was.
    altitude : float, optional
        For a 2-D scene, the flight altitude in metres above the map origin: it must be
        >= 0 and, with a tether, no more than the tether's maximum length.

    Returns
    -------
    str
        '' when every cell each leg touches (closed cell boxes, :func:`segment_cells`,
        plus a dense sampling of the first leg, which starts off a cell centre) is inside
        the grid and free, the tether (3-D: its bound, on an outbound route with the way
        home) stays within its maximum length (or, if it is already longer at ``points[0]``,
        never gets longer) along the route and the altitude is within limits; otherwise the
        first problem found, naming the leg, the cells and the numbers.

    Examples
    --------
    >>> from planner.scene import scene_from_dict
    >>> s = scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0,
    ...     "occupancy": ["...", ".#.", "..."], "start": [0, 0], "rewards": [[0] * 3] * 3})
    >>> route_problem(s, [(0.0, 0.0), (2.0, 2.0)])
    'leg 1 from (0.00, 0.00) to (2.00, 2.00) passes through blocked cell(s) [[1, 1]]'
    >>> route_problem(s, [(0.0, 0.0), (0.0, 2.0), (2.0, 2.0)])
    ''
    """
    pts = [np.asarray(p, dtype=np.float64)[: scene.ndim] for p in points]
    if not pts:
        return "the route is empty"
    for k, p in enumerate(pts):
        if len(p) < scene.ndim or not np.all(np.isfinite(p)):
            return f"route point {k} {_fmt(p)} is not a finite {scene.ndim}-D position"
    shape = scene.shape
    cells = [scene.world_to_cell(p) for p in pts]
    for k, (p, c) in enumerate(zip(pts, cells)):
        if not _inside(c, shape):
            what = "the vehicle's measured position" if k == 0 else f"waypoint {k}"
            return f"{what} {_fmt(p)} is outside the map (cell {list(c)}, grid {list(shape)})"
    if altitude is not None and scene.ndim == 2:
        if not math.isfinite(altitude) or altitude < 0:
            return f"altitude {altitude:g} m is below the map origin"
        if scene.tether is not None and altitude > scene.tether.max_length:
            return f"altitude {altitude:g} m is beyond the tether's maximum length of {scene.tether.max_length:g} m"
    blocked = scene.blocked
    for k in range(1, len(cells)):
        touched = {tuple(int(v) for v in c) for c in segment_cells(cells[k - 1], cells[k])}
        if k == 1:  # from the measured position, which is not a cell centre
            a, b = pts[0], pts[1]
            n = max(1, int(math.ceil(float(np.linalg.norm(b - a)) / scene.resolution * _SAMPLES_PER_CELL)))
            for t in np.linspace(0.0, 1.0, n + 1):
                touched.add(scene.world_to_cell(a + t * (b - a)))
        outside = sorted(c for c in touched if not _inside(c, shape))
        hit = sorted(c for c in touched if _inside(c, shape) and blocked[c])
        if outside or hit:
            what = (f"blocked cell(s) {[list(c) for c in hit[:4]]}" if hit
                    else f"cell(s) outside the map {[list(c) for c in outside[:4]]}")
            return f"leg {k} from {_fmt(pts[k - 1])} to {_fmt(pts[k])} passes through {what}"
    if scene.tether is None:
        return ""
    t = scene.tether
    if contacts is None:
        at_start = tuple(cells[0]) == tuple(scene.start)
        contacts = t.contacts if at_start else ()
        if bound_contacts is None:
            bound_contacts = t.bound_polyline if at_start else ()
        if reserve is None:
            reserve = t.reserve if at_start else 0.0
    if bound_contacts is None:
        bound_contacts = contacts
    if reserve is None:
        reserve = 0.0
    if not (math.isfinite(reserve) and reserve >= 0):
        return f"the way home owed at the measured position, {reserve!r} m, is not a length"
    # every cell the legs pass, in order, and the leg each one ends
    route, legs = [tuple(cells[0])], [0]
    for k in range(1, len(cells)):
        line = line_cells(cells[k - 1], cells[k])  # inside the cells checked free above
        route.extend(line[1:])
        legs.extend([k] * (len(line) - 1))
    try:
        replay = TetherModel.for_scene(scene, blocked).replay(route, contacts, bound_contacts=bound_contacts,
                                                              reserve=float(reserve))
    except (ValueError, IndexError) as e:
        return f"the tether's shape at the vehicle's measured position is unknown: {e}"
    # A vehicle already beyond the limit (a shorter tether in a new map) may still fly
    # routes that never make it longer: the way back, above all (in 2-D; a 3-D bound grows
    # with every move unless the world is extruded).
    # the bound on the way out, then (an outbound route where the bound is the route) with the
    # way home: the first names the leg where the tether itself runs out
    checks = [(replay.bounds, False)]
    if not returning and replay.model.bound_kind == "route":
        checks.append((replay.home_bounds, True))
    for checked, home in checks:
        initial = checked[0]
        limit = max(float(t.max_length), initial)
        longest = max(checked)
        k = checked.index(longest)
        if longest > limit + 1e-9:
            over = f"its maximum length of {t.max_length:g} m"
            if limit > t.max_length:
                over += f" and its {initial:.2f} m at the measured position"
            if home:
                return (f"flown back home from leg {legs[k]}, the tether's bound would reach {longest:.2f} m "
                        f"(bound {replay.bounds[k]:.2f} m + way home {replay.ways_home[k]:.2f} m), over {over}")
            what = "the tether would reach" if scene.ndim == 2 else "the tether's bound would reach"
            return f"{what} {longest:.2f} m on leg {legs[k]}, over {over}"
    return ""
