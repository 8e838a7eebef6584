"""Compiled kernels of the fast approximate planner (numba, ``cache=True``).

Everything here works on flat arrays: the neighbour table of :class:`planner.grid.Grid`,
per-vertex state cost and reward, per-label arrays indexed by the label id
``v * (D + 1) + d``. The arithmetic repeats :class:`planner.risk.RiskModel`'s
incremental evaluator operation by operation, in the same order, so risks are bitwise
equal to the Python evaluator's; see :mod:`planner.fast` for the driver and the rules
of when these kernels may be used.

Element codes (the ``elem_code`` array, in the model's element order):
``0`` turns, ``1`` length, ``2`` tether length, ``3`` tether contacts.
"""

from __future__ import annotations

import math

import numpy as np

from .jit import njit

__all__ = ["directional_search", "expanded_lower_stage", "tether_init", "tether_step", "tether_push"]

TURNS, LENGTH, TETHER_LENGTH, TETHER_CONTACTS = 0, 1, 2, 3


# -- a binary heap keyed by (risk, push sequence) ------------------------------------------
# Python's heapq on (risk, seq, label) pops in exactly this order: seq is unique, so the
# order of pops does not depend on the heap's shape, only on the keys.


@njit(cache=True, inline="always")
def _less(k1, s1, k2, s2):
    return k1 < k2 or (k1 == k2 and s1 < s2)


@njit(cache=True, inline="always")
def _heap_set(hk, hs, hl, i, key, seq, lid):
    hk[i] = key
    hs[i] = seq
    hl[i] = lid


@njit(cache=True)
def _heap_grow(hk, hs, hl):
    # plain loops, not slice assignment: the same machine code, a fraction of the compile time
    cap = 2 * hk.shape[0]
    nk = np.empty(cap, np.float64)
    ns = np.empty(cap, np.int64)
    nl = np.empty(cap, np.int64)
    for i in range(hk.shape[0]):
        nk[i] = hk[i]
        ns[i] = hs[i]
        nl[i] = hl[i]
    return nk, ns, nl


@njit(cache=True)
def _heap_push(hk, hs, hl, size, key, seq, lid):
    """Push into a heap with room for one more (see :func:`_heap_grow`); the new size."""
    i = size
    while i > 0:
        p = (i - 1) >> 1
        if not _less(key, seq, hk[p], hs[p]):
            break
        _heap_set(hk, hs, hl, i, hk[p], hs[p], hl[p])
        i = p
    _heap_set(hk, hs, hl, i, key, seq, lid)
    return size + 1


@njit(cache=True)
def _heap_pop(hk, hs, hl, size):
    """Remove the minimum; return its label and the new size."""
    lid = hl[0]
    size -= 1
    lk, ls, ll = hk[size], hs[size], hl[size]
    i = 0
    while True:
        c = 2 * i + 1
        if c >= size:
            break
        if c + 1 < size and _less(hk[c + 1], hs[c + 1], hk[c], hs[c]):
            c += 1
        if not _less(hk[c], hs[c], lk, ls):
            break
        _heap_set(hk, hs, hl, i, hk[c], hs[c], hl[c])
        i = c
    if size > 0:
        _heap_set(hk, hs, hl, i, lk, ls, ll)
    return lid, size


# -- an open-addressing cache of segment and triangle tests ------------------------------


@njit(cache=True)
def _slot(keys, key):
    mask = keys.shape[0] - 1
    h = np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)
    i = np.int64(h >> np.uint64(40)) & mask
    while keys[i] != -1 and keys[i] != key:
        i = (i + 1) & mask
    return i


@njit(cache=True)
def _cache_insert(keys, vals, count, key, val):
    if 2 * (count + 1) > keys.shape[0]:
        nkeys = np.full(2 * keys.shape[0], -1, np.int64)
        nvals = np.zeros(2 * keys.shape[0], np.int8)
        for j in range(keys.shape[0]):
            if keys[j] != -1:
                s = _slot(nkeys, keys[j])
                nkeys[s] = keys[j]
                nvals[s] = vals[j]
        keys, vals = nkeys, nvals
    s = _slot(keys, key)
    keys[s] = key
    vals[s] = val
    return keys, vals, count + 1


