"""An independent oracle for the taut tether in 3-D: pull the whole laid curve tight.

Nothing here calls :mod:`planner.tether`; the only import from the project is the
closed-box raster :func:`planner.geometry.segment_cells`, used to check that the input is a
legal laid curve. Entry point: :func:`taut_length_3d`.

**Definition.** The blocked set ``B`` is the union of the closed unit boxes of the blocked
cells (cell ``(i, j, k)`` is ``[i-1/2, i+1/2] x [j-1/2, j+1/2] x [k-1/2, k+1/2]``, centres at
integer points); cells outside the grid are blocked. The laid curve is the polyline through
the cell centres ``anchor -> contacts -> route[0] -> ... -> route[-1]``; each of its pieces
must touch no blocked closed box (the planner's legal move, ``segment_cells``), so it lies
in the open free space ``O``. The taut tether is the curve obtained by pulling the laid
curve tight with its ends fixed, never through an obstacle: a *locally shortest* curve in
the closure of ``O``, reached from the laid curve by a length-decreasing homotopy, that
never passes through the zero-width gap between two cells that share only an edge or a
corner (a *pinch*: it may lie along a pinch line, on one side). In 3-D such a curve is in
general not the shortest of its homotopy class (a string over a floating box stays on its
side), so the answer is defined by the pulling, not by a global search. A taut string bends
only on convex obstacle edges (a lattice line with one blocked cell of the four around it)
and at lattice vertices (box corners, ends of pinch lines); on a face it runs straight.

**Method** (not an event-driven wrap/unwind stack: the whole laid polyline is shortened at
once, then the bends are solved exactly and the result is verified).

(a) *Homotopy-preserving shortening.* Sweeps of four moves, each replacing a piece of the
polyline by a homotopic piece that is strictly shorter (so lengths decrease monotonically
and the sweeps converge; they stop when a sweep changes nothing):

* *Triangle move* at a vertex ``b`` with neighbours ``a, c``: ``a -> b -> c`` becomes the
  shortest path from ``a`` to ``c`` in the closed triangle ``abc`` that keeps every obstacle
  of the triangle on the far side from ``b``: the convex-hull chain of ``{a, c}`` and the
  obstacle points, i.e. the triangle clipped by each blocked box whose *interior* it meets
  (a triangle lying on a face or touching an edge sees nothing), by each face shared by two
  blocked cells when the triangle lies in that lattice plane (inside the union), and the
  pieces of pinch lines and pinch vertices in the triangle (off the old path). The region
  swept holds no blocked interior point and crosses no pinch: the pieces are homotopic.
  Chain vertices are box-edge points (clipping sets the clipped coordinates exactly;
  coordinates within ``SNAP`` of a lattice plane are put on it).
* *Edge slide* of a vertex ``x`` on a convex edge run (a maximal stretch of a lattice line
  with the same single blocked cell): ``x`` moves along the run to the exact minimiser of
  ``|a - x| + |x - c|`` (1-D unfolding: rotate ``c`` about the line into the plane of ``a``),
  clamped to the run; ``a -> x -> c`` becomes ``chain(a, x, x') + x' + chain(x', x, c)``
  (homotopic: ``a -> x -> x' -> x -> c`` retracts onto the old piece); the step is halved
  until shorter, a few times. The triangle move alone stalls on edges (the plane through
  a bend contains it), the slides alone cannot leave an edge.
* *Corner split* of a vertex on a lattice vertex whose geodesic in the space of
  directions (below) is shorter than pi and bends at axis directions ``w1..wk``: contacts
  ``x + r_i w_i`` on those edges where the chord of the unfolded fan of directions crosses
  them (the first-order best split), at a few scales.
* *Corner merge* of two consecutive contacts on edge runs meeting at a corner into that
  corner, when shorter (slides alone approach it only geometrically). Every 100 sweeps
  without convergence the merge is also tried with the other contacts solved exactly as
  in (b) (the approach to a corner shared by a chain of contacts can be sublinear).

* *Pinch-end move*: a string running along a lattice line that holds pinch segments may be
  held on one side of them while free to leave the line before them: the triangle move of
  the vertex before towards the first pinch end on that line.

A move is kept only if the new polyline still passes :meth:`TautString3D.walk` (checked
for moves near a pinch; elsewhere the string has one side everywhere).

(b) *Exact solve and verification.* With the contacts identified (each on an edge run,
parameter ``t`` along the line, or fixed on a lattice vertex), the length is a convex
function of the ``t``: Gauss-Seidel sweeps of the exact 1-D unfolding (clamped to the runs)
and a Newton polish solve it to ~1e-15. Bends that turn by less than 1e-10 rad are dropped.
The result is then verified independently of how it was found:

* :meth:`TautString3D.walk` follows the string through the free cells: the set of free
  cells holding its current piece (pieces: the parts of segments between lattice-plane
  crossings); at every crossing and vertex the next piece's cells must lie in a *sector*
  of that point (free cells containing it, connected through shared faces; the two free
  cells of a pinch are two sectors) that holds the current ones. So the string stays in the
  closed free space and keeps its side of every pinch, also along a pinch line.
* Every bend ``x`` is locally shortest: the geodesic distance from ``u = (p - x)/|p - x|``
  to ``v = (n - x)/|n - x|`` on the unit sphere inside the union of the sector's cones
  (Dijkstra over u, v and the six axis directions, leaving u and reaching v on the sides
  the string arrives and leaves by, never through a point where two cones meet only in
  that point) is at least pi - 1e-7: the Alexandrov criterion for geodesics in polyhedral
  spaces. On an edge at equilibrium it is exactly pi (sliding along the edge is neutral).

If the verification fails, (a) and (b) are repeated from the current polyline, up to 8
times; then :class:`Undetermined` is raised (no answer rather than a wrong one).

**Whole or stepwise.** ``taut_length_3d(..., stepwise=0)`` pulls the whole laid curve
tight at once (the definition above). A real tether is kept taut all the time: with
``stepwise=n`` the string is pulled tight after every 1/n of every move. In 2-D both are the
one taut string of the homotopy class. In 3-D they can differ, because a slack laid curve
can be pulled onto a wrap that a string kept taut never makes, and a string kept taut can
slip off where the slack one catches: in 80 random 20-25-move walks (10x10x6 20 %, 8x8x8
30 % blocked) 11 differed. The whole pull of a slack curve reaches one of its local minima,
the one these moves find (any locally shortest string it returns is verified, but another
shortening could stop at another); a string kept taut has little slack to choose with. An
event-driven model of a tether that is taut at every moment compares with ``stepwise``, and
with a fine one: ``stepwise=1`` still has the slack of a whole move, which near a vertex
can pull the string onto the other side of it. Seed 4, walk 10 of the voxel worlds of
``python -m tests.tether3d_compare`` (8x8x6, 15 %), at cell 13: ``stepwise`` 1, 2 and 4
give 2.2882 (one contact), 8, 16, 32 and 64 give 2.5156 (two contacts round the vertex).
On the 10 walks of seeds 3 and 4 that still differed from the model, 16 and 64 agreed at
every cell; :func:`taut_lengths_3d` with ``stepwise=16`` is the reference the tests use.

At a vertex the string kept taut is still not always unique: two contacts on two edges of
one corner, close to it, can either stay a pair or merge into the corner and leave it on a
third edge; which happens depends on how the string gets there (here: on the order of this
method's moves, whose merge is taken whenever it is shorter mid-pull; in a real tether: on
friction and speed). Such a string bends the same way at every point and is locally
shortest either way.

**Tolerances.** A coordinate within 1e-9 of a half-integer is on that lattice plane.
Lengths are stationary in the bend positions and the positions are solved to ~1e-15, so
lengths are exact to rounding (the pillar-world cross-check agrees to ~1e-16 relative).

**Not handled.** 2-D grids (use :mod:`tests.tether_oracle`). Degenerate laid curves for
which the pulled string has two equally good sides (a saddle: laid exactly over the middle
of a ridge), where the local minimum reached depends on the method. Laid pieces that touch
blocked boxes (rejected as input). A string the method cannot verify raises
:class:`Undetermined`; none did in about 2,400 random walks of 20-40 moves in worlds from
6x6x6 to 12x12x4, 20-45 % blocked (dense clusters of pinches are where it could).

**Speed.** A 20-move walk in a 20 % blocked 10x10x6 world: ~12 ms median, 80 ms at the
90th percentile, 0.44 s the slowest of 100 (CPU time); a 25-move walk, 25 % blocked: 25 ms
median, the slowest of 400 (it needed the solved merges) 2.7 s.
"""

