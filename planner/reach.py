"""Lower bounds on the tether at every cell: how long it must be there, and whether it
must touch an obstacle (for the exact planner's bounds, :mod:`planner.bnb`); and
:func:`route_reach`, the shortest route to every cell, which the 3-D bound on the tether
(the laid polyline plus the route) is at least.

Whatever way the vehicle went, its taut tether is a curve from the anchor to the
vehicle in the closed free space (the complement of the blocked cells' open boxes inside
the grid): so it is at least as long as the shortest such curve, the **geodesic**
distance, and when the straight segment from the anchor leaves the free space it is not
that segment, so it has at least one contact point (a model stack with no contact is the
straight segment, and the model keeps every piece of string in the free space).

In 2-D the geodesic is exact: the shortest curve bends only at convex obstacle corners
(a corner with one of its four cells blocked, or two diagonal ones: a pinch point), so it
is a shortest path over the anchor, those corners and the cell centres, through segments
that meet no interior point of the obstacles (Dijkstra). In 3-D it is the straight distance (a lower
bound too). Integer arithmetic on doubled coordinates (cell centres even, corners odd)
decides every segment test exactly: the obstacles' interior is a union of open boxes
(:func:`obstacle_boxes`), and a closed segment meets an open box when their projections
overlap openly on the box's axes and on the segment's normal (2-D) or the segment's cross
products with the axes (3-D), the separating-axis test.
"""

from __future__ import annotations

import heapq

import numpy as np

__all__ = ["tether_reach", "route_reach", "segments_blocked", "obstacle_boxes"]

#: Segment-box tests the 2-D geodesic may take (segments x blocked cells); past that the
#: straight distance is used (still a lower bound, looser).
MAX_TESTS = 60_000_000