# -- exact geometry (planner/geometry.py, the same arithmetic) ----------------------------


@njit(cache=True)
def _cell_blocked(blocked, shape, strides, cell):
    flat = 0
    for k in range(shape.shape[0]):
        if cell[k] < 0 or cell[k] >= shape[k]:
            return True
        flat += cell[k] * strides[k]
    return blocked[flat] != 0


@njit(cache=True)
def _segment_blocked(blocked, shape, strides, a, b):
    """Whether the segment between cell centres ``a`` and ``b`` touches a blocked cell
    (segment_cells, then any blocked)."""
    ndim = a.shape[0]
    d = np.empty(ndim, np.int64)
    steps = np.empty(ndim, np.int64)
    total = 0
    for k in range(ndim):
        d[k] = b[k] - a[k]
        steps[k] = abs(d[k])
        total += steps[k]
    if total == 0:
        return _cell_blocked(blocked, shape, strides, a)
    L = 1
    for k in range(ndim):
        if steps[k] > 0:
            s2 = 2 * steps[k]
            x, y = L, s2
            while y:
                x, y = y, x % y
            L = L * s2 // x
    # the crossing times of every axis, in time order; equal times in axis order (what a
    # stable sort of the axis-major list gives): a merge of the axes' increasing sequences,
    # which compiles in a fraction of np.argsort's time
    times = np.empty(total, np.int64)
    axes = np.empty(total, np.int64)
    nxt = np.zeros(ndim, np.int64)
    for j in range(total):
        best = -1
        best_t = 0
        for k in range(ndim):
            if nxt[k] < steps[k]:
                t = (2 * nxt[k] + 1) * L // (2 * steps[k])
                if best < 0 or t < best_t:
                    best, best_t = k, t
        times[j] = best_t
        axes[j] = best
        nxt[best] += 1
    cell = np.empty(ndim, np.int64)
    # the cells between consecutive distinct crossing times
    prev = 0
    j = 0
    while j <= total:
        t1 = L if j == total else times[j]
        if j == total or t1 != prev:
            mid = (prev + t1) / (2 * L)
            for k in range(ndim):
                cell[k] = np.int64(math.floor(a[k] + d[k] * mid + 0.5))
            if _cell_blocked(blocked, shape, strides, cell):
                return True
            prev = t1
        j += 1
    # every cell sharing an edge or corner the segment passes exactly through
    crossing = np.zeros(ndim, np.bool_)
    j = 0
    while j < total:
        t = times[j]
        e = j
        for k in range(ndim):
            crossing[k] = False
        while e < total and times[e] == t:
            crossing[axes[e]] = True
            e += 1
        if e - j >= 2:
            lo = np.empty(ndim, np.int64)
            for k in range(ndim):
                p = a[k] + d[k] * (t / L)
                if crossing[k]:
                    lo[k] = np.int64(math.floor(p))
                else:
                    lo[k] = np.int64(math.floor(p + 0.5))
            for mask in range(1 << ndim):
                skip = False
                for k in range(ndim):
                    bit = (mask >> k) & 1
                    if bit and not crossing[k]:
                        skip = True
                    cell[k] = lo[k] + bit
                if not skip and _cell_blocked(blocked, shape, strides, cell):
                    return True
        j = e
    return False


