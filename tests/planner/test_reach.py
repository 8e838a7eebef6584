"""planner.reach: the geodesic from the tether's anchor and the cells it cannot see are
lower bounds on every taut tether the model lays (its length, its contacts), exact on
hand-made cases, and the 2-D geodesic agrees with a brute-force visibility search."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner.reach import segments_blocked, tether_reach
from planner.tether import TetherModel


def _random_walk(rng, blocked, start, steps, conn):
    """Cells of a walk of legal moves (no corner cutting) from ``start``."""
    ndim = blocked.ndim
    moves = [m for m in np.ndindex(*(3,) * ndim) if any(c != 1 for c in m)]
    moves = [tuple(c - 1 for c in m) for m in moves]
    moves = [m for m in moves if sum(abs(c) for c in m) <= {4: 1, 6: 1, 8: 2, 18: 2, 26: 3}[conn]]
    walk = [tuple(start)]
    for _ in range(steps):
        cur = walk[-1]
        ok = []
        for m in moves:
            nxt = tuple(c + d for c, d in zip(cur, m))
            if any(x < 0 or x >= s for x, s in zip(nxt, blocked.shape)) or blocked[nxt]:
                continue
            # every sub-move's cell free (the planner's rule: no cut corner)
            subs = [tuple(c + (d if (k >> i) & 1 else 0) for i, (c, d) in enumerate(zip(cur, m)))
                    for k in range(1, 1 << ndim)]
            if all(not blocked[s] for s in subs):
                ok.append(nxt)
        if not ok:
            break
        walk.append(ok[rng.integers(len(ok))])
    return walk


def test_a_wall_hand_computed():
    # 6x6, a wall across y = 2 from x = 0 to 3 (the issue's ####..), the anchor at (0, 0)
    blocked = np.zeros((6, 6), dtype=bool)
    blocked[0:4, 2] = True
    dist, hidden = tether_reach(blocked, (0, 0))
    i = np.ravel_multi_index((0, 4), blocked.shape)  # straight behind the wall
    # around the wall's free end: the corner (3.5, 1.5), then to (0, 4) past the corner (3.5, 2.5)
    want = math.hypot(3.5, 1.5) + 1.0 + math.hypot(3.5, 1.5)
    assert hidden[i] and dist[i] == pytest.approx(want, rel=1e-12)
    j = np.ravel_multi_index((5, 5), blocked.shape)
    assert not hidden[j] or dist[j] >= math.hypot(5, 5)
    k = np.ravel_multi_index((5, 0), blocked.shape)  # in plain sight
    assert not hidden[k] and dist[k] == pytest.approx(5.0)


def test_grazing_and_pinches_are_free():
    blocked = np.zeros((3, 3), dtype=bool)
    blocked[0, 1] = blocked[1, 0] = True  # a pinch at (0.5, 0.5)
    # a segment along a face touches only its boundary, a diagonal through the pinch point too
    assert not segments_blocked(blocked, [[0, 4]], [[4, 4]])[0]  # (0,2) -> (2,2) along the face y = 1.5
    assert segments_blocked(blocked, [[0, 0]], [[0, 4]])[0]  # (0,0) -> (0,2) through (0,1)
    # from (0, 0) through the pinch point (0.5, 0.5) to (1, 1): free (it touches two corners)
    assert not segments_blocked(blocked, [[0, 0]], [[2, 2]])[0]


def _visibility_oracle(blocked, anchor):
    """The geodesic by brute force: Dijkstra over every cell corner and centre, edges
    between every pair whose segment is free (no corner pruning, O(V^2) segments, the
    grid's outside tested as blocked cells)."""
    import heapq

    nx, ny = blocked.shape
    pts = [tuple(2 * np.asarray(anchor))]
    pts += [(2 * i - 1, 2 * j - 1) for i in range(nx + 1) for j in range(ny + 1)]
    pts += [(2 * i, 2 * j) for i in range(nx) for j in range(ny) if not blocked[i, j]]
    pts = list(dict.fromkeys(pts))
    P = np.array(pts)
    m = len(P)
    ia, ib = np.triu_indices(m, 1)
    # outside the grid is blocked: test on the grid in a ring of blocked cells (coordinates + 1 cell)
    pad = np.ones((nx + 2, ny + 2), bool)
    pad[1:-1, 1:-1] = blocked
    free = ~segments_blocked(pad, P[ia] + 2, P[ib] + 2)
    # a corner inside the blocked union (all four cells blocked) is not in the free space
    inside = np.array([p[0] % 2 == 1 and all(pad[(p[0] + 1) // 2 + a, (p[1] + 1) // 2 + b]
                                             for a in (0, 1) for b in (0, 1)) for p in pts])
    free &= ~inside[ia] & ~inside[ib]
    adj = [[] for _ in range(m)]
    for a, b in zip(ia[free], ib[free]):
        w = math.dist(P[a], P[b]) / 2
        adj[a].append((b, w))
        adj[b].append((a, w))
    dist = [math.inf] * m
    dist[0] = 0.0
    heap = [(0.0, 0)]
    while heap:
        d, u = heapq.heappop(heap)
        if d > dist[u]:
            continue
        for v, w in adj[u]:
            if d + w < dist[v]:
                dist[v] = d + w
                heapq.heappush(heap, (d + w, v))
    out = np.full(blocked.size, np.inf)
    for k, p in enumerate(pts):
        if p[0] % 2 == 0:
            out[np.ravel_multi_index((p[0] // 2, p[1] // 2), blocked.shape)] = dist[k]
    return out


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), shape=st.sampled_from([(5, 5), (6, 4), (7, 6)]),
       density=st.sampled_from([0.15, 0.3]))
def test_the_2d_geodesic_equals_a_brute_force_visibility_search(seed, shape, density):
    rng = np.random.default_rng(seed)
    blocked = rng.random(shape) < density
    free = np.argwhere(~blocked)
    if len(free) == 0:
        return
    anchor = tuple(int(c) for c in free[rng.integers(len(free))])
    dist, _ = tether_reach(blocked, anchor)
    want = _visibility_oracle(blocked, anchor)
    assert np.allclose(np.where(np.isfinite(want), want, -1), np.where(np.isfinite(dist), dist, -1),
                       rtol=1e-12, atol=1e-12)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), case=st.sampled_from([((7, 7), 8), ((8, 6), 4), ((4, 4, 3), 26), ((4, 3, 3), 6)]),
       density=st.sampled_from([0.1, 0.25]))
def test_every_tether_the_model_lays_is_at_least_the_reach(seed, case, density):
    """Along random walks: the model's taut length >= the geodesic, and a cell the anchor
    does not see has a contact (the exact planner's bound relies on both)."""
    shape, conn = case
    rng = np.random.default_rng(seed)
    blocked = rng.random(shape) < density
    free = np.argwhere(~blocked)
    if len(free) < 2:
        return
    start = tuple(int(c) for c in free[rng.integers(len(free))])
    model = TetherModel(blocked, 1.0, start, 1e9)
    dist, hidden = tether_reach(blocked, start)
    walk = _random_walk(rng, blocked, start, 25, conn)
    replay = model.replay(walk)
    for cell, length, count in zip(walk, replay.lengths, replay.counts):
        i = np.ravel_multi_index(cell, shape)
        assert length >= dist[i] * (1 - 1e-12) - 1e-12
        if hidden[i]:
            assert count >= 1