from __future__ import annotations

import heapq
import itertools
import math

import numpy as np

from planner.geometry import segment_cells

__all__ = ["taut_length_3d", "taut_lengths_3d", "TautString3D", "Undetermined"]


class Undetermined(RuntimeError):
    """The shortening found no string it could verify (see "Not handled" above): the
    oracle gives no answer rather than a wrong one."""

ON_PLANE = 1e-9  # a coordinate this close to a half-integer is on that lattice plane
DIR_TOL = 1e-11  # a direction component this small counts as zero
ANGLE_TOL = 1e-7  # link distance at least pi - this is taut
STRAIGHT = 1e-10  # turning angle below this is no bend
SNAP = 1e-7  # a chain vertex this close to a lattice plane is put on it


def _split_patterns() -> np.ndarray:
    """For each pattern of a lattice vertex's eight cells (bit k blocked, k over
    itertools.product((0, 1), repeat=3)), whether its free cells form several groups
    connected through shared faces."""
    offs = list(itertools.product((0, 1), repeat=3))
    out = np.zeros(256, dtype=bool)
    for code in range(256):
        free = [k for k in range(8) if not code >> k & 1]
        seen, groups = set(), 0
        for k in free:
            if k in seen:
                continue
            groups += 1
            stack = [k]
            seen.add(k)
            while stack:
                m = stack.pop()
                for n in free:
                    if n not in seen and sum(a != b for a, b in zip(offs[m], offs[n])) == 1:
                        seen.add(n)
                        stack.append(n)
        out[code] = groups > 1
    return out


_SPLIT_PATTERNS = _split_patterns()


def _half(v: float):
    """The half-integer ``v`` lies on (within ON_PLANE), else None."""
    h = math.floor(v) + 0.5
    return h if abs(v - h) < ON_PLANE else None


def _norm(v) -> float:
    return math.sqrt(float(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]))