@njit(cache=True)
def _triangle_blocked(blocked, shape, strides, a, b, c):
    """Whether a blocked cell's closed box meets the closed triangle of three cell
    centres (triangle_cells' separating-axis test, then any blocked).

    One function on purpose: it is a compiled inner test of the tether step, and its
    fixed-size arrays stay in registers only while the axes, the projections and the
    cell scan live in one frame."""
    ndim = a.shape[0]
    tri = np.empty((3, ndim), np.float64)
    for k in range(ndim):
        tri[0, k] = a[k]
        tri[1, k] = b[k]
        tri[2, k] = c[k]
    n_axes = 3 if ndim == 2 else 10
    normals = np.zeros((n_axes, ndim), np.float64)
    for e in range(3):  # scalars, not array arithmetic: the same values, less to compile
        f = (e + 1) % 3
        ex0 = tri[f, 0] - tri[e, 0]
        ex1 = tri[f, 1] - tri[e, 1]
        if ndim == 2:
            normals[e, 0] = -ex1
            normals[e, 1] = ex0
        else:
            ex2 = tri[f, 2] - tri[e, 2]
            # cross(e, unit_k) for k = 0, 1, 2
            normals[1 + 3 * e + 0, 0] = 0.0
            normals[1 + 3 * e + 0, 1] = ex2
            normals[1 + 3 * e + 0, 2] = -ex1
            normals[1 + 3 * e + 1, 0] = -ex2
            normals[1 + 3 * e + 1, 1] = 0.0
            normals[1 + 3 * e + 1, 2] = ex0
            normals[1 + 3 * e + 2, 0] = ex1
            normals[1 + 3 * e + 2, 1] = -ex0
            normals[1 + 3 * e + 2, 2] = 0.0
    if ndim == 3:
        e00, e01, e02 = tri[1, 0] - tri[0, 0], tri[1, 1] - tri[0, 1], tri[1, 2] - tri[0, 2]
        e10, e11, e12 = tri[2, 0] - tri[1, 0], tri[2, 1] - tri[1, 1], tri[2, 2] - tri[1, 2]
        normals[0, 0] = e01 * e12 - e02 * e11
        normals[0, 1] = e02 * e10 - e00 * e12
        normals[0, 2] = e00 * e11 - e01 * e10
    t_lo = np.empty(n_axes)
    t_hi = np.empty(n_axes)
    rad = np.empty(n_axes)
    used = np.zeros(n_axes, np.bool_)
    for q in range(n_axes):
        nz = False
        r = 0.0
        for k in range(ndim):
            if normals[q, k] != 0.0:
                nz = True
            r += abs(normals[q, k])
        if not nz:
            continue
        used[q] = True
        rad[q] = 0.5 * r
        lo = math.inf
        hi = -math.inf
        for v in range(3):
            p = 0.0
            for k in range(ndim):
                p += tri[v, k] * normals[q, k]
            lo = min(lo, p)
            hi = max(hi, p)
        t_lo[q] = lo
        t_hi[q] = hi
    lo_c = np.empty(ndim, np.int64)
    hi_c = np.empty(ndim, np.int64)
    for k in range(ndim):
        lo_c[k] = min(a[k], b[k], c[k])
        hi_c[k] = max(a[k], b[k], c[k])
    cell = np.empty(ndim, np.int64)
    for k in range(ndim):
        cell[k] = lo_c[k]
    while True:
        if _cell_blocked(blocked, shape, strides, cell):
            keep = True
            for q in range(n_axes):
                if not used[q]:
                    continue
                p = 0.0
                for k in range(ndim):
                    p += cell[k] * normals[q, k]
                if not (p - rad[q] <= t_hi[q] and t_lo[q] <= p + rad[q]):
                    keep = False
                    break
            if keep:
                return True
        # next cell of the bounding box
        k = ndim - 1
        while k >= 0:
            cell[k] += 1
            if cell[k] <= hi_c[k]:
                break
            cell[k] = lo_c[k]
            k -= 1
        if k < 0:
            return False


# -- the directional dynamical search (Alg. 2) and selection (Alg. 3) ---------------------


@njit(cache=True)
def _dist(coords, u, v, resolution):
    s = 0
    for k in range(coords.shape[1]):
        x = coords[u, k] - coords[v, k]
        s += x * x
    return math.sqrt(float(s)) * resolution


@njit(cache=True)
def _level(code, turns, length_cells, tmax, cmax, turns_ref, resolution, length_ref, max_length, contacts_ref):
    if code == TURNS:
        return min(1.0, turns / turns_ref)
    if code == LENGTH:
        return min(1.0, length_cells * resolution / length_ref)
    if code == TETHER_LENGTH:
        return min(1.0, tmax / max_length)
    return min(1.0, cmax / contacts_ref)


