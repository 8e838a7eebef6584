"""An independent oracle for the taut tether in 2-D: the shortest path in the homotopy
class of the way the tether was laid, by Dijkstra in the universal cover of the free space.

Nothing here calls :mod:`planner.tether`. The free space F is the plane without the closed
boxes of the blocked cells (cells outside the grid are blocked). Its homotopy classes are
told apart by *ray words*: every obstacle component that does not touch the grid's border
(a hole) gets a vertical ray upwards from a point inside one of its cells, at an x that no
vertex has; a path's word is the sequence of (hole, direction) of the rays it crosses, with
adjacent inverse pairs cancelled. Cutting F along the rays leaves simply connected pieces,
so two paths with the same ends are homotopic in F exactly when their reduced words agree.

The shortest path of a class bends only at convex obstacle corners, so the search runs over
states (point, reduced word): the anchor, the goal, every convex corner (a corner where two
diagonal cells are blocked, a pinch, is two vertices, one per free sector), and straight
edges between points that see each other (the open segment meets no interior point of the
blocked union and passes through no pinch). It stops at the goal with the target word.
Exact rational arithmetic throughout, doubled coordinates (cell centres even, corners odd).
"""

from __future__ import annotations

import heapq
import math
from fractions import Fraction

import numpy as np


class HomotopyOracle:
    def __init__(self, blocked: np.ndarray):
        assert blocked.ndim == 2
        self.blocked = blocked
        self.nx, self.ny = blocked.shape
        self._holes()
        self._vis: dict = {}
        self._word: dict = {}

    # -- cells -----------------------------------------------------------------
    def is_blocked(self, i, j) -> bool:
        return not (0 <= i < self.nx and 0 <= j < self.ny) or bool(self.blocked[i, j])

    def _holes(self):
        comp = -np.ones(self.blocked.shape, dtype=int)
        rays = []
        n = 0
        for i in range(self.nx):
            for j in range(self.ny):
                if not self.blocked[i, j] or comp[i, j] >= 0:
                    continue
                stack, cells, border = [(i, j)], [], False
                comp[i, j] = n
                while stack:
                    a, b = stack.pop()
                    cells.append((a, b))
                    for da in (-1, 0, 1):
                        for db in (-1, 0, 1):
                            p, q = a + da, b + db
                            if not (0 <= p < self.nx and 0 <= q < self.ny):
                                border = True
                                continue
                            if self.blocked[p, q] and comp[p, q] < 0:
                                comp[p, q] = n
                                stack.append((p, q))
                if not border:
                    a, b = min(cells)
                    # doubled x of the ray: inside cell a, at no multiple of 1/2
                    rays.append((Fraction(4 * a + 1, 2) + Fraction(len(rays) + 1, 997), 2 * b))
                n += 1
        self.rays = rays

    # -- words -------------------------------------------------------------------
    @staticmethod
    def reduce_into(word: tuple, crossings) -> tuple:
        w = list(word)
        for c in crossings:
            if w and w[-1] == (c[0], -c[1]):
                w.pop()
            else:
                w.append(c)
        return tuple(w)

    def crossings(self, P, Q) -> list:
        """Ray crossings of the segment P -> Q (doubled coordinates), in order."""
        key = (P, Q)
        if key in self._word:
            return self._word[key]
        out = []
        dx = Q[0] - P[0]
        if dx != 0:
            for h, (x, y0) in enumerate(self.rays):
                t = (x - P[0]) / dx
                if 0 < t < 1 and P[1] + t * (Q[1] - P[1]) > y0:
                    out.append((t, (h, 1 if dx > 0 else -1)))
        out = [c for _, c in sorted(out)]
        self._word[key] = out
        return out

    def word(self, points) -> tuple:
        w = ()
        for a, b in zip(points[:-1], points[1:]):
            w = self.reduce_into(w, self.crossings(a, b))
        return w

    # -- visibility ----------------------------------------------------------------
    def _cell_of_open(self, x, y):
        """Cell (i, j) of a point (doubled, rationals) strictly inside a cell."""
        return (math.floor((x + 1) / 2), math.floor((y + 1) / 2))

    def _quadrants(self, cx, cy):
        """Blocked flags of the four cells at corner (cx, cy) (odd ints), keyed (±1, ±1)."""
        return {(qx, qy): self.is_blocked((cx + qx) // 2, (cy + qy) // 2) for qx in (-1, 1) for qy in (-1, 1)}

    def _pinch(self, cx, cy) -> bool:
        q = self._quadrants(cx, cy)
        nb = sum(q.values())
        return nb == 2 and q[(1, 1)] == q[(-1, -1)]

    def visible(self, P, Q) -> bool:
        key = (P, Q) if P <= Q else (Q, P)
        if key in self._vis:
            return self._vis[key]
        ok = self._visible(P, Q)
        self._vis[key] = ok
        return ok

    def _visible(self, P, Q) -> bool:
        dx, dy = Q[0] - P[0], Q[1] - P[1]
        ts = {Fraction(0), Fraction(1)}
        for axis, d in ((0, dx), (1, dy)):
            if d == 0:
                continue
            a, b = sorted((P[axis], Q[axis]))
            for v in range(a + 1 if a % 2 == 0 else a, b + 1):
                if v % 2 == 1:
                    t = Fraction(v - P[axis], d)
                    if 0 <= t <= 1:
                        ts.add(t)
        ts = sorted(ts)
        for t0, t1 in zip(ts[:-1], ts[1:]):
            tm = (t0 + t1) / 2
            x, y = P[0] + tm * dx, P[1] + tm * dy
            on_x = x.denominator == 1 and x.numerator % 2 == 1
            on_y = y.denominator == 1 and y.numerator % 2 == 1
            if on_x and on_y:
                return False  # a segment of positive length cannot stay on a corner
            if on_x:  # along a vertical grid line: interior if both sides are blocked
                j = math.floor((y + 1) / 2)
                if self.is_blocked((x.numerator - 1) // 2, j) and self.is_blocked((x.numerator + 1) // 2, j):
                    return False
            elif on_y:
                i = math.floor((x + 1) / 2)
                if self.is_blocked(i, (y.numerator - 1) // 2) and self.is_blocked(i, (y.numerator + 1) // 2):
                    return False
            elif self.is_blocked(*self._cell_of_open(x, y)):
                return False
        for t in ts[1:-1]:  # corners passed in the segment's relative interior
            x, y = P[0] + t * dx, P[1] + t * dy
            if x.denominator == 1 and y.denominator == 1 and x.numerator % 2 and y.numerator % 2:
                q = self._quadrants(int(x), int(y))
                if all(q.values()) or self._pinch(int(x), int(y)):
                    return False
        return True

    def _sector(self, C, toward) -> tuple:
        """At pinch corner C, the free quadrant a segment to ``toward`` leaves through."""
        vx, vy = toward[0] - C[0], toward[1] - C[1]
        sx, sy = (vx > 0) - (vx < 0), (vy > 0) - (vy < 0)
        q = self._quadrants(*C)
        if sx and sy:
            return (sx, sy)
        cands = [(sx, s) for s in (-1, 1)] if sx else [(s, sy) for s in (-1, 1)]
        return next(c for c in cands if not q[c])

    # -- the search ------------------------------------------------------------------
    def vertices(self):
        out = []
        for cx in range(-1, 2 * self.nx, 2):
            for cy in range(-1, 2 * self.ny, 2):
                q = self._quadrants(cx, cy)
                nb = sum(q.values())
                if nb == 1 or (nb == 2 and q[(1, 1)] == q[(-1, -1)]):
                    out.append((cx, cy))
        return out

    def shortest(self, polyline_cells, bound_slack=1e-9):
        """Length (cell units) of the shortest path homotopic to the polyline through
        these cell centres (anchor first, vehicle last)."""
        pts = [(2 * int(c[0]), 2 * int(c[1])) for c in polyline_cells]
        A, G = pts[0], pts[-1]
        target = self.word(pts)
        bound = sum(math.dist(a, b) for a, b in zip(pts[:-1], pts[1:])) + 1e-6
        corners = self.vertices()
        pinch = {c for c in corners if self._pinch(*c)}
        others = [*corners, G]
        start = (A, None, ())
        dist = {start: 0.0}
        heap = [(0.0, 0, start)]
        seq = 1
        while heap:
            d, _, state = heapq.heappop(heap)
            if d > dist.get(state, math.inf):
                continue
            P, sector, w = state
            if P == G and w == target:
                return d / 2
            for Q in others:
                if Q == P or not self.visible(P, Q):
                    continue
                if P in pinch and self._sector(P, Q) != sector:
                    continue
                nd = d + math.dist(P, Q)
                if nd > 2 * bound:
                    continue
                nw = self.reduce_into(w, self.crossings(P, Q))
                ns = self._sector(Q, P) if Q in pinch else None
                key = (Q, ns, nw)
                if nd < dist.get(key, math.inf):
                    dist[key] = nd
                    heapq.heappush(heap, (nd, seq, key))
                    seq += 1
        raise AssertionError("no path in the class within the polyline's own length")