class TautString3D:
    """The oracle for one occupancy grid (caches its blocked boxes)."""

    def __init__(self, blocked: np.ndarray):
        blocked = np.asarray(blocked, dtype=bool)
        if blocked.ndim != 3:
            raise ValueError(f"blocked: expected a 3-D array, got shape {blocked.shape}")
        self.blocked = blocked
        self.shape = blocked.shape
        self.boxes = np.argwhere(blocked).astype(np.float64)  # centres of blocked cells
        self._sector_cache: dict = {}
        self._config_cache: dict = {}
        self._pinches()

    def _pinches(self):
        """The zero-width gaps: unit edge segments with two diagonal blocked cells of the
        four around them (the other two free), and lattice vertices whose free cells fall
        into several face-connected groups (a table of the 256 patterns of a vertex's
        eight cells)."""
        pad = np.pad(self.blocked, 1, constant_values=True)
        segs = []
        for axis in range(3):
            o1, o2 = [k for k in range(3) if k != axis]
            q = np.moveaxis(pad, (o1, o2, axis), (0, 1, 2))[:, :, 1:-1]
            b00, b10, b01, b11 = q[:-1, :-1], q[1:, :-1], q[:-1, 1:], q[1:, 1:]
            mask = (b00 & b11 & ~b10 & ~b01) | (b10 & b01 & ~b00 & ~b11)
            for h1, h2, layer in np.argwhere(mask):
                p = [0.0, 0.0, 0.0]
                p[o1], p[o2], p[axis] = h1 - 0.5, h2 - 0.5, layer - 0.5
                r = list(p)
                r[axis] = layer + 0.5
                segs.append((p, r))
        self.pinch_segs = np.array(segs, dtype=np.float64).reshape(-1, 2, 3)
        code = np.zeros(tuple(n + 1 for n in self.shape), dtype=np.int64)
        for bit, (di, dj, dk) in enumerate(itertools.product((0, 1), repeat=3)):
            sl = pad[di : di + self.shape[0] + 1, dj : dj + self.shape[1] + 1, dk : dk + self.shape[2] + 1]
            code |= sl.astype(np.int64) << bit
        verts = np.argwhere(_SPLIT_PATTERNS[code]) - 0.5
        self.pinch_verts = verts.astype(np.float64).reshape(-1, 3)

    # -- cells ----------------------------------------------------------------------------
    def is_blocked(self, c) -> bool:
        i, j, k = c
        nx, ny, nz = self.shape
        return not (0 <= i < nx and 0 <= j < ny and 0 <= k < nz) or bool(self.blocked[i, j, k])

    def _cells_at(self, x):
        """Cells whose closed box contains ``x``: list of (cell, sides) where ``sides[i]``
        is +1/-1 when x lies on the cell's lower/upper face in axis i, 0 when inside."""
        choices = []
        for v in x:
            h = _half(v)
            if h is None:
                choices.append(((int(round(v)), 0),))
            else:
                choices.append(((int(h - 0.5), -1), (int(h + 0.5), 1)))
        out = []
        for combo in itertools.product(*choices):
            out.append((tuple(c for c, _ in combo), tuple(s for _, s in combo)))
        return out

    def sector_cells(self, x):
        """The free sectors at ``x``: lists of (cell, sides) of the free cells containing x
        (``sides`` as in :meth:`_cells_at`), grouped by connection through shared faces.
        They depend only on which lattice planes x lies on and the cell it is in."""
        key = tuple(h if (h := _half(v)) is not None else int(round(v)) + 0.25 for v in x)
        hit = self._sector_cache.get(key)
        if hit is None:
            hit = self._sector_cells(x)
            self._sector_cache[key] = hit
        return hit

    def _sector_cells(self, x):
        free = [(c, s) for c, s in self._cells_at(x) if not self.is_blocked(c)]
        n = len(free)
        parent = list(range(n))

        def find(i):
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for i in range(n):
            for j in range(i + 1, n):
                if sum(a != b for a, b in zip(free[i][0], free[j][0])) == 1:
                    parent[find(i)] = find(j)
        groups: dict = {}
        for i in range(n):
            groups.setdefault(find(i), []).append(free[i])
        return list(groups.values())

    def sectors(self, x):
        """The free sectors at ``x`` as lists of the cones' side vectors."""
        return [[s for _, s in sec] for sec in self.sector_cells(x)]

    @staticmethod
    def _in_cone(s, d) -> bool:
        return all(si * di >= -DIR_TOL for si, di in zip(s, d))

    @classmethod
    def _in_sector(cls, sector, d) -> bool:
        return any(cls._in_cone(s, d) for s in sector)

    @staticmethod
    def _adjacent(s, t) -> bool:
        """Two cells at a point (given by their side vectors) share a face there."""
        return sum(a != b for a, b in zip(s, t)) == 1

    @classmethod
    def _components(cls, sector, idx):
        """Components (frozensets of indices into ``sector``) of the cells ``idx`` under
        face adjacency."""
        idx = list(idx)
        comps: list = []
        seen: set = set()
        for i in idx:
            if i in seen:
                continue
            comp, stack = {i}, [i]
            seen.add(i)
            while stack:
                k = stack.pop()
                for m in idx:
                    if m not in seen and cls._adjacent(sector[k], sector[m]):
                        seen.add(m)
                        comp.add(m)
                        stack.append(m)
            comps.append(frozenset(comp))
        return comps

    @classmethod
    def _cells_dir(cls, sector, d):
        return [i for i, s in enumerate(sector) if cls._in_cone(s, d)]

    @classmethod
    def _arc(cls, sector, p, comp_p, q):
        """Follow the minor great-circle arc p -> q through the cones of the sector,
        starting in component ``comp_p`` of the cones at p; the component of the cones at q
        it arrives in, or None when the arc leaves the sector or passes a pinch of the
        space of directions (two cones meeting only in a point of the arc)."""
        ts = []
        for i in range(3):
            den = p[i] - q[i]
            if abs(den) > 1e-15:
                t = p[i] / den
                if 1e-12 < t < 1.0 - 1e-12:
                    ts.append(t)
        merged: list = []
        for t in sorted(ts):  # axes crossing together: one breakpoint (a corner of cones)
            if not merged or t - merged[-1] > 1e-12:
                merged.append(t)
        ts = merged
        bounds = [0.0, *ts, 1.0]
        pieces = []
        for a, b in zip(bounds[:-1], bounds[1:]):
            m = (1 - (a + b) / 2) * p + (a + b) / 2 * q
            cells = set(cls._cells_dir(sector, m / _norm(m)))
            if not cells:
                return None
            pieces.append(cells)
        if not (pieces[0] & comp_p):
            return None
        for k, t in enumerate(ts):
            d = (1 - t) * p + t * q
            d = d / _norm(d)
            comps = cls._components(sector, cls._cells_dir(sector, d))
            if not any(pieces[k] & c and pieces[k + 1] & c for c in comps):
                return None
        for c in cls._components(sector, cls._cells_dir(sector, q)):
            if pieces[-1] & c:
                return c
        return None

    @classmethod
    def link_distance(cls, sector, u, v) -> float:
        """Geodesic distance between unit vectors u and v on the sphere inside the union of
        the sector's cones, never through a point where two cones meet only in that point
        (inf if not connected)."""
        return cls.link_path(sector, u, v)[0]

    @classmethod
    def link_path(cls, sector, u, v, start=None, end=None):
        """(distance, the axis directions the geodesic bends at) for :meth:`link_distance`:
        Dijkstra over (direction, component of the cones there) with u, v and the six axis
        directions, the only places where a geodesic of such a region can bend. ``start``
        and ``end`` (sets of indices into ``sector``): leave u, reach v, in a component of
        the cones there that meets them."""
        nodes = [u, v] + [np.array(e, dtype=float) * s for e in np.eye(3) for s in (1, -1)]
        # (an axis direction equal to u or v is u or v: a zero-length arc between two
        # copies could jump between the sides of a pinch)
        nodes = nodes[:2] + [
            w for w in nodes[2:] if cls._cells_dir(sector, w) and min(_norm(w - u), _norm(w - v)) > 1e-12
        ]
        comps = [cls._components(sector, cls._cells_dir(sector, w)) for w in nodes]
        dist: dict = {}
        prev: dict = {}
        heap: list = []
        for c in comps[0]:
            if start is None or c & start:
                dist[(0, c)] = 0.0
                heap.append((0.0, 0, sorted(c), c))
        heapq.heapify(heap)
        while heap:
            d, i, _, c = heapq.heappop(heap)
            if d > dist.get((i, c), math.inf):
                continue
            if i == 1 and (end is None or c & end):
                bends = []
                state = prev.get((i, c))
                while state is not None and state[0] != 0:
                    bends.append(nodes[state[0]])
                    state = prev.get(state)
                return d, bends[::-1]
            for j in range(1, len(nodes)):
                if j == i:
                    continue
                cosang = float(np.clip(nodes[i] @ nodes[j], -1.0, 1.0))
                if cosang < -1 + 1e-14:
                    continue  # antipodal: no unique arc
                cj = cls._arc(sector, nodes[i], c, nodes[j])
                if cj is None:
                    continue
                nd = d + math.acos(cosang)
                if nd < dist.get((j, cj), math.inf):
                    dist[(j, cj)] = nd
                    prev[(j, cj)] = (i, c)
                    heapq.heappush(heap, (nd, j, sorted(cj), cj))
        return math.inf, []

    # -- verification -------------------------------------------------------------------------
    def _breaks(self, P, Q):
        """Parameters in [0, 1] where the segment P -> Q crosses lattice planes, with 0, 1."""
        d = Q - P
        ts = {0.0, 1.0}
        for i in range(3):
            if abs(d[i]) < 1e-15:
                continue
            lo, hi = sorted((P[i], Q[i]))
            h = math.floor(lo) + 0.5
            if h < lo - ON_PLANE:
                h += 1
            while h <= hi + ON_PLANE:
                t = (h - P[i]) / d[i]
                if -1e-12 <= t <= 1 + 1e-12:
                    ts.add(min(1.0, max(0.0, t)))
                h += 1
        merged: list = []
        for t in sorted(ts):
            if not merged or t - merged[-1] > 1e-13:
                merged.append(t)
        merged[-1] = 1.0
        return merged

    def walk(self, pts):
        """Follow the string through the free cells: for every vertex, (the sectors of the
        vertex it is in, as lists of (cell, sides); the free cells that can hold the piece
        that arrives; those that can hold the piece that leaves), or None where the string
        is not in the closed free space or changes sides of a pinch.

        Pieces are the parts of the segments between lattice-plane crossings; a piece can
        lie in the free cells containing it. Going forwards, the next piece's cells must lie
        in a sector of the point between (crossing or vertex) that holds the current ones;
        the same backwards from the far end; a piece keeps the cells both passes allow
        (along a pinch line the string is on one side, which may be fixed only further on)."""
        points, vertex_at = [], []  # the points between pieces; vertex k -> its point
        for k, p in enumerate(pts):
            if k and _norm(p - pts[k - 1]) < 1e-13:
                vertex_at.append(len(points) - 1)
                continue
            if k:
                P, Q = pts[k - 1], p
                for t in self._breaks(P, Q)[1:-1]:
                    points.append(P + t * (Q - P))
            vertex_at.append(len(points))
            points.append(p)
        cells = []
        for y0, y1 in zip(points[:-1], points[1:]):
            mid = 0.5 * (y0 + y1)
            cells.append({c for c, _ in self._cells_at(mid) if not self.is_blocked(c)})
        n = len(cells)
        if n == 0:  # the string is a point
            free = self.sector_cells(pts[0])
            return None if not free else [(free, set(), set()) for _ in pts]

        def sweep(order, point_before):
            state = {c for c, _ in self._cells_at(points[point_before(order[0])]) if not self.is_blocked(c)}
            out = [None] * n
            for j in order:
                y = points[point_before(j)]
                allowed = {c for sec in self.sector_cells(y) if any(c in state for c, _ in sec) for c, _ in sec}
                state = cells[j] & allowed
                if not state:
                    return None
                out[j] = state
            return out

        fwd = sweep(list(range(n)), lambda j: j)
        bwd = sweep(list(range(n - 1, -1, -1)), lambda j: j + 1) if fwd is not None else None
        if fwd is None or bwd is None:
            return None
        both = [f & b for f, b in zip(fwd, bwd)]
        if not all(both):
            return None
        out = []
        for k in vertex_at:
            cin = both[k - 1] if k > 0 else both[0]
            cout = both[k] if k < n else both[-1]
            secs = [sec for sec in self.sector_cells(points[k]) if any(c in cin for c, _ in sec)]
            out.append((secs, cin, cout))
        return out

    def segment_free(self, P, Q) -> bool:
        """Whether the closed segment P -> Q stays in the closure of the free space without
        passing through a pinch (see :meth:`walk`)."""
        return self.walk([np.asarray(P, dtype=float), np.asarray(Q, dtype=float)]) is not None

    def point_passes(self, x, d_in, d_out) -> bool:
        """Whether a string through x with directions -d_in (back) and d_out (on) stays in
        one free sector there."""
        back = -np.asarray(d_in, dtype=float)
        on = np.asarray(d_out, dtype=float)
        return any(self._in_sector(sec, back) and self._in_sector(sec, on) for sec in self.sectors(x))

    def bend_ok(self, p, x, n, where=None) -> bool:
        """Whether the polyline ``p -> x -> n`` is locally shortest at x. ``where`` is the
        vertex's entry of :meth:`walk` (sectors, cells in, cells out): the geodesic in the
        space of directions must leave u on the side the string arrives from and reach v
        on the side it leaves to (it matters along a pinch, which has two)."""
        u = p - x
        v = n - x
        u = u / _norm(u)
        v = v / _norm(v)
        if where is None:
            where = self.walk([p, x, n])[1]
        secs, cells_in, cells_out = where
        for sec in secs:
            names = [c for c, _ in sec]
            if not (set(names) & cells_in and set(names) & cells_out):
                continue
            sides = [sd for _, sd in sec]
            start = {i for i, c in enumerate(names) if c in cells_in}
            end = {i for i, c in enumerate(names) if c in cells_out}
            return self.link_path(sides, u, v, start, end)[0] >= math.pi - ANGLE_TOL
        return False

    def verify(self, pts) -> tuple[bool, str]:
        """(True, "") when the polyline is in the closed free space, never changes sides of
        a pinch, and is locally shortest at every vertex; else (False, the reason)."""
        secs = self.walk(pts)
        if secs is None:
            return False, "the string leaves the free space or passes a pinch"
        for i in range(1, len(pts) - 1):
            if not self.bend_ok(pts[i - 1], pts[i], pts[i + 1], secs[i]):
                return False, f"bend {i} at {pts[i]} is not taut"
        return True, ""

    # -- the triangle move ----------------------------------------------------------------------
    def _sections(self, a, b, c):
        """Vertices of the triangle abc clipped by every blocked box whose interior it meets."""
        tri = np.array([a, b, c])
        lo = tri.min(axis=0)
        hi = tri.max(axis=0)
        if len(self.boxes) == 0:
            return []
        sel = np.all((self.boxes - 0.5 < hi - 1e-12) & (self.boxes + 0.5 > lo + 1e-12), axis=1)
        out = []
        for centre in self.boxes[sel]:
            poly = [a, b, c]
            for axis in range(3):
                for bound, sign in ((centre[axis] - 0.5, 1.0), (centre[axis] + 0.5, -1.0)):
                    poly = _clip(poly, axis, bound, sign)
                    if len(poly) < 3:
                        break
                if len(poly) < 3:
                    break
            if len(poly) < 3:
                continue
            arr = np.array(poly)
            # meets the interior: not all on one face plane, and of positive area
            on_face = any(
                np.all(np.abs(arr[:, ax] - (centre[ax] + s * 0.5)) < 1e-12) for ax in range(3) for s in (-1, 1)
            )
            if on_face:
                continue
            area = 0.0
            for q, r in zip(arr[1:-1], arr[2:]):
                area += _norm(_cross(q - arr[0], r - arr[0]))
            if area < 1e-20:
                continue
            out.extend(poly)
        out.extend(self._double_faces(a, b, c, lo, hi))
        return out

    def _double_faces(self, a, b, c, lo, hi):
        """A triangle lying in a lattice plane meets the blocked interior where the cells
        on both sides of the plane are blocked (their shared face is inside the union):
        the triangle clipped by each such face."""
        out = []
        for axis in range(3):
            h = _half(a[axis])
            if h is None or not all(abs(p[axis] - h) < 1e-12 for p in (a, b, c)):
                continue
            o1, o2 = [k for k in range(3) if k != axis]
            for i in range(int(math.floor(lo[o1] + 0.5)), int(math.ceil(hi[o1] - 0.5)) + 1):
                for j in range(int(math.floor(lo[o2] + 0.5)), int(math.ceil(hi[o2] - 0.5)) + 1):
                    c1 = [0, 0, 0]
                    c1[o1], c1[o2], c1[axis] = i, j, int(h - 0.5)
                    c2 = list(c1)
                    c2[axis] = int(h + 0.5)
                    if not (self.is_blocked(c1) and self.is_blocked(c2)):
                        continue
                    poly = [np.array([a[0], a[1], a[2]]), b.copy(), c.copy()]
                    for ax, centre in ((o1, i), (o2, j)):
                        for bound, sign in ((centre - 0.5, 1.0), (centre + 0.5, -1.0)):
                            if len(poly) >= 3:
                                poly = _clip(poly, ax, bound, sign)
                    if len(poly) < 3:
                        continue
                    arr = np.array(poly)
                    area = sum(_norm(_cross(q - arr[0], r - arr[0])) for q, r in zip(arr[1:-1], arr[2:]))
                    if area > 1e-20:
                        out.extend(poly)
        return out

    def _pinch_points(self, a, b, c):
        """Points of the pinches (:meth:`_pinches`) in the closed triangle abc that the
        sweep from a -> b -> c towards a -> c would cross: every piece of a pinch in the
        triangle, unless it lies on the old path a -> b -> c."""
        tri = np.array([a, b, c])
        lo = tri.min(axis=0) - 1e-9
        hi = tri.max(axis=0) + 1e-9
        n = _cross(b - a, c - a)
        n = n / _norm(n)
        pieces = []
        if len(self.pinch_segs):
            segs = self.pinch_segs
            sel = np.all((segs.min(axis=1) <= hi) & (segs.max(axis=1) >= lo), axis=1)
            for p, q in segs[sel]:
                piece = _segment_in_triangle(p, q, a, b, c, n)
                if piece is not None:
                    pieces.append(piece)
        if len(self.pinch_verts):
            vs = self.pinch_verts
            sel = np.all((vs <= hi) & (vs >= lo), axis=1)
            for v in vs[sel]:
                if abs((v - a) @ n) < 1e-12 and _in_triangle(v, a, b, c, n):
                    pieces.append((v, v))
        out = []
        for r1, r2 in pieces:
            if (_on_segment(r1, a, b) and _on_segment(r2, a, b)) or (_on_segment(r1, b, c) and _on_segment(r2, b, c)):
                continue
            out.extend([r1, r2])
        return out

    def chain(self, a, b, c):
        """Interior vertices of the shortest path a -> c in the triangle abc homotopic to
        a -> b -> c (obstacle sections kept on the far side from b)."""
        ab = b - a
        cb = b - c
        if _norm(ab) < 1e-13 or _norm(cb) < 1e-13:
            return []
        ac = c - a
        Lac = _norm(ac)
        nrm = _cross(ab, ac)
        if _norm(nrm) <= 1e-14 * max(1.0, _norm(ab) * max(Lac, 1e-300)):
            return []  # collinear: the string retracts along its own segment
        pts = self._sections(a, b, c) + self._pinch_points(a, b, c)
        if not pts:
            return []
        ex = ac / Lac  # a != c: a == c is collinear
        ey = _cross(nrm / _norm(nrm), ex)  # orthogonal to ex to rounding, even for a sliver
        if ey @ ab < 0:
            ey = -ey
        cand = [a, c] + [p for p in pts if _norm(p - a) > 1e-12 and _norm(p - c) > 1e-12]
        xy = [((p - a) @ ex, (p - a) @ ey) for p in cand]
        hull = _hull(xy)  # CCW indices, strictly convex
        if 0 not in hull or 1 not in hull:
            # a or c is not extreme (numerical): fall back to keeping b
            return [b]
        # CCW from a: a -> c along y = 0 is the lower edge; the chain is c -> ... -> a
        k = hull.index(1)
        out = []
        while True:
            k = (k + 1) % len(hull)
            if hull[k] == 0:
                break
            out.append(_snap(cand[hull[k]]))
        out.reverse()
        return out

    # -- edge runs ----------------------------------------------------------------------------------
    def _config(self, axis, fixed, layer):
        """The blocked pattern around the lattice line along ``axis`` with the other two
        coordinates ``fixed`` (half-integers), at cell index ``layer``: ("edge", s1, s2) for
        one blocked cell of the four (a convex edge, the blocked cell on sides s1, s2),
        ("pinch", s) for two diagonal ones (s = s1 * s2 of the blocked pair), else None."""
        key = (axis, fixed[0], fixed[1], layer)
        hit = self._config_cache.get(key, False)
        if hit is False:
            hit = self._config_cache[key] = self._config_uncached(axis, fixed, layer)
        return hit

    def _config_uncached(self, axis, fixed, layer):
        others = [i for i in range(3) if i != axis]
        hits = []
        for s1 in (-1, 1):
            for s2 in (-1, 1):
                c = [0, 0, 0]
                c[axis] = layer
                c[others[0]] = int(fixed[0] + 0.5 * s1)
                c[others[1]] = int(fixed[1] + 0.5 * s2)
                if self.is_blocked(c):
                    hits.append((s1, s2))
        if len(hits) == 1:
            return ("edge", *hits[0])
        if len(hits) == 2 and hits[0][0] != hits[1][0] and hits[0][1] != hits[1][1]:
            return ("pinch", hits[0][0] * hits[0][1])
        return None

    def runs_at(self, x):
        """Convex edge runs through or ending at x: list of (axis, fixed, lo, hi), a maximal
        stretch of the lattice line along ``axis`` through x with the same single blocked
        cell of four (:meth:`_config`); at a layer boundary, the runs on either side. (No
        runs along pinches: a taut string never bends inside a pinch, each of whose two
        free sides is a convex wedge, and a triangle move never puts a vertex there.)"""
        halves = [_half(v) for v in x]
        out = []
        for axis in range(3):
            others = [i for i in range(3) if i != axis]
            if halves[others[0]] is None or halves[others[1]] is None:
                continue
            fixed = (halves[others[0]], halves[others[1]])
            h = halves[axis]
            if h is None:
                starts = [(int(round(x[axis])), int(round(x[axis])))]
            else:
                starts = [(int(h + 0.5), int(h + 0.5)), (int(h - 0.5), int(h - 0.5))]
            for lo_l, hi_l in starts:
                q = self._config(axis, fixed, lo_l)
                if q is None or q[0] != "edge":
                    continue
                while self._config(axis, fixed, lo_l - 1) == q:
                    lo_l -= 1
                while self._config(axis, fixed, hi_l + 1) == q:
                    hi_l += 1
                run = (axis, fixed, lo_l - 0.5, hi_l + 0.5)
                if run not in out:
                    out.append(run)
        return out

    # -- the shortening ------------------------------------------------------------------------------
    def _slide(self, a, x, c):
        """Best slide of x along a convex edge run: (new interior points, gain) or None."""
        best = None
        base = _norm(x - a) + _norm(c - x)
        for axis, _fixed, lo, hi in self.runs_at(x):
            t = _unfold(a, c, axis, x)
            t = min(hi, max(lo, t))
            step = t - x[axis]
            for _ in range(6):
                if abs(step) < 1e-13:
                    break
                x2 = x.copy()
                x2[axis] = x[axis] + step
                if abs(x2[axis] - lo) < 1e-13:
                    x2[axis] = lo
                if abs(x2[axis] - hi) < 1e-13:
                    x2[axis] = hi
                new = [*self.chain(a, x, x2), x2, *self.chain(x2, x, c)]
                L = _polylen([a, *new, c])
                if base - L > 1e-15 * max(1.0, base):
                    if best is None or base - L > best[1]:
                        best = (new, base - L)
                    break
                step /= 2
        return best

    def _junctions_ok(self, pts, i, k, new) -> bool:
        """Whether the polyline with pts[i:i+k] replaced by ``new`` is still a string in the
        free space that keeps its side of every pinch (:meth:`walk`)."""
        piece = np.array([pts[i - 1], *new, pts[min(i + k, len(pts) - 1)]])
        lo = piece.min(axis=0) - 1e-9
        hi = piece.max(axis=0) + 1e-9
        segs, verts = self.pinch_segs, self.pinch_verts
        near = bool(np.any(np.all((segs.min(axis=1) <= hi) & (segs.max(axis=1) >= lo), axis=1))) or bool(
            np.any(np.all((verts <= hi) & (verts >= lo), axis=1))
        )
        # away from every pinch the string has one side everywhere: the moves keep it free
        return not near or self.walk([*pts[:i], *new, *pts[i + k :]]) is not None

    def sweep(self, pts):
        """One sweep over the whole polyline: triangle moves, then slides, corner splits and
        corner merges; returns the new polyline and the largest vertex displacement (1 for
        a structural change). A move is kept only if the string stays in one free sector
        where it joins the rest (:meth:`_junctions_ok`)."""
        pts = _dedupe(pts)
        moved = 0.0
        i = 1
        while i < len(pts) - 1:
            a, b, c = pts[i - 1], pts[i], pts[i + 1]
            new = self.chain(a, b, c)
            gain = _norm(b - a) + _norm(c - b) - _polylen([a, *new, c])
            if (new and gain <= 1e-15 * max(1.0, _norm(c - a))) or not self._junctions_ok(pts, i, 1, new):
                i += 1
                continue
            moved = 1.0
            pts[i : i + 1] = new
            i = max(1, i - 1) if not new else i + len(new)
        i = 1
        while i < len(pts) - 1:
            new = self._to_pinch_end(pts[i - 1], pts[i], pts[i + 1])
            if new is None or not self._junctions_ok(pts, i, 1, new):
                rev = self._to_pinch_end(pts[i + 1], pts[i], pts[i - 1])
                new = None if rev is None else rev[::-1]
                if new is None or not self._junctions_ok(pts, i, 1, new):
                    i += 1
                    continue
            moved = 1.0
            pts[i : i + 1] = new
            i += len(new)
        for kind in ("slide", "split", "merge"):
            i = 1
            while i < len(pts) - (2 if kind == "merge" else 1):
                if kind == "slide":
                    s = self._slide(pts[i - 1], pts[i], pts[i + 1])
                    new, k = (None, 1) if s is None else (s[0], 1)
                elif kind == "split":
                    new, k = self._split(pts[i - 1], pts[i], pts[i + 1]), 1
                else:
                    new, k = self._merge(pts[i - 1], pts[i], pts[i + 1], pts[i + 2]), 2
                if new is None or not self._junctions_ok(pts, i, k, new):
                    i += 1
                    continue
                moved = max(moved, _norm(new[0] - pts[i]) if (kind == "slide" and len(new) == 1) else 1.0)
                pts[i : i + k] = new
                i += len(new)
        return _dedupe(pts), moved

    def _split(self, p, x, n):
        """A contact on a box corner x that the string would leave by sliding onto two or
        more of the corner's edges (it slips across the faces between them): when the
        geodesic from u = (p - x)/|p - x| to v = (n - x)/|n - x| in the space of directions
        at x is shorter than pi and bends at axis directions w1..wk (edges of the corner),
        put contacts q_i = x + r_i w_i where the chord of the unfolded fan of directions
        crosses them (the first-order shortest split), scaled to fit the edge runs; keep
        the shortest of a few scales if shorter. Homotopic: p -> x -> n retracts from
        p -> x -> q1 -> x -> ... -> qk -> x -> n, whose triangles become their chains."""
        if any(_half(v) is None for v in x) or _norm(p - x) < 1e-13 or _norm(n - x) < 1e-13:
            return None
        u = (p - x) / _norm(p - x)
        v = (n - x) / _norm(n - x)
        walked = self.walk([p, x, n])
        if walked is None:
            return None
        secs, cells_in, cells_out = walked[1]
        total, bends = math.inf, []
        for sec in secs:
            names = [c for c, _ in sec]
            start = {i for i, c in enumerate(names) if c in cells_in}
            end = {i for i, c in enumerate(names) if c in cells_out}
            if start and end:
                total, bends = self.link_path([sd for _, sd in sec], u, v, start, end)
                break
        if not bends or total >= math.pi - ANGLE_TOL:
            return None
        dirs = [u, *bends, v]
        phis = np.cumsum([0.0] + [math.acos(float(np.clip(a @ b, -1, 1))) for a, b in zip(dirs[:-1], dirs[1:])])
        half = phis[-1] / 2
        ratio = [math.cos(half) / math.cos(phi - half) for phi in phis[1:-1]]  # r_i / R
        runs = self.runs_at(x)
        scale = min(_norm(p - x), _norm(n - x))
        for w, r in zip(bends, ratio):
            axis = int(np.argmax(np.abs(w)))
            sign = float(np.sign(w[axis]))
            spans = [sign * (end - x[axis]) for ax, _f, lo, hi in runs if ax == axis for end in (lo, hi)]
            spans = [sp for sp in spans if sp > 1e-12]
            if not spans:
                return None
            scale = min(scale, max(spans) / r)
        base = _norm(x - p) + _norm(n - x)
        best = None
        for frac in (1.0, 0.5, 0.1, 1e-2, 1e-4):
            qs = []
            for w, r in zip(bends, ratio):
                q = x + (scale * frac * r) * w
                axis = int(np.argmax(np.abs(w)))
                q[[k for k in range(3) if k != axis]] = x[[k for k in range(3) if k != axis]]
                qs.append(q)
            new = list(self.chain(p, x, qs[0]))
            for q1, q2 in zip(qs[:-1], qs[1:]):
                new += [q1, *self.chain(q1, x, q2)]
            new += [qs[-1], *self.chain(qs[-1], x, n)]
            total_len = _polylen([p, *new, n])
            if base - total_len > 1e-15 * max(1.0, base) and (best is None or total_len < best[1]):
                best = (new, total_len)
        return None if best is None else best[0]

    def _to_pinch_end(self, a, b, c):
        """When b -> c runs along a lattice line that holds pinch segments, the string along
        them may be held on one side while it is free to leave the line before them: the
        triangle move of b towards the first end of such a segment q between b and c,
        ``a -> b -> q`` -> its chain, keeping q; None unless shorter."""
        d = c - b
        axis = int(np.argmax(np.abs(d)))
        if _norm(d) < 1e-13 or any(abs(d[k]) > 0 for k in range(3) if k != axis):
            return None
        others = [k for k in range(3) if k != axis]
        if any(_half(b[k]) is None for k in others) or not len(self.pinch_segs):
            return None
        segs = self.pinch_segs
        on = np.all(np.abs(segs[:, 0, others] - b[others]) < 1e-12, axis=1) & (segs[:, 0, axis] != segs[:, 1, axis])
        if not on.any():
            return None
        sign = 1.0 if d[axis] > 0 else -1.0
        ends = sorted({float(t) for t in segs[on][:, :, axis].ravel()}, key=lambda t: sign * t)
        ends = [t for t in ends if 1e-12 < sign * (t - b[axis]) < abs(d[axis]) - 1e-12]
        if not ends:
            return None
        q = b.copy()
        q[axis] = ends[0]
        new = [*self.chain(a, b, q), q]
        if _norm(b - a) + _norm(q - b) - _polylen([a, *new]) <= 1e-15 * max(1.0, _norm(q - a)):
            return None
        return new

    def _meeting_points(self, v, w):
        """Lattice vertices where an edge run through v meets an edge run through w (both
        runs containing the point, ends included)."""
        out = []
        for a1, f1, lo1, hi1 in self.runs_at(v):
            line1 = {k: f for k, f in zip([k for k in range(3) if k != a1], f1)}
            for a2, f2, lo2, hi2 in self.runs_at(w):
                if a1 == a2:
                    continue
                line2 = {k: f for k, f in zip([k for k in range(3) if k != a2], f2)}
                q = np.zeros(3)
                ok = True
                for k in range(3):
                    vals = [line[k] for line in (line1, line2) if k in line]
                    if len(set(vals)) != 1:
                        ok = False
                        break
                    q[k] = vals[0]
                if ok and lo1 <= q[a1] <= hi1 and lo2 <= q[a2] <= hi2 and not any(_norm(q - e) == 0 for e in out):
                    out.append(q)
        return out

    def _merge(self, p, v, w, n):
        """Two consecutive contacts v, w on edge runs that meet at a box corner Q (the
        string closing in on the corner from two edges, which the slides approach only
        geometrically): replace them by Q when that is shorter. Homotopic: the small
        triangle v, w, Q must meet no blocked interior and no pinch, then p -> v -> Q and
        Q -> w -> n become their triangle chains."""
        base = _norm(v - p) + _norm(w - v) + _norm(n - w)
        best = None
        for q in self._meeting_points(v, w):
            if _norm(_cross(w - v, q - v)) > 1e-14 and (self._sections(v, w, q) or self._pinch_points(v, w, q)):
                continue
            new = [*self.chain(p, v, q), q, *self.chain(q, w, n)]
            total = _polylen([p, *new, n])
            if base - total > 1e-15 * max(1.0, base) and (best is None or total < best[1]):
                best = (new, total)
        return None if best is None else best[0]

    def shorten(self, pts, max_sweeps=500):
        """Sweeps until nothing moves. Every 100 sweeps without that, contacts closing in
        on a corner together with their neighbours (a slow, sublinear approach) are tried
        merged with the rest of the string solved exactly (:meth:`_solved_merges`)."""
        for k in range(1, max_sweeps + 1):
            before = _polylen(pts)
            pts, moved = self.sweep(pts)
            after = _polylen(pts)
            if moved < 1e-12 and before - after <= 1e-14 * max(1.0, after):
                return pts
            if k % 100 == 0:
                pts = self._solved_merges(pts)
        raise Undetermined("the shortening did not converge")

    def _solved_merges(self, pts, near=1e-2):
        """The polyline, or a shorter one with two consecutive contacts within ``near`` of
        the corner where their runs meet replaced by that corner, both with every contact
        solved exactly on its run (:meth:`solve`); kept only if it passes :meth:`walk`."""
        best = self.solve(pts)
        best_len = _polylen(best)
        if self.walk(best) is None:
            best, best_len = pts, _polylen(pts)
        for i in range(1, len(pts) - 2):
            for q in self._meeting_points(pts[i], pts[i + 1]):
                if max(_norm(pts[i] - q), _norm(pts[i + 1] - q)) > near:
                    continue
                cand = self.solve([*pts[:i], q, *pts[i + 2 :]])
                if _polylen(cand) < best_len - 1e-15 * best_len and self.walk(cand) is not None:
                    best, best_len = cand, _polylen(cand)
        return best

    # -- the exact solve -------------------------------------------------------------------------------
    def solve(self, pts):
        """Put every edge contact at the exact optimum on its run; returns new points."""
        pts = [p.copy() for p in pts]
        vars_ = []  # (index, axis, lo, hi)
        for i in range(1, len(pts) - 1):
            pts[i] = _snap(pts[i])  # the fixed coordinates exactly on the lattice
            runs = self.runs_at(pts[i])
            if len(runs) == 1 and _half(pts[i][runs[0][0]]) is None:
                axis, fixed, lo, hi = runs[0]
                vars_.append((i, axis, lo, hi))
            elif len(runs) >= 1:
                # on a corner or a run end: free only along a run it lies inside
                inside = [r for r in runs if r[2] < pts[i][r[0]] < r[3]]
                if len(inside) == 1:
                    axis, fixed, lo, hi = inside[0]
                    vars_.append((i, axis, lo, hi))
        if not vars_:
            return pts
        for _ in range(20000):
            delta = 0.0
            for i, axis, lo, hi in vars_:
                t = min(hi, max(lo, _unfold(pts[i - 1], pts[i + 1], axis, pts[i])))
                delta = max(delta, abs(t - pts[i][axis]))
                pts[i][axis] = t
            if delta < 1e-15:
                break
            if delta < 1e-9 and self._newton(pts, vars_):
                break
        return pts

    @staticmethod
    def _newton(pts, vars_) -> bool:
        """Newton steps on the unclamped contacts; True when converged to ~1e-15."""
        free = [(i, ax) for i, ax, lo, hi in vars_ if lo + 1e-12 < pts[i][ax] < hi - 1e-12]
        if not free:
            return True
        index = {i: k for k, (i, _) in enumerate(free)}
        for _ in range(8):
            n = len(free)
            g = np.zeros(n)
            H = np.zeros((n, n))
            for s in range(len(pts) - 1):
                d = pts[s + 1] - pts[s]
                L = _norm(d)
                u = d / L
                M = (np.eye(3) - np.outer(u, u)) / L
                ends = [(s, -1.0), (s + 1, 1.0)]
                for p, sp in ends:
                    if p not in index:
                        continue
                    kp, ap = index[p], free[index[p]][1]
                    g[kp] += sp * u[ap]
                    for q, sq in ends:
                        if q not in index:
                            continue
                        kq, aq = index[q], free[index[q]][1]
                        H[kp, kq] += sp * sq * M[ap, aq]
            try:
                step = np.linalg.solve(H + 1e-300 * np.eye(n), -g)
            except np.linalg.LinAlgError:
                return False
            if not np.all(np.isfinite(step)) or np.max(np.abs(step)) > 1e-3:
                return False
            for k, (i, ax) in enumerate(free):
                pts[i][ax] += step[k]
            if np.max(np.abs(step)) < 1e-15:
                return True
        return True

    def drop_straight(self, pts):
        out = [pts[0]]
        for i in range(1, len(pts) - 1):
            u = pts[i] - out[-1]
            v = pts[i + 1] - pts[i]
            nu, nv = _norm(u), _norm(v)
            if nu < 1e-13:
                continue
            cosang = float(u @ v) / (nu * nv) if nv > 1e-13 else 1.0
            if cosang > math.cos(STRAIGHT) and self.walk([*out[-1:], pts[i + 1]]) is not None:
                continue
            out.append(pts[i])
        out.append(pts[-1])
        return out

    def taut(self, laid):
        """The laid polyline pulled tight (see the module docstring); a list of points."""
        pts = _dedupe([np.asarray(p, dtype=np.float64).copy() for p in laid])
        if len(pts) == 2 and _norm(pts[1] - pts[0]) < 1e-13:
            return pts
        for _ in range(8):
            pts = self.shorten(pts)
            pts = self.solve(pts)
            pts = self.drop_straight(pts)
            ok, why = self.verify(pts)
            if ok:
                return pts
        raise Undetermined(f"the taut string does not verify: {why}")