@njit(cache=True)
def _r_path(turns, length_cells, tmax, cmax, elem_code, elem_w, wsum, turns_ref, resolution, length_ref,
            max_length, contacts_ref):
    """The weighted combination's path term r_path (the first half of RiskModel._combine)."""
    r_path = 0.0
    if wsum > 0:
        for k in range(elem_code.shape[0]):
            r_path = r_path + elem_w[k] * _level(elem_code[k], turns, length_cells, tmax, cmax, turns_ref, resolution,
                                                 length_ref, max_length, contacts_ref)
        r_path = r_path / wsum
    return r_path


@njit(cache=True)
def _risk(acc, turns, length_cells, tmax, cmax, weighted, elem_code, elem_w, wsum, w_state, w_path,
          risk_floor, path_hazard, turns_ref, resolution, length_ref, max_length, contacts_ref):
    """RiskModel._combine of RiskModel.path_levels, the same operations in order."""
    if weighted:
        r_path = _r_path(turns, length_cells, tmax, cmax, elem_code, elem_w, wsum, turns_ref, resolution, length_ref,
                         max_length, contacts_ref)
        return w_state * acc + w_path * r_path + risk_floor
    survival = (1.0 - risk_floor) * math.exp(acc)
    for k in range(elem_code.shape[0]):
        share = elem_w[k] / wsum if wsum > 0 else 0.0
        r = _level(elem_code[k], turns, length_cells, tmax, cmax, turns_ref, resolution, length_ref,
                   max_length, contacts_ref)
        survival *= 1.0 - path_hazard * share * r
    return 1.0 - survival


def directional_search(nb, step_len, state_cost, rewards, gamma, start, weighted, elem_code, elem_w, wsum,
                       w_state, w_path, risk_floor, path_hazard, turns_ref, resolution, length_ref,
                       contacts_ref, has_tether, max_length, blocked, shape, coords, init_stack, all_labels):
    """Alg. 2 over (vertex, incoming direction) labels, then Alg. 3's selection.

    Parameters are the arrays and scalars of :class:`planner.risk.RiskModel`
    (``state_cost`` is ``state_risk_flat`` when ``weighted`` else ``log_survival_flat``;
    ``init_stack`` is the tether stack at the start, anchor first).

    Returns
    -------
    best : int
        Label id of the maximum-utility candidate (the start's own label for the unit
        path).
    parent : ndarray of int64
        Parent label of each label (-1 for the root and for labels never reached).
    risk : ndarray of float64
        Risk of each label's path (inf for labels never reached).
    n_closed, relaxations : int
    """
    if not has_tether:
        return _search_free(nb, step_len, state_cost, rewards, gamma, start, weighted, elem_code, elem_w, wsum,
                            w_state, w_path, risk_floor, path_hazard, turns_ref, resolution, length_ref,
                            all_labels)
    return _search_tethered(nb, step_len, state_cost, rewards, gamma, start, weighted, elem_code, elem_w, wsum,
                            w_state, w_path, risk_floor, path_hazard, turns_ref, resolution, length_ref,
                            contacts_ref, max_length, blocked, shape, coords, init_stack, all_labels)


@njit(cache=True)
def _search_free(nb, step_len, state_cost, rewards, gamma, start, weighted, elem_code, elem_w, wsum,
                 w_state, w_path, risk_floor, path_hazard, turns_ref, resolution, length_ref, all_labels):
    """The search without a tether: :func:`_search` with the tether switched off."""
    return _search(nb, step_len, state_cost, rewards, gamma, start, weighted, elem_code, elem_w, wsum, w_state,
                   w_path, risk_floor, path_hazard, turns_ref, resolution, length_ref, 1.0, False, 1.0,
                   np.zeros(1, np.uint8), np.ones(1, np.int64), np.zeros((1, 1), np.int64), np.zeros(1, np.int64),
                   all_labels)


@njit(cache=True)
def _search_tethered(nb, step_len, state_cost, rewards, gamma, start, weighted, elem_code, elem_w, wsum,
                     w_state, w_path, risk_floor, path_hazard, turns_ref, resolution, length_ref,
                     contacts_ref, max_length, blocked, shape, coords, init_stack, all_labels):
    """The search with a tether: each label carries its contact-point stack."""
    return _search(nb, step_len, state_cost, rewards, gamma, start, weighted, elem_code, elem_w, wsum, w_state,
                   w_path, risk_floor, path_hazard, turns_ref, resolution, length_ref, contacts_ref, True,
                   max_length, blocked, shape, coords, init_stack, all_labels)