def obstacle_boxes(blocked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Open boxes whose union is the interior of the blocked cells' union (doubled integer
    coordinates, ``lo`` and ``hi`` of shape (B, ndim)): every block of 1 or 2 cells along
    each axis that is all blocked. One cell's open box misses the faces and edges it shares
    with a blocked neighbour, which are inside the obstacle too; the two-cell blocks cover
    the shared faces, the 2x2 (2x2x2) ones the shared edges and vertices."""
    shape = np.array(blocked.shape)
    los, his = [], []
    for size in np.ndindex(*(2,) * blocked.ndim):
        size = np.array(size) + 1
        if np.any(size > shape):
            continue
        whole = np.ones(tuple(shape - size + 1), dtype=bool)
        for off in np.ndindex(*size):
            sl = tuple(slice(o, o + n) for o, n in zip(off, shape - size + 1))
            whole &= blocked[sl]
        cells = np.argwhere(whole).astype(np.int64)
        los.append(2 * cells - 1)
        his.append(2 * (cells + size - 1) + 1)
    return np.concatenate(los), np.concatenate(his)


def segments_blocked(blocked: np.ndarray, p2: np.ndarray, q2: np.ndarray, boxes=None) -> np.ndarray:
    """Whether each closed segment ``p2[i] -> q2[i]`` (doubled integer coordinates, shape
    (m, ndim)) meets the interior of the blocked cells' union (:func:`obstacle_boxes`;
    cells outside the grid are not tested: segments between points of the grid's closed
    box stay in it)."""
    p2 = np.asarray(p2, dtype=np.int64).reshape(-1, blocked.ndim)
    q2 = np.asarray(q2, dtype=np.int64).reshape(-1, blocked.ndim)
    lo, hi = obstacle_boxes(blocked) if boxes is None else boxes
    out = np.zeros(len(p2), dtype=bool)
    if len(lo) == 0 or len(p2) == 0:
        return out
    centre2, width = lo + hi, hi - lo  # twice the centre, the whole width
    chunk = max(1, 4_000_000 // len(lo))
    for s in range(0, len(p2), chunk):
        P, Q = p2[s: s + chunk, None, :], q2[s: s + chunk, None, :]
        hit = np.all((np.maximum(P, Q) > lo[None]) & (np.minimum(P, Q) < hi[None]), axis=2)
        u = Q - P
        if blocked.ndim == 2:
            axes = [np.stack((-u[..., 1], u[..., 0]), axis=-1)]
        else:
            axes = [np.cross(u, np.eye(3, dtype=np.int64)[k]) for k in range(3)]
        for a in axes:
            point = np.sum(a * P, axis=2)  # the segment projects to one value on a normal
            c = np.sum(a * centre2[None], axis=2)  # twice the box centre's projection
            r = np.sum(np.abs(a) * width[None], axis=2)  # twice the box's projected half-width
            zero = np.all(a == 0, axis=2)
            hit &= zero | ((2 * point > c - r) & (2 * point < c + r))
        out[s: s + chunk] = hit.any(axis=1)
    return out


def _convex_corners(blocked: np.ndarray) -> np.ndarray:
    """Doubled coordinates of the 2-D corners a shortest curve may bend at."""
    nx, ny = blocked.shape
    pad = np.ones((nx + 2, ny + 2), dtype=bool)
    pad[1:-1, 1:-1] = blocked
    # corner (i, j) at (i - 1/2, j - 1/2), i = 0..nx: its cells are pad[i + a, j + b], a, b in 0, 1
    c00, c01, c10, c11 = pad[:-1, :-1], pad[:-1, 1:], pad[1:, :-1], pad[1:, 1:]
    count = c00.astype(int) + c01 + c10 + c11
    pinch = (count == 2) & (c00 == c11)
    ii, jj = np.nonzero((count == 1) | pinch)
    return np.stack((2 * ii - 1, 2 * jj - 1), axis=1).astype(np.int64)


def tether_reach(blocked: np.ndarray, anchor) -> tuple[np.ndarray, np.ndarray]:
    """Per cell (flat, C order): the least length of any tether from the cell ``anchor``'s
    centre to the cell's centre in the free space, in cells (``inf`` where none; blocked
    cells ``inf``), and whether every such tether touches an obstacle (the straight
    segment is not free)."""
    blocked = np.asarray(blocked, dtype=bool)
    n = blocked.size
    ndim = blocked.ndim
    cells2 = 2 * np.array(np.unravel_index(np.arange(n), blocked.shape), dtype=np.int64).T
    a2 = 2 * np.asarray(anchor, dtype=np.int64)
    free = ~blocked.ravel()
    boxes = obstacle_boxes(blocked)
    hidden = np.zeros(n, dtype=bool)
    hidden[free] = segments_blocked(blocked, np.broadcast_to(a2, (int(free.sum()), ndim)), cells2[free], boxes)
    straight = np.sqrt(((cells2 - a2) ** 2).sum(axis=1)) / 2.0
    dist = np.where(free, straight, np.inf)
    if ndim != 2 or not hidden.any():
        return dist, hidden
    corners = _convex_corners(blocked)
    nodes = np.concatenate((a2[None, :], corners))
    m = len(nodes)
    if (m * m + m * int(free.sum())) * len(boxes[0]) > MAX_TESTS:
        return dist, hidden
    # visibility between the nodes, then Dijkstra from the anchor (node 0)
    ia, ib = np.triu_indices(m, k=1)
    seen = ~segments_blocked(blocked, nodes[ia], nodes[ib], boxes)
    length = np.sqrt(((nodes[ia] - nodes[ib]) ** 2).sum(axis=1)) / 2.0
    adjacency = [[] for _ in range(m)]
    for a, b, w in zip(ia[seen].tolist(), ib[seen].tolist(), length[seen].tolist()):
        adjacency[a].append((b, w))
        adjacency[b].append((a, w))
    node_dist = [np.inf] * m
    node_dist[0] = 0.0
    heap = [(0.0, 0)]
    while heap:
        d, u = heapq.heappop(heap)
        if d > node_dist[u]:
            continue
        for v, w in adjacency[u]:
            if d + w < node_dist[v]:
                node_dist[v] = d + w
                heapq.heappush(heap, (d + w, v))
    node_dist = np.array(node_dist)
    # each hidden free cell: through the last node it sees
    targets = np.flatnonzero(free & hidden)
    reach = np.flatnonzero(np.isfinite(node_dist[1:])) + 1
    best = np.full(len(targets), np.inf)
    for k in reach.tolist():
        ok = ~segments_blocked(blocked, np.broadcast_to(nodes[k], (len(targets), 2)), cells2[targets], boxes)
        via = node_dist[k] + np.sqrt(((cells2[targets] - nodes[k]) ** 2).sum(axis=1)) / 2.0
        best = np.where(ok, np.minimum(best, via), best)
    dist[targets] = best
    return dist, hidden


def route_reach(neighbours: np.ndarray, move_lengths: np.ndarray, start: int) -> np.ndarray:
    """Per vertex: the length in cells of the shortest route from ``start`` along the legal
    moves (``neighbours[v, d]``, -1 where none; ``move_lengths[d]`` cells), ``inf`` where no
    route reaches it. Dijkstra, each distance summed along its route from the start, as a
    search sums a path's length."""
    n, D = neighbours.shape
    dist = np.full(n, np.inf)
    dist[start] = 0.0
    out = dist.tolist()
    nb = neighbours.tolist()
    steps = [float(x) for x in move_lengths]
    heap = [(0.0, int(start))]
    while heap:
        du, u = heapq.heappop(heap)
        if du > out[u]:
            continue
        for d, w in enumerate(nb[u]):
            if w < 0:
                continue
            dw = du + steps[d]
            if dw < out[w]:
                out[w] = dw
                heapq.heappush(heap, (dw, w))
    return np.array(out)