def _clip(poly, axis, bound, sign):
    """Keep the part of the polygon with sign * (x[axis] - bound) >= 0."""
    out = []
    n = len(poly)
    for k in range(n):
        p, q = poly[k], poly[(k + 1) % n]
        fp, fq = sign * (p[axis] - bound), sign * (q[axis] - bound)
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0) and fp != fq:
            t = fp / (fp - fq)
            r = p + t * (q - p)
            r = r.copy()
            r[axis] = bound
            out.append(r)
    return out


def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _snap(p):
    """The point with every coordinate within SNAP of a half-integer put on it: a chain
    vertex on a box edge has two clipped (exact) coordinates, the third interpolated; near
    a box corner it is the corner, up to rounding in a thin triangle."""
    q = p.copy()
    for k in range(3):
        h = math.floor(q[k]) + 0.5
        if abs(q[k] - h) < SNAP:
            q[k] = h
    return q


def _on_segment(r, p, q, tol=1e-10) -> bool:
    d = q - p
    L2 = float(d @ d)
    t = 0.0 if L2 == 0 else min(1.0, max(0.0, float((r - p) @ d) / L2))
    return _norm(p + t * d - r) < tol


def _in_triangle(r, a, b, c, n, tol=1e-12) -> bool:
    """r (in the plane of abc, unit normal n) inside the closed triangle."""
    for v0, v1 in ((a, b), (b, c), (c, a)):
        if float(_cross(v1 - v0, r - v0) @ n) < -tol * max(1.0, _norm(v1 - v0)):
            return False
    return True