@njit(cache=True)
def _segment_free(keys, vals, count, blocked, shape, strides, coords, n, p, q):
    """Whether the segment between vertices ``p`` and ``q`` is free, through the cache
    ``keys``/``vals`` (1 free, 2 blocked) of unordered vertex pairs; returns the answer
    and the cache (grown when full)."""
    key = p * n + q if p <= q else q * n + p
    slot = _slot(keys, key)
    if keys[slot] == key:
        return vals[slot] == 1, keys, vals, count
    free = not _segment_blocked(blocked, shape, strides, coords[min(p, q)], coords[max(p, q)])
    keys, vals, count = _cache_insert(keys, vals, count, key, 1 if free else 2)
    return free, keys, vals, count


@njit(cache=True)
def _triangle_free(keys, vals, count, blocked, shape, strides, coords, n, p, q, r):
    """Whether the triangle of vertices ``p``, ``q``, ``r`` is free, through a cache of
    sorted vertex triples (as :func:`_segment_free`)."""
    x0, x1, x2 = p, q, r
    if x0 > x1:
        x0, x1 = x1, x0
    if x1 > x2:
        x1, x2 = x2, x1
    if x0 > x1:
        x0, x1 = x1, x0
    key = (x0 * n + x1) * n + x2
    slot = _slot(keys, key)
    if keys[slot] == key:
        return vals[slot] == 1, keys, vals, count
    free = not _triangle_blocked(blocked, shape, strides, coords[x0], coords[x1], coords[x2])
    keys, vals, count = _cache_insert(keys, vals, count, key, 1 if free else 2)
    return free, keys, vals, count


# -- the tether's contact-point stack (TetherModel.initial, .step, .length) --------------
# A persistent linked list of nodes shared between labels: node ``k`` holds a contact
# point (``node_point``, a vertex; the anchor at depth 0), the node below it, the tether
# length from the anchor to it (``node_cum``) and its depth (contacts below it + 1). A
# label holds its top node. These three are the only places the searches (approx's
# directional search here, exact's branch and bound in :mod:`planner.bnb_kernels`) touch
# the tether rule.


@njit(cache=True, inline="always")
def tether_init(init_stack, start, node_point, node_below, node_cum, node_depth, coords, resolution):
    """Write the start's stack (anchor first) as nodes ``0..len - 1``; returns the node
    count, the top node, the tether length at ``start`` (metres) and its contacts."""
    for k in range(init_stack.shape[0]):
        node_point[k] = init_stack[k]
        node_below[k] = k - 1
        node_depth[k] = k
        node_cum[k] = 0.0 if k == 0 else node_cum[k - 1] + _dist(coords, init_stack[k - 1], init_stack[k],
                                                                 resolution)
    n_nodes = init_stack.shape[0]
    top = n_nodes - 1
    return n_nodes, top, node_cum[top] + _dist(coords, node_point[top], start, resolution), node_depth[top]


@njit(cache=True, inline="always")
def tether_step(top, u, v, node_point, node_below, node_cum, node_depth, seg_keys, seg_vals, seg_count, tri_keys,
                tri_vals, tri_count, blocked, shape, strides, coords, resolution):
    """The vehicle moves from vertex ``u`` to ``v`` with the stack whose top node is ``top``:
    unwind, then wrap (TetherModel.step), then the length (TetherModel.length).

    Returns the new top node (before any push), whether ``u`` is pushed as a new contact
    point (then :func:`tether_push` makes its node, once the move is kept), the tether
    length at ``v`` (metres), its contact count, and the segment and triangle caches
    (grown when full)."""
    n = blocked.shape[0]  # the cache keys are vertex pairs and triples
    while node_depth[top] >= 1:
        below = node_below[top]
        pb = node_point[below]
        free, seg_keys, seg_vals, seg_count = _segment_free(seg_keys, seg_vals, seg_count, blocked, shape, strides,
                                                            coords, n, pb, v)
        if not free:
            break
        free, tri_keys, tri_vals, tri_count = _triangle_free(tri_keys, tri_vals, tri_count, blocked, shape, strides,
                                                             coords, n, pb, node_point[top], v)
        if not free:
            break
        top = below
    pt = node_point[top]
    free, seg_keys, seg_vals, seg_count = _segment_free(seg_keys, seg_vals, seg_count, blocked, shape, strides,
                                                        coords, n, pt, v)
    push = not free
    if push:
        tlen = (node_cum[top] + _dist(coords, pt, u, resolution)) + _dist(coords, u, v, resolution)
        cnew = node_depth[top] + 1
    else:
        tlen = node_cum[top] + _dist(coords, pt, v, resolution)
        cnew = node_depth[top]
    return top, push, tlen, cnew, seg_keys, seg_vals, seg_count, tri_keys, tri_vals, tri_count


