"""The taut-tether model: contact points, tether length, and the update rule.

The tether runs from its anchor through a stack of contact points to the vehicle, taut:
the shortest string in the homotopy class of the way it was laid (the anchor, then the
vehicle's path). After each move of the vehicle the stack is updated by the authors'
kinked-tether rule (IROS'18), **unwind** (pop the top contact when the string leaves it)
and **wrap** (push where the string catches on an obstacle), with exact geometry.

**2-D (exact).** A contact point is an obstacle *corner* (cell corners, at half-integer
coordinates), with the side the string turns to there. While the vehicle moves along the
straight segment ``x -> x'``, the free last piece of string ``top -> x(t)`` sweeps a
triangle. Events, in order of ``t`` (rationals, compared exactly as integers):

1. **Unwind** at the first ``t`` where the turn ``below -> top -> x(t)`` has become straight
   (its cross product has the wrong sign or is zero): pop ``top``; the string now runs
   straight from ``below`` past that corner. At a tie with a wrap, unwind first.
2. **Wrap** at the first ``t < 1`` where the rotating piece ``top -> x(t)`` meets a corner
   strictly between its ends whose blocked cell lies on the side the piece turns towards
   (the string catches there); of corners met at the same ``t`` (collinear with ``top``),
   the farthest, where the string actually bends. A piece that only grazes a corner or runs
   along a face (the cell on that side is free, or the blocked run of faces continues) is
   no contact.

Every piece of string stays in the closed free space, each contact is a convex obstacle
corner that the string turns around, towards the obstacle: a locally shortest path, and in
a plane domain the locally shortest path of a homotopy class is the shortest one
(docs/risk-model.md, "The tether model", has the argument). Cells outside the grid count as
blocked.

**3-D: an estimate, and a bound.** The contact points are the vehicle's cells (the
cell rule: unwind when the segment ``below -> vehicle`` and the triangle ``below, top,
vehicle`` touch no blocked closed cell, wrap by pushing the previous cell). That is the
*estimate*: usually longer than the string kept taut, but not always (a string wound round
a floating obstacle stays wound, and the rule can lift it off). What decides whether a route
fits the tether is the **bound** (:meth:`TetherModel.bound_initial`,
:meth:`~TetherModel.bound_step`, :meth:`~TetherModel.bound_length`): never shorter than
the real string. In general it is the length of the *bounding curve*, the laid polyline
followed by the route flown (pulling a string tight never lengthens it); in a world
*extruded* along an axis (every line of cells along it all blocked or all free: full-height
walls and pillars, shelves spanning the room) it is exact, the 2-D taut string of the
projection unfolded over the offset along that axis, ``sqrt(L_2D^2 + d^2)``
(docs/risk-model.md, "3-D: the bound", has both proofs). Where the bound is the route, it
never shrinks, so a vehicle that comes home along its route lengthens it by the way home:
:meth:`TetherModel.home_bound`, the bound plus the route flown and the reserve owed from
before it, is what a route out is held to (2-D and extruded worlds need nothing: retracing
gives the same string at every cell).

Lengths are the sums of the straight pieces anchor -> contacts -> vehicle, in metres.

This module is shared by the planner's risk elements, the simulated vehicle and the
service, so the tether the planner predicts is the one the simulator reports.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction
from typing import NamedTuple

import numpy as np

from .geometry import segment_cells, triangle_cells

__all__ = ["TetherModel", "TetherReplay", "BoundState", "extruded_axis", "merge_collinear"]

#: Most first-catch answers a model keeps (each a few hundred bytes).
_CATCH_CACHE_SIZE = 200_000


@dataclass(frozen=True)
class TetherReplay:
    """The tether stepped along a route (:meth:`TetherModel.replay`).

    Attributes
    ----------
    model : TetherModel
        The model it was replayed on.
    stack : tuple of int
        The contact stack at the route's last cell (``stack[0]`` the anchor's flat cell id,
        then the contacts' codes, :meth:`TetherModel.points`).
    lengths : tuple of float
        Taut length at every cell of the route, metres (``lengths[0]`` at the first).
    counts : tuple of int
        Number of contact points at every cell of the route.
    scene_contacts : tuple of tuple of int
        Cells of a polyline anchor -> cells -> last cell that is laid like the tether (in
        its homotopy class, every segment free): what a scene's ``tether.contacts`` takes
        to give this tether's shape (:meth:`TetherModel.initial`).
    bounds : tuple of float
        The bound at every cell of the route, metres: never shorter than the real string
        (2-D: ``lengths``, which are exact; 3-D: :meth:`TetherModel.bound_length`).
    bound_contacts : tuple of tuple of int
        3-D: the cells of the bounding curve between the anchor and the route's last cell
        (the laid polyline, then the route, collinear pieces merged): what a scene's
        ``tether.bound_contacts`` takes to resume the bound from here (its length is
        ``bounds``' general term at the last cell). () in 2-D, where the tether is exact.
    home_bounds : tuple of float
        At every cell of the route, the bound on the tether once the vehicle has flown back
        from there along the route and then the ``reserve`` it was given, home, metres
        (:meth:`TetherModel.home_bound`): ``bounds`` plus that way home where the bound is
        the route (3-D, not extruded); ``bounds`` itself in 2-D and in an extruded world,
        where retracing never lengthens the string beyond what it was at each cell.
    ways_home : tuple of float
        The way home budgeted at every cell of the route, metres (:meth:`TetherModel.way_home`:
        the given reserve plus the route so far) where the bound is the route; zeros in 2-D
        and in an extruded world.
    reserve : float
        The way home owed at the route's last cell, metres, for a scene's
        ``tether.reserve`` to resume from there: the given reserve plus the route's length
        where the bound is the route; 0 in 2-D and in an extruded world, which need none.
    """

    model: TetherModel
    stack: tuple[int, ...]
    lengths: tuple[float, ...]
    counts: tuple[int, ...]
    scene_contacts: tuple[tuple[int, ...], ...] = ()
    bounds: tuple[float, ...] = ()
    bound_contacts: tuple[tuple[int, ...], ...] = ()
    home_bounds: tuple[float, ...] = ()
    ways_home: tuple[float, ...] = ()
    reserve: float = 0.0

    @property
    def longest(self) -> float:
        """The longest taut length on the way, metres (3-D: the estimate's)."""
        return max(self.lengths)

    @property
    def longest_bound(self) -> float:
        """The longest the bound gets on the way, metres: what ``max_length`` is checked
        against."""
        return max(self.bounds)

    @property
    def longest_home_bound(self) -> float:
        """The longest :attr:`home_bounds` gets, metres: what ``max_length`` is checked
        against when the route is flown out and back (its last cell's, where it grows with
        the route)."""
        return max(self.home_bounds)

    @property
    def contact_points(self) -> np.ndarray:
        """The contact points at the route's end, anchor side first, in cell units
        (corners at half-integers in 2-D), shape (k, ndim)."""
        return self.model.points(self.stack)[1:]


def _sign(x) -> int:
    return (x > 0) - (x < 0)


def _cross(a, b) -> int:
    return a[0] * b[1] - a[1] * b[0]


class BoundState(NamedTuple):
    """The bound's state at one cell of a route (:meth:`TetherModel.bound_initial`).

    ``laid`` is the length of the bounding curve up to the route's first cell, metres;
    ``route`` the length of the route since, cells (the sum of its moves' lengths, in
    order); ``plane`` the 2-D model's stack on the projection in a world extruded along an
    axis (:func:`extruded_axis`), else None; ``reserve`` the way home owed from the route's
    first cell, metres (the flown route back to the home, a scene's ``tether.reserve``),
    which :meth:`TetherModel.home_bound` adds."""

    laid: float
    route: float
    plane: tuple | None
    reserve: float = 0.0


def extruded_axis(blocked: np.ndarray) -> int | None:
    """The axis a 3-D occupancy is extruded along, or None: every line of cells along it
    entirely blocked or entirely free (the cells outside the grid count as blocked, so the
    free space is then (the 2-D free space of the projection) x (the grid's extent along
    the axis)). The vertical axis (2) first when several qualify; any one gives the same
    exact tether (docs/risk-model.md, "3-D: the bound")."""
    if blocked.ndim != 3:
        return None
    for k in (2, 0, 1):
        if np.array_equal(blocked.all(axis=k), blocked.any(axis=k)):
            return k
    return None


def merge_collinear(cells) -> list[tuple[int, ...]]:
    """A polyline through cell centres with repeated cells dropped and every vertex where
    the polyline runs straight on (the same direction before and after) removed: the same
    curve, the same length, fewer vertices."""
    out: list[tuple[int, ...]] = []
    for c in cells:
        c = tuple(int(v) for v in c)
        if out and c == out[-1]:
            continue
        if len(out) >= 2:
            a, b = out[-2], out[-1]
            u = [y - x for x, y in zip(a, b)]
            w = [y - x for x, y in zip(b, c)]
            cross = any(u[i] * w[j] != u[j] * w[i] for i in range(len(u)) for j in range(i + 1, len(u)))
            if not cross and sum(x * y for x, y in zip(u, w)) > 0:
                out[-1] = c
                continue
        out.append(c)
    return out


@dataclass(eq=False)
class TetherModel:
    """Tether geometry on one occupancy grid.

    Parameters
    ----------
    blocked : ndarray of bool
        Occupancy, ``True`` where blocked.
    resolution : float
        Metres per cell.
    anchor : tuple of int
        Cell where the tether is fixed (the ground robot or a tie point).
    max_length : float
        Longest the tether may be, metres.

    Stacks are tuples of ints, ``stack[0]`` the anchor's flat cell id; the contact
    points are ``stack[1:]``: in 2-D corner codes ``2 * (i * (ny + 1) + j) + (turn > 0)``
    for the corner at cell coordinates ``(i - 1/2, j - 1/2)`` (``i = 0 .. nx``), in 3-D
    flat cell ids. :meth:`points` gives their coordinates.
    """

    blocked: np.ndarray
    resolution: float
    anchor: tuple
    max_length: float
    _segment_cache: dict = field(default_factory=dict, repr=False)
    _triangle_cache: dict = field(default_factory=dict, repr=False)
    _catch_cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        self.shape = self.blocked.shape
        self.ndim = len(self.shape)
        self.exact = self.ndim == 2
        self.anchor_id = self.index(self.anchor)
        strides = np.array([int(np.prod(self.shape[k + 1 :])) for k in range(len(self.shape))])
        self._strides = strides
        self._half = 0.5 * float(self.resolution)
        if self.exact:
            # occupancy padded by one blocked ring: cell (i, j) is padded[i + 1, j + 1]
            pad = np.ones((self.shape[0] + 2, self.shape[1] + 2), dtype=bool)
            pad[1:-1, 1:-1] = self.blocked
            self._padded = pad
        #: 3-D: the axis the world is extruded along (:func:`extruded_axis`), where the bound
        #: is exact; None otherwise and in 2-D.
        self.extruded_axis = extruded_axis(np.asarray(self.blocked))
        #: the 2-D model of the projection along that axis (None unless extruded)
        self.plane = None
        if self.extruded_axis is not None:
            k = self.extruded_axis
            keep = [a for a in range(3) if a != k]
            self.plane = TetherModel(np.asarray(self.blocked).any(axis=k), self.resolution,
                                     tuple(int(self.anchor[a]) for a in keep), self.max_length)
            coords = np.unravel_index(np.arange(int(np.prod(self.shape))), self.shape)
            self._plane_of = np.ravel_multi_index((coords[keep[0]], coords[keep[1]]), self.plane.shape)
            self._height2 = 2 * coords[k]  # doubled coordinate along the axis
            self._anchor_height2 = 2 * int(self.anchor[k])

    @property
    def bound_kind(self) -> str:
        """What the bound is: ``"exact"`` (2-D, the taut string), ``"extruded"`` (3-D
        extruded along an axis: the exact length) or ``"route"`` (3-D otherwise: the laid
        polyline plus the route flown, where a route that comes back along itself must
        budget its way home, :meth:`home_bound`)."""
        return "exact" if self.exact else "extruded" if self.plane is not None else "route"

    @classmethod
    def for_scene(cls, scene, blocked=None) -> TetherModel:
        """The model of ``scene``'s tether (its anchor and maximum length) on ``blocked``
        (default: the scene's own occupancy). ``scene.tether`` must not be None."""
        t = scene.tether
        return cls(scene.blocked if blocked is None else blocked, float(scene.resolution), tuple(t.anchor),
                   float(t.max_length))

    # -- cells and points ---------------------------------------------------------------
    def index(self, cell) -> int:
        return int(np.ravel_multi_index(tuple(int(c) for c in cell), self.shape))

    def cell(self, vertex: int) -> tuple[int, ...]:
        return tuple(int(c) for c in np.unravel_index(int(vertex), self.shape))

    def _point2(self, code: int, first: bool) -> tuple[int, ...]:
        """Doubled integer coordinates of a stack entry (the anchor's cell centre when
        ``first``, else a contact)."""
        if first or not self.exact:
            return tuple(2 * c for c in self.cell(code))
        corner = code >> 1
        ny1 = self.shape[1] + 1
        return (2 * (corner // ny1) - 1, 2 * (corner % ny1) - 1)

    def _code(self, p2, turn: int) -> int:
        i, j = (p2[0] + 1) // 2, (p2[1] + 1) // 2
        return 2 * (i * (self.shape[1] + 1) + j) + (1 if turn > 0 else 0)

    @staticmethod
    def _turn(code: int) -> int:
        return 1 if code & 1 else -1

    def points(self, stack) -> np.ndarray:
        """Anchor and contact points of a stack in cell units (a corner at half-integer
        coordinates), shape (len(stack), ndim); world = origin + resolution * point."""
        return np.array([self._point2(v, k == 0) for k, v in enumerate(stack)], dtype=np.float64) / 2.0

    def _blocked2(self, p2) -> bool:
        """Whether the cell with doubled centre ``p2`` (even ints) is blocked or outside."""
        i, j = p2[0] // 2 + 1, p2[1] // 2 + 1
        if i < 0 or j < 0 or i >= self._padded.shape[0] or j >= self._padded.shape[1]:
            return True
        return bool(self._padded[i, j])

    def _any_blocked(self, cells: np.ndarray) -> bool:
        shape = np.array(self.shape)
        outside = ((cells < 0) | (cells >= shape)).any(axis=1)
        if outside.any():
            return True
        return bool(self.blocked[tuple(cells.T)].any())

    # -- closed-box tests -------------------------------------------------------------------
    def segment_free(self, u: int, v: int) -> bool:
        """Whether the straight segment between the centres of cells ``u`` and ``v``
        (flat ids) touches no blocked cell (closed boxes: grazing a corner counts)."""
        key = (u, v) if u <= v else (v, u)
        hit = self._segment_cache.get(key)
        if hit is None:
            hit = not self._any_blocked(segment_cells(self.cell(u), self.cell(v)))
            self._segment_cache[key] = hit
        return hit

    def triangle_free(self, a: int, b: int, c: int) -> bool:
        """Whether no blocked cell touches the closed triangle of three cell centres."""
        key = tuple(sorted((a, b, c)))
        hit = self._triangle_cache.get(key)
        if hit is None:
            hit = not self._any_blocked(triangle_cells(self.cell(a), self.cell(b), self.cell(c)))
            self._triangle_cache[key] = hit
        return hit

    def distance(self, u: int, v: int) -> float:
        """Euclidean distance between two cell centres, metres."""
        du = np.array(np.unravel_index(u, self.shape)) - np.array(np.unravel_index(v, self.shape))
        return float(np.sqrt((du * du).sum())) * self.resolution

    # -- the exact 2-D sweep ---------------------------------------------------------------
    def _catches(self, c2, u, sigma: int) -> bool:
        """Whether the string, pivoting with turn ``sigma`` (+1 counter-clockwise) and
        lying along ``u`` (from the pivot to corner ``c2``, doubled coordinates), catches
        on the corner: the cell on the side it turns towards is blocked (off an axis), or
        the run of blocked faces it lies along ends there (along an axis)."""
        ux, uy = u
        a, b = _sign(ux), _sign(uy)
        cx, cy = c2
        if a != 0 and b != 0:
            qx, qy = (-b, a) if sigma > 0 else (b, -a)  # the side perp(u) = (-uy, ux) points to
            return self._blocked2((cx + qx, cy + qy))
        if b == 0:  # along x
            side = sigma * a
            return self._blocked2((cx - a, cy + side)) and not self._blocked2((cx + a, cy + side))
        side = -sigma * b  # along y
        return self._blocked2((cx + side, cy - b)) and not self._blocked2((cx + side, cy + b))

    def _first_catch(self, T, X, d, t_now: Fraction):
        """The first corner the piece ``T -> X + t d`` catches on for ``t_now <= t < 1``:
        ``(t, corner)`` or None (doubled coordinates; see :meth:`_catches`)."""
        key = (T, X, d, t_now)
        if key in self._catch_cache:
            return self._catch_cache[key]
        out = None
        sigma = _sign(_cross((X[0] - T[0], X[1] - T[1]), d))
        if sigma != 0:
            Xn = (X[0] + d[0], X[1] + d[1])
            nx, ny = self.shape
            lo = [max(min(T[k], X[k], Xn[k]), -1) for k in range(2)]
            hi = [min(max(T[k], X[k], Xn[k]), 2 * (nx, ny)[k] - 1) for k in range(2)]
            # corners are the odd coordinates in range
            xs = np.arange(lo[0] | 1, hi[0] + 1, 2, dtype=np.int64)
            ys = np.arange(lo[1] | 1, hi[1] + 1, 2, dtype=np.int64)
            if xs.size and ys.size:
                cx, cy = (a.ravel() for a in np.meshgrid(xs, ys, indexing="ij"))
                ux, uy = cx - T[0], cy - T[1]
                g0 = (X[0] - T[0]) * uy - (X[1] - T[1]) * ux
                g1 = d[0] * uy - d[1] * ux
                ok = g1 != 0
                num, den = -g0, g1
                neg = den < 0
                num, den = np.where(neg, -num, num), np.where(neg, -den, den)
                # t_now <= t < 1
                ok &= num * t_now.denominator >= t_now.numerator * den
                ok &= num < den
                # the corner strictly between T and x(t) (on the dominant axis of u)
                xt_x = X[0] * den + num * d[0] - cx * den
                xt_y = X[1] * den + num * d[1] - cy * den
                along_x = np.abs(ux) >= np.abs(uy)
                ok &= np.where(along_x, np.sign(xt_x) == np.sign(ux), np.sign(xt_y) == np.sign(uy))
                ok &= (ux != 0) | (uy != 0)
                best = None
                for k in np.nonzero(ok)[0]:
                    c2 = (int(cx[k]), int(cy[k]))
                    u = (int(ux[k]), int(uy[k]))
                    t = Fraction(int(num[k]), int(den[k]))
                    if best is not None and t > best[0]:
                        continue
                    if not self._catches(c2, u, sigma):
                        continue
                    far = u[0] * u[0] + u[1] * u[1]
                    if best is None or t < best[0] or far > best[2]:
                        best = (t, c2, far)
                if best is not None:
                    out = (best[0], best[1], sigma)
        if len(self._catch_cache) >= _CATCH_CACHE_SIZE:  # a long search: start again rather than grow
            self._catch_cache.clear()
        self._catch_cache[key] = out
        return out

    def _sweep(self, pts: list, turns: list, X, Xn) -> None:
        """Move the vehicle from ``X`` to ``Xn`` (doubled coordinates) along a straight
        segment in the free space, updating the string's points and turns in place."""
        d = (Xn[0] - X[0], Xn[1] - X[1])
        if d == (0, 0):
            return
        t_now = Fraction(0)
        for _ in range(100000):
            T = pts[-1]
            pop_t = None
            if len(pts) > 1:
                B, s = pts[-2], turns[-1]
                e = (T[0] - B[0], T[1] - B[1])
                f0 = _cross(e, (X[0] - T[0], X[1] - T[1]))
                f1 = _cross(e, d)
                if s * f1 < 0:
                    tu = Fraction(-f0, f1)
                    if tu <= 1:
                        pop_t = max(tu, t_now)
            catch = self._first_catch(T, X, d, t_now)
            if pop_t is not None and (catch is None or pop_t <= catch[0]):
                pts.pop()
                turns.pop()
                t_now = pop_t
            elif catch is not None:
                t_now, c2, sigma = catch
                pts.append(c2)
                turns.append(sigma)
            else:
                return
        raise RuntimeError("the tether sweep did not settle")  # pragma: no cover - a bug

    def _unpack(self, stack):
        pts = [self._point2(v, k == 0) for k, v in enumerate(stack)]
        turns = [0] + [self._turn(v) for v in stack[1:]]
        return pts, turns

    def _pack(self, pts, turns) -> tuple[int, ...]:
        return (self.anchor_id, *(self._code(p, s) for p, s in zip(pts[1:], turns[1:])))

    def _move(self, stack, X, Xn) -> tuple[int, ...]:
        pts, turns = self._unpack(stack)
        self._sweep(pts, turns, X, Xn)
        return self._pack(pts, turns)

    # -- the rule ----------------------------------------------------------------------
    def initial(self, vehicle: int, contacts=()) -> tuple[int, ...]:
        """The stack for a vehicle at ``vehicle`` whose tether was laid along the
        polyline anchor -> ``contacts`` (flat cell ids) -> vehicle.

        In 2-D the tether is the taut string laid like that polyline (the polyline's
        corners are where it was laid, not contacts: the string is pulled taut from it);
        in 3-D the given cells are the contact points.

        Raises
        ------
        ValueError
            When a segment of that polyline touches a blocked cell.
        """
        cells = (self.anchor_id, *(int(c) for c in contacts), int(vehicle))
        for u, v in zip(cells[:-1], cells[1:]):
            if not self.segment_free(u, v):
                raise ValueError(
                    f"tether segment {self.cell(u)} -> {self.cell(v)} passes through a blocked cell"
                )
        if not self.exact:
            return cells[:-1]
        stack = (self.anchor_id,)
        for u, v in zip(cells[:-1], cells[1:]):
            stack = self._move(stack, self._point2(u, True), self._point2(v, True))
        return stack

    def step(self, stack: tuple[int, ...], previous: int, vehicle: int) -> tuple[int, ...]:
        """The stack after the vehicle moves from cell ``previous`` to ``vehicle`` (a legal
        move: the segment between the two centres is in the free space)."""
        if self.exact:
            return self._move(stack, self._point2(previous, True), self._point2(vehicle, True))
        return self._cell_step(stack, previous, vehicle)

    def _cell_step(self, stack, previous, vehicle):
        """The rule on cells (3-D, and the homotopic cell polyline of 2-D replays)."""
        while len(stack) >= 2:
            below, top = stack[-2], stack[-1]
            if self.segment_free(below, vehicle) and self.triangle_free(below, top, vehicle):
                stack = stack[:-1]
            else:
                break
        if not self.segment_free(stack[-1], vehicle):
            stack = (*stack, previous)
        return stack

    def length(self, stack: tuple[int, ...], vehicle: int) -> float:
        """Taut tether length in metres: anchor -> contact points -> vehicle."""
        pts = [self._point2(v, k == 0) for k, v in enumerate(stack)]
        pts.append(self._point2(vehicle, True))
        half = self._half
        total = 0.0
        for a, b in zip(pts[:-1], pts[1:]):
            s = 0
            for x, y in zip(a, b):
                s += (x - y) * (x - y)
            total = total + math.sqrt(float(s)) * half
        return total

    def contacts(self, stack: tuple[int, ...]) -> int:
        """Number of contact points (the anchor is not one)."""
        return len(stack) - 1

    # -- the bound -----------------------------------------------------------------------
    def polyline_length(self, cells) -> float:
        """Length in metres of the polyline through the centres of ``cells`` (flat ids),
        summed piece by piece from the first (:meth:`length`'s arithmetic)."""
        pts = [self._point2(v, True) for v in cells]
        half = self._half
        total = 0.0
        for a, b in zip(pts[:-1], pts[1:]):
            s = 0
            for x, y in zip(a, b):
                s += (x - y) * (x - y)
            total = total + math.sqrt(float(s)) * half
        return total

    def bound_initial(self, vehicle: int, polyline=(), reserve: float = 0.0) -> BoundState:
        """The bound's state for a vehicle at ``vehicle`` whose tether was laid (and has
        been flown since) along the bounding curve anchor -> ``polyline`` (flat cell ids)
        -> vehicle: the real string is at most that long (pulling only shortens it).
        ``reserve`` is the way home from ``vehicle`` the vehicle owes already (metres,
        :meth:`home_bound`).

        Raises
        ------
        ValueError
            When a segment of that polyline touches a blocked cell.
        """
        cells = (self.anchor_id, *(int(c) for c in polyline), int(vehicle))
        for u, v in zip(cells[:-1], cells[1:]):
            if not self.segment_free(u, v):
                raise ValueError(
                    f"tether segment {self.cell(u)} -> {self.cell(v)} passes through a blocked cell"
                )
        plane = None
        if self.plane is not None:
            of = self._plane_of
            plane = self.plane.initial(int(of[cells[-1]]), [int(of[c]) for c in cells[1:-1]])
        return BoundState(self.polyline_length(cells), 0.0, plane, float(reserve))

    def bound_step(self, state: BoundState, previous: int, vehicle: int, step: float | None = None) -> BoundState:
        """The bound's state after the vehicle moves from cell ``previous`` to ``vehicle``
        (flat ids, a legal move); ``step`` is the move's length in cells (default: the
        distance between the two centres; the searches pass their move length, the same
        number)."""
        if step is None:
            a, b = self._point2(previous, True), self._point2(vehicle, True)
            step = math.sqrt(float(sum((x - y) * (x - y) for x, y in zip(a, b)) // 4))
        plane = state.plane
        if plane is not None:
            of = self._plane_of
            plane = self.plane.step(plane, int(of[previous]), int(of[vehicle]))
        return BoundState(state.laid, state.route + step, plane, state.reserve)

    def bound_length(self, state: BoundState, stack: tuple[int, ...], vehicle: int) -> float:
        """The bound on the tether's length with the vehicle at ``vehicle``, metres: never
        shorter than the real string.

        2-D: the taut length of ``stack`` (exact). 3-D: the bounding curve's length,
        ``laid + route * resolution``; in an extruded world also at most the exact length,
        ``sqrt(L_2D^2 + d^2)`` (the 2-D taut length of the projection and the offset from
        the anchor along the axis), which it is."""
        if self.exact:
            return self.length(stack, vehicle)
        general = state.laid + state.route * self.resolution
        if state.plane is None:
            return general
        flat = self.plane.length(state.plane, int(self._plane_of[vehicle]))
        dz = float(abs(int(self._height2[vehicle]) - self._anchor_height2)) * self._half
        return min(general, math.sqrt(flat * flat + dz * dz))

    def way_home(self, state: BoundState) -> float:
        """The way home from the vehicle along the route flown so far and then the
        reserve, metres: ``reserve + route * resolution``."""
        return state.reserve + state.route * self.resolution

    def home_bound(self, state: BoundState, bound: float) -> float:
        """The bound on the tether once the vehicle has flown home from here the way it
        came (the route back, then the reserve), metres, given ``bound``, this cell's
        :meth:`bound_length`: what ``max_length`` is held to on a route that must come
        back along itself.

        Where the bound is the route (3-D, not extruded) it is ``bound +``
        :meth:`way_home`: retracing adds exactly the retraced length to the bounding
        curve. In 2-D and in an extruded world it is ``bound`` itself: retracing gives at
        every cell the string it had there on the way out (the geodesic of the retracted
        homotopy class), which the way out was checked for (docs/risk-model.md, "3-D: the
        bound")."""
        if self.bound_kind != "route":
            return bound
        return bound + self.way_home(state)

    def replay(self, route, contacts=(), *, flat: bool = False, bound_contacts=None,
               reserve: float = 0.0) -> TetherReplay:
        """The tether stepped along ``route`` (cells, in the order the vehicle passes
        them) from the stack :meth:`initial` gives at its first cell with ``contacts``, and
        its bound from the bounding curve anchor -> ``bound_contacts`` -> the first cell
        (default: ``contacts``, the polyline the tether was laid along), with ``reserve``
        metres of way home owed from the first cell (:meth:`home_bound`).

        With ``flat``, ``route``, ``contacts`` and ``bound_contacts`` are flat cell ids,
        else cells.

        Raises
        ------
        ValueError
            When the first configuration touches a blocked cell (:meth:`initial`,
            :meth:`bound_initial`), or the route is empty.
        ValueError, IndexError
            When a cell is not one of the model's (outside the grid, wrong dimension).
        """
        ids = [int(v) for v in route] if flat else [self.index(c) for c in route]
        if not ids:
            raise ValueError("a tether replay needs at least one cell")
        given = [int(v) for v in contacts] if flat else [self.index(c) for c in contacts]
        if bound_contacts is None:
            laid = given
        else:
            laid = [int(v) for v in bound_contacts] if flat else [self.index(c) for c in bound_contacts]
        stack = self.initial(ids[0], given)
        cells = (self.anchor_id, *given)  # the homotopic polyline on cells
        lengths, counts = [self.length(stack, ids[0])], [len(stack) - 1]
        bound = None if self.exact else self.bound_initial(ids[0], laid, reserve)
        bounds = [lengths[0] if self.exact else self.bound_length(bound, stack, ids[0])]
        budget = self.bound_kind == "route"  # the way home adds to the bound
        ways = [self.way_home(bound) if budget else 0.0]
        homes = [self.home_bound(bound, bounds[0]) if budget else bounds[0]]
        for a, b in zip(ids[:-1], ids[1:]):
            stack = self.step(stack, a, b)
            if self.exact:
                cells = self._cell_step(cells, a, b)
            lengths.append(self.length(stack, b))
            counts.append(len(stack) - 1)
            if self.exact:
                bounds.append(lengths[-1])
            else:
                bound = self.bound_step(bound, a, b)
                bounds.append(self.bound_length(bound, stack, b))
            if budget:
                ways.append(self.way_home(bound))
                homes.append(self.home_bound(bound, bounds[-1]))
            else:
                ways.append(0.0)
                homes.append(bounds[-1])
        if not self.exact:
            cells = stack
        curve = ()
        if not self.exact:
            # the bounding curve, anchor and last cell left out (a curve that never left the
            # anchor is the anchor alone: no cells between)
            merged = merge_collinear(self.cell(v) for v in (self.anchor_id, *laid, *ids))
            curve = tuple(merged[1:-1]) if len(merged) > 1 else ()
        return TetherReplay(self, stack, tuple(lengths), tuple(counts), tuple(self.cell(v) for v in cells[1:]),
                            tuple(bounds), curve, tuple(homes), tuple(ways), ways[-1])