def _segment_in_triangle(p, q, a, b, c, n):
    """The part of segment pq in the closed triangle abc (unit normal n): (r1, r2), equal
    for a single point, or None."""
    dp, dq = float((p - a) @ n), float((q - a) @ n)
    d = q - p
    if abs(dp) < 1e-12 and abs(dq) < 1e-12:
        s0, s1 = 0.0, 1.0
        for v0, v1 in ((a, b), (b, c), (c, a)):
            m = _cross(n, v1 - v0)  # inward normal of the edge (counter-clockwise about n)
            f0 = float((p - v0) @ m)
            f1 = float((q - v0) @ m)
            tol = 1e-12 * max(1.0, _norm(m))
            if f0 < -tol and f1 < -tol:
                return None
            if f0 < -tol:
                s0 = max(s0, f0 / (f0 - f1))
            elif f1 < -tol:
                s1 = min(s1, f0 / (f0 - f1))
        if s0 > s1 + 1e-12:
            return None
        return p + s0 * d, p + s1 * d
    if (dp > 1e-12 and dq > 1e-12) or (dp < -1e-12 and dq < -1e-12):
        return None
    t = dp / (dp - dq) if dp != dq else 0.0
    r = p + t * d
    if not _in_triangle(r, a, b, c, n):
        return None
    return r, r