@njit(cache=True, inline="always")
def tether_push(node_point, node_below, node_cum, node_depth, n_nodes, top, u, coords, resolution):
    """Push vertex ``u`` as a contact point on node ``top`` (the wrap of :func:`tether_step`);
    returns the node arrays (grown when full), the new node and the node count."""
    if n_nodes == node_point.shape[0]:
        cap = 2 * n_nodes
        p2 = np.empty(cap, np.int64)
        b2 = np.empty(cap, np.int64)
        c2 = np.empty(cap)
        d2 = np.empty(cap, np.int64)
        p2[:n_nodes] = node_point[:n_nodes]
        b2[:n_nodes] = node_below[:n_nodes]
        c2[:n_nodes] = node_cum[:n_nodes]
        d2[:n_nodes] = node_depth[:n_nodes]
        node_point, node_below, node_cum, node_depth = p2, b2, c2, d2
    node_point[n_nodes] = u
    node_below[n_nodes] = top
    node_cum[n_nodes] = node_cum[top] + _dist(coords, node_point[top], u, resolution)
    node_depth[n_nodes] = node_depth[top] + 1
    return node_point, node_below, node_cum, node_depth, n_nodes, n_nodes + 1


@njit(cache=True, inline="always")
def _search(nb, step_len, state_cost, rewards, gamma, start, weighted, elem_code, elem_w, wsum, w_state, w_path,
            risk_floor, path_hazard, turns_ref, resolution, length_ref, contacts_ref, has_tether, max_length,
            blocked, shape, coords, init_stack, all_labels):
    """The one search of both entry points; with ``has_tether`` each label carries its
    contact-point stack (TetherModel.step and .length on a persistent linked list of
    nodes), and a move whose tether would be longer than ``max_length`` is not made.

    Long on purpose: it is the hot loop of the compiled planner, and splitting it into
    numba functions that are not inlined costs a call per relaxation.

    Inlined (``inline="always"``) into :func:`_search_free` and :func:`_search_tethered`,
    so each is compiled with ``has_tether`` a constant: the branches of the other case
    are gone from its machine code (a run-time flag costs the untethered search ~25 %).

    With the weighted combination, a label's path term r_path never decreases along a
    path (turns, length, tether length and contacts only grow, the weights are >= 0) and
    every operation of the risk is monotone, so ``w_state * acc + w_path * r_path of the
    parent + risk_floor`` is a lower bound of the child's risk, bitwise: when it cannot
    improve the label, neither can the risk, and the move is dropped before the tether
    step and the risk are computed (the same decision, cheaper)."""
    if not has_tether:
        max_length = 1.0
        contacts_ref = 1.0
    # int64 from the start: a literal 0 passed to a helper would compile it a second time
    zero = np.int64(0)
    n, D = nb.shape
    L = D + 1
    N = n * L
    risk = np.full(N, np.inf)
    parent = np.full(N, -1, np.int64)
    closed = np.zeros(N, np.bool_)
    closed_at_vertex = np.zeros(n, np.bool_)
    acc = np.zeros(N)
    turns = np.zeros(N, np.int64)
    length = np.zeros(N)
    reward = np.zeros(N)
    path_term = np.zeros(N if weighted else 1)
    order = np.empty(N, np.int64)
    # tether: each label's top node, tether length and contacts so far
    NT = N if has_tether else 1
    lab_top = np.zeros(NT, np.int64)
    lab_tmax = np.zeros(NT)
    lab_cmax = np.zeros(NT, np.int64)
    cap = 1024 if has_tether else 1
    node_point = np.empty(cap, np.int64)
    node_below = np.empty(cap, np.int64)
    node_cum = np.empty(cap)
    node_depth = np.empty(cap, np.int64)
    n_nodes = 0
    cap = 1 << 12 if has_tether else 1
    seg_keys = np.full(cap, -1, np.int64)
    seg_vals = np.zeros(cap, np.int8)
    seg_count = np.int64(0)
    tri_keys = np.full(cap, -1, np.int64)
    tri_vals = np.zeros(cap, np.int8)
    tri_count = np.int64(0)
    ndim = coords.shape[1]
    strides = np.empty(ndim, np.int64)
    s = 1
    for k in range(ndim - 1, -1, -1):
        strides[k] = s
        s *= shape[k]

    s_id = start * L + D
    acc[s_id] = state_cost[start]
    reward[s_id] = rewards[start]
    tmax0 = 0.0
    cmax0 = np.int64(0)
    if has_tether:
        n_nodes, top0, tmax0, cmax0 = tether_init(init_stack, start, node_point, node_below, node_cum, node_depth,
                                                  coords, resolution)
        lab_top[s_id] = top0
        lab_tmax[s_id] = tmax0
        lab_cmax[s_id] = cmax0
    risk[s_id] = _risk(acc[s_id], zero, 0.0, tmax0, cmax0, weighted, elem_code, elem_w, wsum, w_state, w_path,
                       risk_floor, path_hazard, turns_ref, resolution, length_ref, max_length, contacts_ref)
    if weighted:
        path_term[s_id] = _r_path(zero, 0.0, tmax0, cmax0, elem_code, elem_w, wsum, turns_ref, resolution, length_ref,
                                  max_length, contacts_ref)
    hk = np.empty(1024, np.float64)
    hs = np.empty(1024, np.int64)
    hl = np.empty(1024, np.int64)
    hsize = _heap_push(hk, hs, hl, zero, risk[s_id], zero, s_id)
    seq = zero + 1
    n_closed = 0
    relaxations = 0
    while hsize > 0:
        lid, hsize = _heap_pop(hk, hs, hl, hsize)
        if closed[lid]:
            continue
        closed[lid] = True
        order[n_closed] = lid
        n_closed += 1
        u = lid // L
        last = lid - u * L
        if last == D:
            last = -1
        closed_at_vertex[u] = True
        acc_l = acc[lid]
        turns_l = turns[lid]
        len_l = length[lid]
        rp_l = path_term[lid] if weighted else 0.0
        for d in range(D):
            v = nb[u, d]
            if v < 0:
                continue
            tid = v * L + d
            if closed[tid]:
                continue
            relaxations += 1
            step = step_len[d]
            if weighted:
                nacc = acc_l + state_cost[v] * step
                # the lower bound of the docstring
                if not w_state * nacc + w_path * rp_l + risk_floor < risk[tid]:
                    continue
            else:
                nacc = acc_l + step * state_cost[v]
            nturns = turns_l + (1 if last >= 0 and d != last else 0)
            nlength = len_l + step
            ntmax = 0.0
            ncmax = zero
            push = False
            new_top = 0
            if has_tether:
                (new_top, push, tlen, cnew, seg_keys, seg_vals, seg_count, tri_keys, tri_vals,
                 tri_count) = tether_step(lab_top[lid], u, v, node_point, node_below, node_cum, node_depth, seg_keys,
                                          seg_vals, seg_count, tri_keys, tri_vals, tri_count, blocked, shape,
                                          strides, coords, resolution)
                if tlen > max_length + 1e-9:
                    continue
                ntmax = max(lab_tmax[lid], tlen)
                ncmax = max(lab_cmax[lid], cnew)
            rp = 0.0
            if weighted:
                rp = _r_path(nturns, nlength, ntmax, ncmax, elem_code, elem_w, wsum, turns_ref, resolution,
                             length_ref, max_length, contacts_ref)
                nr = w_state * nacc + w_path * rp + risk_floor
            else:
                nr = _risk(nacc, nturns, nlength, ntmax, ncmax, weighted, elem_code, elem_w, wsum, w_state, w_path,
                           risk_floor, path_hazard, turns_ref, resolution, length_ref, max_length, contacts_ref)
            if not nr < risk[tid]:
                continue
            if closed_at_vertex[v]:
                on_path = False
                x = lid
                while x >= 0:
                    if x // L == v:
                        on_path = True
                        break
                    x = parent[x]
                if on_path:
                    continue
            risk[tid] = nr
            parent[tid] = lid
            acc[tid] = nacc
            turns[tid] = nturns
            length[tid] = nlength
            if weighted:
                path_term[tid] = rp
            reward[tid] = gamma * reward[lid] + rewards[v]
            if has_tether:
                if push:
                    node_point, node_below, node_cum, node_depth, new_top, n_nodes = tether_push(
                        node_point, node_below, node_cum, node_depth, n_nodes, new_top, u, coords, resolution)
                lab_top[tid] = new_top
                lab_tmax[tid] = ntmax
                lab_cmax[tid] = ncmax
            if hsize == hk.shape[0]:
                hk, hs, hl = _heap_grow(hk, hs, hl)
            hsize = _heap_push(hk, hs, hl, hsize, nr, seq, tid)
            seq += 1
    best = _lower_stage(order, n_closed, reward, risk, s_id, start, n, L, all_labels)
    return best, parent, risk, n_closed, relaxations


@njit(cache=True)
def _lower_stage(order, n_closed, reward, risk, s_id, start, n, L, all_labels):
    """Alg. 3 on the closed labels: the unit path first, then candidates in closing order
    (each vertex's first closed label is its minimum-risk one, or every label with
    ``all_labels``); ties keep the earlier candidate. Returns the winning label."""
    best = s_id
    best_u = reward[s_id] / risk[s_id]
    seen = np.zeros(n, np.bool_)
    seen[start] = True
    for k in range(1, n_closed):
        lid = order[k]
        if not all_labels:
            v = lid // L
            if seen[v]:
                continue
            seen[v] = True
        ut = reward[lid] / risk[lid]
        if ut > best_u:
            best_u = ut
            best = lid
    return best


# -- lower stage on an expanded-graph shortest-path tree ----------------------------------


@njit(cache=True)
def expanded_lower_stage(dist, pred, D, start, rewards, gamma, all_labels):
    """Candidates of the expanded-graph search: per vertex the label of least path
    weight (ties: smallest label id), or every reached label; only labels whose tree
    path is simple. Returns the candidate label ids in order of weight, then label id,
    and each one's discounted reward."""
    L = D + 1
    N = dist.shape[0]
    n = N // L
    s_id = start * L + D
    order = np.argsort(dist, kind="mergesort")
    chosen = np.zeros(N, np.bool_)
    seen = np.zeros(n, np.bool_)
    seen[start] = True
    mark = np.full(n, -1, np.int64)
    out = np.empty(N, np.int64)
    out_reward = np.empty(N)
    m = 0
    path = np.empty(n + 1, np.int64)
    for k in range(N):
        lid = order[k]
        if not np.isfinite(dist[lid]) or lid == s_id:
            continue
        v = lid // L
        if not all_labels:
            if seen[v]:
                continue
            seen[v] = True
        # walk the tree path; reject it when it revisits a vertex
        simple = True
        depth = 0
        x = lid
        while x >= 0:
            w = x // L
            if mark[w] == lid:
                simple = False
                break
            mark[w] = lid
            if depth > n:
                simple = False
                break
            path[depth] = w
            depth += 1
            x = pred[x]
        if not simple:
            continue
        r = rewards[path[depth - 1]]
        for j in range(depth - 2, -1, -1):
            r = gamma * r + rewards[path[j]]
        chosen[lid] = True
        out[m] = lid
        out_reward[m] = r
        m += 1
    return out[:m], out_reward[:m]