def _hull(xy):
    """Indices of the strictly convex hull of 2-D points, counter-clockwise. A turn counts
    when its sine exceeds 1e-12 (relative to the two sides, so that tiny slivers of a
    triangle near a corner keep their shape); points within 1e-13 of an earlier one are
    skipped."""
    keep: list = []
    for i, p in enumerate(xy):
        if all(math.hypot(p[0] - xy[k][0], p[1] - xy[k][1]) > 1e-13 for k in keep):
            keep.append(i)
    order = sorted(keep, key=lambda i: xy[i])

    def turns_left(o, a, b):
        ax, ay = xy[a][0] - xy[o][0], xy[a][1] - xy[o][1]
        bx, by = xy[b][0] - xy[o][0], xy[b][1] - xy[o][1]
        return ax * by - ay * bx > 1e-12 * math.hypot(ax, ay) * math.hypot(bx, by)

    lower: list = []
    for i in order:
        while len(lower) >= 2 and not turns_left(lower[-2], lower[-1], i):
            lower.pop()
        lower.append(i)
    upper: list = []
    for i in reversed(order):
        while len(upper) >= 2 and not turns_left(upper[-2], upper[-1], i):
            upper.pop()
        upper.append(i)
    return lower[:-1] + upper[:-1]


def _unfold(a, c, axis, x) -> float:
    """The coordinate along ``axis`` of the point of the line through ``x`` parallel to
    ``axis`` that minimises ``|a - y| + |y - c|``: rotate ``c`` about the line into the plane
    of ``a``, on the other side; the straight line a -> c' crosses the line there."""
    ra = math.hypot(*[a[i] - x[i] for i in range(3) if i != axis])
    rc = math.hypot(*[c[i] - x[i] for i in range(3) if i != axis])
    if ra + rc < 1e-300:
        return 0.5 * (a[axis] + c[axis])
    return (a[axis] * rc + c[axis] * ra) / (ra + rc)


def _polylen(pts) -> float:
    return sum(_norm(b - a) for a, b in zip(pts[:-1], pts[1:]))


def _dedupe(pts):
    out = [pts[0]]
    for p in pts[1:]:
        if _norm(p - out[-1]) > 1e-13:
            out.append(p)
    if len(out) == 1 and len(pts) > 1:
        out.append(pts[-1])
    return out


def _check_laid(oracle: TautString3D, laid) -> None:
    for k, c in enumerate(laid):
        if oracle.is_blocked(c):
            raise ValueError(f"laid curve: cell {k} {tuple(c)} is blocked or outside the grid {oracle.shape}")
    for k, (a, b) in enumerate(zip(laid[:-1], laid[1:])):
        for cell in segment_cells(a, b):
            if oracle.is_blocked(tuple(int(v) for v in cell)):
                raise ValueError(f"laid curve: piece {k} {tuple(a)} -> {tuple(b)} touches blocked cell {tuple(cell)}")


def taut_length_3d(blocked, anchor, route, contacts=(), *, stepwise=0):
    """The taut tether laid ``anchor -> contacts -> route[0] -> ... -> route[-1]``.

    Parameters
    ----------
    blocked : bool ndarray, shape (nx, ny, nz), or a :class:`TautString3D`
    anchor : int triple
    route : sequence of int triples (at least one)
    contacts : sequence of int triples, optional
    stepwise : int, optional
        0 (default): pull the whole laid curve tight at once. n > 0: the tether is taut
        at all times, as a real one reeled in is: pull ``anchor -> contacts -> route[0]``
        tight, then for every move add its straight piece in ``n`` equal parts and pull
        the string tight after each. In 2-D both give the same string (one per homotopy
        class); in 3-D a slack curve can be pulled onto a wrap that a string kept taut
        never makes (see the module docstring, "Whole or stepwise").

    Returns
    -------
    (length, contact_points)
        The length in cell units and the bend points, an (m, 3) float array in order from
        the anchor (edge points have two half-integer coordinates, corners three).
    """
    oracle = blocked if isinstance(blocked, TautString3D) else TautString3D(blocked)
    if len(route) == 0:
        raise ValueError("route: empty")
    if int(stepwise) < 0:
        raise ValueError(f"stepwise: expected a count >= 0, got {stepwise}")
    laid = [tuple(int(v) for v in c) for c in (anchor, *contacts, *route)]
    for c in laid:
        if len(c) != 3:
            raise ValueError(f"laid curve: expected 3-D cells, got {c}")
    _check_laid(oracle, laid)
    if not stepwise:
        pts = oracle.taut(laid)
    else:
        pts = oracle.taut(laid[: len(contacts) + 2])
        for a, b in zip(route[:-1], route[1:]):
            a = np.array(a, dtype=np.float64)
            b = np.array(b, dtype=np.float64)
            for k in range(1, int(stepwise) + 1):
                pts = oracle.taut([*pts, a + (b - a) * (k / int(stepwise))])
    contacts_out = np.array(pts[1:-1], dtype=np.float64).reshape(-1, 3)
    return _polylen(pts), contacts_out


def taut_lengths_3d(blocked, route, *, stepwise, anchor=None):
    """The tether kept taut along ``route`` (``route[0]`` is the anchor's cell): its length at
    every cell of the route, in one pass (``taut_length_3d(..., stepwise=n)`` of every prefix).
    ``anchor``: the anchor's point when it is not the centre of ``route[0]`` (close to it).

    Returns a list of ``len(route)`` lengths in cell units (0 at the anchor)."""
    oracle = blocked if isinstance(blocked, TautString3D) else TautString3D(blocked)
    n = int(stepwise)
    if n < 1:
        raise ValueError(f"stepwise: expected a count >= 1, got {stepwise}")
    laid = [tuple(int(v) for v in c) for c in route]
    if len(laid) < 2:
        raise ValueError("route: expected the anchor and at least one cell")
    _check_laid(oracle, laid)
    pts = oracle.taut(laid[:2] if anchor is None else [np.asarray(anchor, dtype=np.float64), laid[1]])
    lengths = [0.0, _polylen(pts)]
    for a, b in zip(laid[1:-1], laid[2:]):
        a = np.array(a, dtype=np.float64)
        b = np.array(b, dtype=np.float64)
        for k in range(1, n + 1):
            pts = oracle.taut([*pts, a + (b - a) * (k / n)])
        lengths.append(_polylen(pts))
    return lengths
