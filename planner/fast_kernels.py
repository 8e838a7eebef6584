"""Compiled kernels of the fast approximate planner (numba, ``cache=True``).

Everything here works on flat arrays: the neighbour table of :class:`planner.grid.Grid`,
per-vertex state cost and reward, per-label arrays indexed by the label id
``v * (D + 1) + d``. The arithmetic repeats :class:`planner.risk.RiskModel`'s
incremental evaluator operation by operation, in the same order, so risks are bitwise
equal to the Python evaluator's; see :mod:`planner.fast` for the driver and the rules
of when these kernels may be used.

Element codes (the ``elem_code`` array, in the model's element order):
``0`` turns, ``1`` length, ``2`` tether length, ``3`` tether contacts.

Combination codes (``combination``): ``0`` weighted, ``1`` probabilistic, ``2`` fuzzy,
whose parameters are the float array ``fz`` (:func:`planner.fuzzy.pack`'s layout; zeros
for the other combinations).

The tether is stepped by three functions that other compiled searches call too (exact's
branch and bound): :func:`tether_init` (the start's stack as nodes),
:func:`tether_step` (one move: the 2-D taut string's :func:`tether_plane_step` or the 3-D
cell rule :func:`tether_cell_step`, then the length) and :func:`tether_push` (the new contact
points as nodes, once the move is kept); below them :func:`tether_first_catch`,
:func:`tether_sweep`, :func:`tether_piece` (one straight piece's length) and
:func:`tether_padded` (the occupancy the sweep takes). :func:`planner.fast.tether_stack_rows`
turns a Python stack into the node rows :func:`tether_init` takes.

In 3-D a move is kept only when the tether's **bound** fits (TetherModel.bound_length and
home_bound, the same operations): ``laid + length * resolution`` with the way home,
``+ (reserve + length * resolution)`` (``bound_i[0]`` = 1, the route), and in a
world extruded along axis ``bound_i[1]`` (``bound_i[0]`` = 2) at most the projection's taut
string lifted by :func:`bound_lift` (``bound_i[2]`` the anchor's doubled coordinate along
the axis), stepped by :func:`tether_plane_step` on its own nodes in the same node arrays
(:func:`tether_rows_into` writes the start's). In 2-D (``bound_i[0]`` = 0) the bound is the
taut length.
"""

from __future__ import annotations

import math

import numpy as np

from .jit import njit

__all__ = ["directional_search", "expanded_lower_stage", "tether_init", "tether_step", "tether_push",
           "tether_grow", "tether_push_into", "tether_first_catch", "tether_sweep", "tether_piece",
           "tether_cell_step", "tether_padded", "tether_plane_step", "tether_rows_into", "bound_lift"]

TURNS, LENGTH, TETHER_LENGTH, TETHER_CONTACTS = 0, 1, 2, 3
WEIGHTED, PROBABILISTIC, FUZZY = 0, 1, 2
#: What bounds the tether (``bound_i[0]``): its taut length (2-D), the route, the route and the
#: extruded world's exact length.
BOUND_EXACT, BOUND_ROUTE, BOUND_EXTRUDED = 0, 1, 2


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


# -- the taut string in 2-D (planner/tether.py's sweep, the same integer arithmetic) -------
# Points are doubled integer coordinates (cell centres even, corners odd); ``padded`` is the
# occupancy with a ring of blocked cells around it (cell (i, j) at padded[i + 1, j + 1]).
# Event times are rationals num / den (den > 0) compared by cross-multiplication.


@njit(cache=True, inline="always")
def _sgn(x):
    return (x > 0) - (x < 0)


@njit(cache=True)
def _blocked2(padded, x, y):
    """Whether the cell with doubled centre (x, y) is blocked or outside the grid."""
    i = x // 2 + 1
    j = y // 2 + 1
    if i < 0 or j < 0 or i >= padded.shape[0] or j >= padded.shape[1]:
        return True
    return padded[i, j] != 0


@njit(cache=True)
def _catches(padded, cx, cy, ux, uy, sigma):
    """TetherModel._catches: whether the string along (ux, uy), turning ``sigma``,
    catches on corner (cx, cy)."""
    a = _sgn(ux)
    b = _sgn(uy)
    if a != 0 and b != 0:
        if sigma > 0:
            return _blocked2(padded, cx - b, cy + a)
        return _blocked2(padded, cx + b, cy - a)
    if b == 0:
        side = sigma * a
        return _blocked2(padded, cx - a, cy + side) and not _blocked2(padded, cx + a, cy + side)
    side = -sigma * b
    return _blocked2(padded, cx + side, cy - b) and not _blocked2(padded, cx + side, cy + b)


@njit(cache=True)
def tether_first_catch(padded, tx, ty, x0, y0, dx, dy, tn_num, tn_den):
    """The first corner the piece of string from (tx, ty) to the vehicle moving from
    (x0, y0) by (dx, dy) catches on, at a time ``tn_num / tn_den <= t < 1``
    (TetherModel._first_catch).

    Returns ``(found, t_num, t_den, cx, cy, sigma)``: the time, the corner and the turn
    (+1 counter-clockwise) of the new contact."""
    sigma = _sgn((x0 - tx) * dy - (y0 - ty) * dx)
    if sigma == 0:
        return False, np.int64(0), np.int64(1), np.int64(0), np.int64(0), np.int64(0)
    cx_max = 2 * (padded.shape[0] - 2) - 1
    cy_max = 2 * (padded.shape[1] - 2) - 1
    lox = max(min(tx, x0, x0 + dx), -1) | 1
    hix = min(max(tx, x0, x0 + dx), cx_max)
    loy = max(min(ty, y0, y0 + dy), -1) | 1
    hiy = min(max(ty, y0, y0 + dy), cy_max)
    found = False
    bn = np.int64(0)
    bd = np.int64(1)
    bx = np.int64(0)
    by = np.int64(0)
    bfar = np.int64(0)
    x1 = x0 + dx
    y1 = y0 + dy
    for cx in range(lox, hix + 1, 2):
        ux = cx - tx
        # only the corners of this column inside the triangle (tx, ty), (x0, y0), (x1, y1): its
        # y-range on the column, widened by one unit (a superset; the tests below are exact)
        ylo = math.inf
        yhi = -math.inf
        for e in range(3):
            if e == 0:
                px, py, qx, qy = tx, ty, x0, y0
            elif e == 1:
                px, py, qx, qy = x0, y0, x1, y1
            else:
                px, py, qx, qy = x1, y1, tx, ty
            if min(px, qx) <= cx <= max(px, qx):
                if px == qx:
                    ylo = min(ylo, float(min(py, qy)))
                    yhi = max(yhi, float(max(py, qy)))
                else:
                    y = py + (cx - px) * (qy - py) / (qx - px)
                    ylo = min(ylo, y)
                    yhi = max(yhi, y)
        if ylo > yhi:
            continue
        cy_lo = max(loy, (np.int64(math.floor(ylo)) - 1) | 1)
        cy_hi = min(hiy, np.int64(math.ceil(yhi)) + 1)
        for cy in range(cy_lo, cy_hi + 1, 2):
            uy = cy - ty
            if ux == 0 and uy == 0:
                continue
            g1 = dx * uy - dy * ux
            if g1 == 0:
                continue
            num = -((x0 - tx) * uy - (y0 - ty) * ux)
            den = g1
            if den < 0:
                num = -num
                den = -den
            if num * tn_den < tn_num * den or num >= den:
                continue
            # the corner strictly between the pivot and the vehicle, on u's dominant axis
            if abs(ux) >= abs(uy):
                if _sgn(x0 * den + num * dx - cx * den) != _sgn(ux):
                    continue
            elif _sgn(y0 * den + num * dy - cy * den) != _sgn(uy):
                continue
            if found and num * bd > bn * den:
                continue
            if not _catches(padded, cx, cy, ux, uy, sigma):
                continue
            far = ux * ux + uy * uy
            if not found or num * bd < bn * den or far > bfar:
                found = True
                bn = num
                bd = den
                bx = cx
                by = cy
                bfar = far
    return found, bn, bd, bx, by, np.int64(sigma)


@njit(cache=True)
def tether_sweep(padded, node_p2, node_turn, node_below, top, x0, y0, x1, y1, push_p2, push_turn):
    """The 2-D tether step (TetherModel.step): the vehicle moves from (x0, y0) to (x1, y1)
    (doubled coordinates) with the string's stack the persistent linked list of nodes
    ending at ``top`` (``node_p2[k]`` its point, ``node_turn[k]`` its turn, +1 / -1, 0 at
    the anchor, ``node_below[k]`` the node under it, -1 under the anchor).

    Nothing is written to the nodes. Returns ``(base, n_push)``: after the step the stack
    is the nodes up to ``base`` and then ``push_p2[:n_push]`` / ``push_turn[:n_push]`` on
    top (to be appended by the caller if it keeps the move). An array stack is the same
    list with ``node_below[k] = k - 1``."""
    dx = x1 - x0
    dy = y1 - y0
    base = top
    n = 0
    if dx == 0 and dy == 0:
        return base, n
    tn = np.int64(0)
    td = np.int64(1)
    for _ in range(100000):
        if n > 0:
            tx = push_p2[n - 1, 0]
            ty = push_p2[n - 1, 1]
            s = push_turn[n - 1]
            has_below = True
            if n > 1:
                bx = push_p2[n - 2, 0]
                by = push_p2[n - 2, 1]
            else:
                bx = node_p2[base, 0]
                by = node_p2[base, 1]
        else:
            tx = node_p2[base, 0]
            ty = node_p2[base, 1]
            s = node_turn[base]
            b = node_below[base]
            has_below = b >= 0
            bx = node_p2[b, 0] if has_below else tx
            by = node_p2[b, 1] if has_below else ty
        pop = False
        pn = np.int64(0)
        pd = np.int64(1)
        if has_below:
            ex = tx - bx
            ey = ty - by
            f0 = ex * (y0 - ty) - ey * (x0 - tx)
            f1 = ex * dy - ey * dx
            if s * f1 < 0:
                pn = -f0
                pd = f1
                if pd < 0:
                    pn = -pn
                    pd = -pd
                if pn <= pd:
                    pop = True
                    if pn * td < tn * pd:
                        pn = tn
                        pd = td
        found, cn, cd, cx, cy, sigma = tether_first_catch(padded, tx, ty, x0, y0, dx, dy, tn, td)
        if pop and (not found or pn * cd <= cn * pd):
            if n > 0:
                n -= 1
            else:
                base = node_below[base]
            tn = pn
            td = pd
        elif found:
            if n == push_p2.shape[0]:
                raise RuntimeError("tether_sweep: push buffer full")
            push_p2[n, 0] = cx
            push_p2[n, 1] = cy
            push_turn[n] = sigma
            n += 1
            tn = cn
            td = cd
        else:
            return base, n
    raise RuntimeError("tether_sweep did not settle")


@njit(cache=True, inline="always")
def tether_piece(ax, ay, az, bx, by, bz, half):
    """Length in metres of a straight piece between doubled points (``half`` = resolution
    / 2): TetherModel.length's term, the same operations."""
    s = (ax - bx) * (ax - bx) + (ay - by) * (ay - by) + (az - bz) * (az - bz)
    return math.sqrt(float(s)) * half


@njit(cache=True)
def tether_plane_step(padded, node_p2, node_turn, node_below, node_cum, node_depth, top, x0, y0, x1, y1, push_p2,
                      push_turn, half):
    """The 2-D taut string's move from (x0, y0) to (x1, y1) (doubled coordinates;
    :func:`tether_sweep`), then its length and contact count (TetherModel.step, .length
    and .contacts): ``(new_top, n_push, length, contacts)``. Nothing is written to the nodes.
    A zero move changes nothing."""
    new_top, n_push = tether_sweep(padded, node_p2, node_turn, node_below, top, x0, y0, x1, y1, push_p2, push_turn)
    tlen = node_cum[new_top]
    px = node_p2[new_top, 0]
    py = node_p2[new_top, 1]
    for k in range(n_push):
        tlen = tlen + tether_piece(px, py, 0, push_p2[k, 0], push_p2[k, 1], 0, half)
        px = push_p2[k, 0]
        py = push_p2[k, 1]
    tlen = tlen + tether_piece(px, py, 0, x1, y1, 0, half)
    return new_top, n_push, tlen, node_depth[new_top] + n_push


@njit(cache=True, inline="always")
def bound_lift(flat, height2, anchor2, half):
    """The 3-D length of a taut string in a world extruded along an axis: the projection's
    taut length ``flat`` (metres) unfolded over the offset along the axis (doubled
    coordinates of the vehicle and the anchor), TetherModel.bound_length's operations."""
    dz = float(abs(height2 - anchor2)) * half
    return math.sqrt(flat * flat + dz * dz)


# -- the directional dynamical search (Alg. 2) and selection (Alg. 3) ---------------------


@njit(cache=True)
def _membership(x, lo, hi):
    """planner.fuzzy.membership, the same operations."""
    return min(1.0, max(0.0, (x - lo) / (hi - lo)))


@njit(cache=True)
def _level(code, turns, length_cells, tmax, cmax, turns_ref, resolution, length_ref, max_length, contacts_ref,
           combination, fz):
    if combination == FUZZY:  # the element's membership function (RiskModel.fuzzy_level)
        if code == TURNS:
            return _membership(float(turns), fz[0], fz[1])
        if code == LENGTH:
            return _membership(length_cells * resolution, fz[2], fz[3])
        if code == TETHER_LENGTH:
            return _membership(tmax / max_length, fz[4], fz[5])
        return _membership(float(cmax), fz[6], fz[7])
    if code == TURNS:
        return min(1.0, turns / turns_ref)
    if code == LENGTH:
        return min(1.0, length_cells * resolution / length_ref)
    if code == TETHER_LENGTH:
        return min(1.0, tmax / max_length)
    return min(1.0, cmax / contacts_ref)


@njit(cache=True)
def _r_path(turns, length_cells, tmax, cmax, elem_code, elem_w, wsum, turns_ref, resolution, length_ref,
            max_length, contacts_ref, combination, fz):
    """The weighted mean of the path levels: the weighted combination's path term r_path
    (the first half of RiskModel._combine), the fuzzy one's P (RiskModel._path_mean)."""
    r_path = 0.0
    if wsum > 0:
        for k in range(elem_code.shape[0]):
            r_path = r_path + elem_w[k] * _level(elem_code[k], turns, length_cells, tmax, cmax, turns_ref, resolution,
                                                 length_ref, max_length, contacts_ref, combination, fz)
        r_path = r_path / wsum
    return r_path


@njit(cache=True)
def _fuzzy_combine(S, P, fz):
    """planner.fuzzy.combine, the same operations in the same order."""
    A1 = min(1.0, S / fz[8])
    A2 = max(0.0, (S - fz[8]) / (fz[9] - fz[8]))
    B1 = min(1.0, max(0.0, P / fz[10]))
    B2 = min(1.0, max(0.0, (P - fz[10]) / (1.0 - fz[10])))
    r = fz[11] + fz[12] * A1 + fz[13] * A2 + fz[14] * B1 + fz[15] * B2
    return r + (fz[16] * (A1 * B1) + fz[17] * (A1 * B2) + fz[18] * (A2 * B1) + fz[19] * (A2 * B2))


@njit(cache=True)
def _risk(acc, turns, length_cells, tmax, cmax, combination, elem_code, elem_w, wsum, w_state, w_path,
          risk_floor, path_hazard, fz, turns_ref, resolution, length_ref, max_length, contacts_ref):
    """RiskModel._combine of RiskModel.path_levels, the same operations in order."""
    if combination != PROBABILISTIC:
        r_path = _r_path(turns, length_cells, tmax, cmax, elem_code, elem_w, wsum, turns_ref, resolution, length_ref,
                         max_length, contacts_ref, combination, fz)
        if combination == FUZZY:
            return _fuzzy_combine(acc, r_path, fz)
        return w_state * acc + w_path * r_path + risk_floor
    survival = (1.0 - risk_floor) * math.exp(acc)
    for k in range(elem_code.shape[0]):
        share = elem_w[k] / wsum if wsum > 0 else 0.0
        r = _level(elem_code[k], turns, length_cells, tmax, cmax, turns_ref, resolution, length_ref,
                   max_length, contacts_ref, combination, fz)
        survival *= 1.0 - path_hazard * share * r
    return 1.0 - survival


def directional_search(nb, step_len, state_cost, rewards, gamma, start, combination, elem_code, elem_w, wsum,
                       w_state, w_path, risk_floor, path_hazard, fz, turns_ref, resolution, length_ref,
                       contacts_ref, has_tether, max_length, blocked, shape, coords, init_stack, all_labels,
                       bound_i=None, laid=0.0, reserve=0.0, padded2=None, coords2=None, bound_rows=None):
    """Alg. 2 over (vertex, incoming direction) labels, then Alg. 3's selection.

    Parameters are the arrays and scalars of :class:`planner.risk.RiskModel`
    (``state_cost`` is ``log_survival_flat`` when ``combination`` is probabilistic, else
    ``state_risk_flat``; ``fz`` the fuzzy parameters;
    ``init_stack`` is the tether stack at the start, anchor first, one row per entry:
    ``(cell id or -1, turn, doubled x, y, z)``, :func:`planner.fast.tether_stack_rows`;
    ``bound_i``, ``laid``, ``reserve``, ``padded2``, ``coords2`` and ``bound_rows`` say what
    bounds the tether in 3-D, :func:`planner.fast.bound_arrays`: the module docstring).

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
        return _search_free(nb, step_len, state_cost, rewards, gamma, start, combination, elem_code, elem_w, wsum,
                            w_state, w_path, risk_floor, path_hazard, fz, turns_ref, resolution, length_ref,
                            all_labels)
    if bound_i is None:  # 2-D: the taut length is the bound
        bound_i, padded2, coords2, bound_rows = (np.zeros(3, np.int64), np.ones((1, 1), np.uint8),
                                                 np.zeros((1, 2), np.int64), np.zeros((1, 5), np.int64))
    return _search_tethered(nb, step_len, state_cost, rewards, gamma, start, combination, elem_code, elem_w, wsum,
                            w_state, w_path, risk_floor, path_hazard, fz, turns_ref, resolution, length_ref,
                            contacts_ref, max_length, blocked, shape, coords, init_stack, all_labels,
                            (bound_i, float(laid), float(reserve), padded2, coords2, bound_rows))


@njit(cache=True, nogil=True)
def _search_free(nb, step_len, state_cost, rewards, gamma, start, combination, elem_code, elem_w, wsum,
                 w_state, w_path, risk_floor, path_hazard, fz, turns_ref, resolution, length_ref, all_labels):
    """The search without a tether: :func:`_search` with the tether switched off."""
    return _search(nb, step_len, state_cost, rewards, gamma, start, combination, elem_code, elem_w, wsum, w_state,
                   w_path, risk_floor, path_hazard, fz, turns_ref, resolution, length_ref, 1.0, False, 1.0,
                   np.zeros(1, np.uint8), np.ones(1, np.int64), np.zeros((1, 1), np.int64), np.zeros((1, 5), np.int64),
                   all_labels, (np.zeros(3, np.int64), 0.0, 0.0, np.ones((1, 1), np.uint8),
                                np.zeros((1, 2), np.int64), np.zeros((1, 5), np.int64)))


@njit(cache=True, nogil=True)
def _search_tethered(nb, step_len, state_cost, rewards, gamma, start, combination, elem_code, elem_w, wsum,
                     w_state, w_path, risk_floor, path_hazard, fz, turns_ref, resolution, length_ref,
                     contacts_ref, max_length, blocked, shape, coords, init_stack, all_labels, bound):
    """The search with a tether: each label carries its contact-point stack (and in an
    extruded 3-D world the bound's)."""
    return _search(nb, step_len, state_cost, rewards, gamma, start, combination, elem_code, elem_w, wsum, w_state,
                   w_path, risk_floor, path_hazard, fz, turns_ref, resolution, length_ref, contacts_ref, True,
                   max_length, blocked, shape, coords, init_stack, all_labels, bound)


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


@njit(cache=True, inline="always")
def tether_cell_step(seg_keys, seg_vals, seg_count, tri_keys, tri_vals, tri_count, blocked, shape, strides, coords,
                     node_point, node_below, node_depth, top, v):
    """The 3-D (cell) tether step's tests (TetherModel._cell_step) on a node list as
    :func:`tether_sweep`'s (``node_point`` the cells, ``node_depth`` 0 at the anchor): unwind
    from ``top`` for the vehicle at vertex ``v``. Returns ``(top, free, caches...)``: the node
    after the pops and whether the segment from it to ``v`` is free (if not, the caller
    pushes the previous vertex), and the segment and triangle caches (grown when full)."""
    n = coords.shape[0]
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
    free, seg_keys, seg_vals, seg_count = _segment_free(seg_keys, seg_vals, seg_count, blocked, shape, strides,
                                                        coords, n, node_point[top], v)
    return top, free, seg_keys, seg_vals, seg_count, tri_keys, tri_vals, tri_count


@njit(cache=True)
def tether_padded(blocked, shape):
    """The 2-D occupancy (flat, row-major, ``shape`` (nx, ny)) with a ring of blocked cells
    around it, as :func:`tether_sweep` takes it: cell (i, j) at ``[i + 1, j + 1]``."""
    padded = np.ones((shape[0] + 2, shape[1] + 2), np.uint8)
    for i in range(shape[0]):
        for j in range(shape[1]):
            padded[i + 1, j + 1] = blocked[i * shape[1] + j]
    return padded


# -- the tether step on a persistent node list ---------------------------------------------
# A node is one stack entry: its point (``node_p2``, doubled coordinates, z = 0 in 2-D), its
# cell (``node_point``, a vertex; -1 for a 2-D corner), its turn (``node_turn``, +1 / -1 for a
# 2-D corner, 0 otherwise), the node below it (-1 under the anchor), the tether length from
# the anchor to it (``node_cum``, metres) and its depth (``node_depth``, 0 at the anchor). A
# label holds its top node; nodes are never changed once made, so labels share them. These
# three functions are the only places the searches (approx's directional search here,
# exact's branch and bound in :mod:`planner.bnb_kernels`) touch the tether rule: ``exact``
# (2-D) is the taut string on ``padded`` (:func:`tether_padded`), otherwise the 3-D cell rule
# on ``blocked`` with its segment and triangle caches; ``half`` is resolution / 2.


@njit(cache=True, inline="always")
def tether_init(init_stack, start, node_point, node_below, node_cum, node_depth, node_turn, node_p2, coords, half):
    """Write the start's stack (:func:`planner.fast.tether_stack_rows`' rows, anchor first)
    as nodes ``0..len - 1`` (the arrays must have room); returns the node count, the top
    node, the tether length at vertex ``start`` (metres) and its contact count."""
    for k in range(init_stack.shape[0]):
        node_point[k] = init_stack[k, 0]
        node_turn[k] = init_stack[k, 1]
        for c in range(3):
            node_p2[k, c] = init_stack[k, 2 + c]
        node_below[k] = k - 1
        node_depth[k] = k
        node_cum[k] = 0.0 if k == 0 else node_cum[k - 1] + tether_piece(
            node_p2[k - 1, 0], node_p2[k - 1, 1], node_p2[k - 1, 2], node_p2[k, 0], node_p2[k, 1], node_p2[k, 2],
            half)
    n_nodes = init_stack.shape[0]
    top = n_nodes - 1
    sz = 2 * coords[start, 2] if coords.shape[1] == 3 else 0
    tlen = node_cum[top] + tether_piece(node_p2[top, 0], node_p2[top, 1], node_p2[top, 2], 2 * coords[start, 0],
                                        2 * coords[start, 1], sz, half)
    return n_nodes, top, tlen, node_depth[top]


@njit(cache=True, inline="always")
def tether_rows_into(rows, base, node_point, node_below, node_cum, node_depth, node_turn, node_p2, half):
    """Write a stack's rows (:func:`planner.fast.tether_stack_rows`, anchor first) as the
    nodes ``base..base + len - 1`` (the arrays must have room); returns the node count and
    the top node."""
    for k in range(rows.shape[0]):
        m = base + k
        node_point[m] = rows[k, 0]
        node_turn[m] = rows[k, 1]
        for c in range(3):
            node_p2[m, c] = rows[k, 2 + c]
        node_below[m] = m - 1 if k > 0 else -1
        node_depth[m] = k
        node_cum[m] = 0.0 if k == 0 else node_cum[m - 1] + tether_piece(
            node_p2[m - 1, 0], node_p2[m - 1, 1], node_p2[m - 1, 2], node_p2[m, 0], node_p2[m, 1], node_p2[m, 2],
            half)
    n_nodes = base + rows.shape[0]
    return n_nodes, n_nodes - 1


@njit(cache=True, inline="always")
def tether_step(top, u, v, node_point, node_below, node_cum, node_depth, node_turn, node_p2, seg_keys, seg_vals,
                seg_count, tri_keys, tri_vals, tri_count, blocked, shape, strides, coords, padded, push_p2, push_turn,
                exact, half):
    """The vehicle moves from vertex ``u`` to ``v`` with the stack whose top node is ``top``
    (TetherModel.step, then TetherModel.length). Nothing is written to the nodes.

    Returns ``(new_top, n_push, tlen, contacts, seg_keys, seg_vals, seg_count, tri_keys,
    tri_vals, tri_count)``: the node the new stack keeps up to, the number of contact points
    to push on it (2-D: ``push_p2[:n_push]`` / ``push_turn[:n_push]``, any number; 3-D: 0 or
    1, vertex ``u``), made by :func:`tether_push` once the move is kept, the tether length at
    ``v`` (metres), its contact count, and the caches (grown when full; untouched in 2-D)."""
    ndim = coords.shape[1]
    vz = 2 * coords[v, 2] if ndim == 3 else 0
    if exact:
        # the taut string's sweep (TetherModel.step), then its length
        new_top, n_push, tlen, cnew = tether_plane_step(padded, node_p2, node_turn, node_below, node_cum, node_depth,
                                                        top, 2 * coords[u, 0], 2 * coords[u, 1], 2 * coords[v, 0],
                                                        2 * coords[v, 1], push_p2, push_turn, half)
    else:
        # 3-D cells: unwind, then wrap (TetherModel._cell_step), then the length
        (new_top, free, seg_keys, seg_vals, seg_count, tri_keys, tri_vals,
         tri_count) = tether_cell_step(seg_keys, seg_vals, seg_count, tri_keys, tri_vals, tri_count, blocked, shape,
                                       strides, coords, node_point, node_below, node_depth, top, v)
        if not free:
            n_push = 1
            uz = 2 * coords[u, 2] if ndim == 3 else 0
            tlen = (node_cum[new_top] + tether_piece(node_p2[new_top, 0], node_p2[new_top, 1], node_p2[new_top, 2],
                                                     2 * coords[u, 0], 2 * coords[u, 1], uz, half)
                    ) + tether_piece(2 * coords[u, 0], 2 * coords[u, 1], uz, 2 * coords[v, 0], 2 * coords[v, 1], vz,
                                     half)
            cnew = node_depth[new_top] + 1
        else:
            n_push = 0
            tlen = node_cum[new_top] + tether_piece(node_p2[new_top, 0], node_p2[new_top, 1], node_p2[new_top, 2],
                                                    2 * coords[v, 0], 2 * coords[v, 1], vz, half)
            cnew = node_depth[new_top]
    return new_top, n_push, tlen, cnew, seg_keys, seg_vals, seg_count, tri_keys, tri_vals, tri_count


@njit(cache=True, inline="always")
def tether_push(node_point, node_below, node_cum, node_depth, node_turn, node_p2, n_nodes, top, n_push, u, push_p2,
                push_turn, coords, exact, half):
    """Make the ``n_push`` contact points of :func:`tether_step` as nodes on node ``top``
    (2-D: ``push_p2`` / ``push_turn``'s first rows; 3-D: vertex ``u``); returns the node
    arrays (each grown when full), the new top node and the node count.

    :func:`tether_grow` and :func:`tether_push_into`, the two halves, are what a hot loop
    calls instead: this function hands six arrays back on every call, and their reference
    counting alone costs approx's 3-D search about 15 %."""
    if n_nodes + n_push > node_point.shape[0]:
        (node_point, node_below, node_cum, node_depth, node_turn,
         node_p2) = tether_grow(node_point, node_below, node_cum, node_depth, node_turn, node_p2, n_nodes,
                                n_nodes + n_push)
    top, n_nodes = tether_push_into(node_point, node_below, node_cum, node_depth, node_turn, node_p2, n_nodes, top,
                                    n_push, u, push_p2, push_turn, coords, exact, half)
    return node_point, node_below, node_cum, node_depth, node_turn, node_p2, top, n_nodes


@njit(cache=True)
def tether_grow(node_point, node_below, node_cum, node_depth, node_turn, node_p2, n_nodes, need):
    """The node arrays with room for ``need`` nodes (capacity doubled until it fits), the
    first ``n_nodes`` copied."""
    cap = node_point.shape[0]
    while cap < need:
        cap = 2 * cap
    p2 = np.empty(cap, np.int64)
    b2 = np.empty(cap, np.int64)
    c2 = np.empty(cap)
    d2 = np.empty(cap, np.int64)
    t2 = np.zeros(cap, np.int64)
    q2 = np.zeros((cap, 3), np.int64)
    p2[:n_nodes] = node_point[:n_nodes]
    b2[:n_nodes] = node_below[:n_nodes]
    c2[:n_nodes] = node_cum[:n_nodes]
    d2[:n_nodes] = node_depth[:n_nodes]
    t2[:n_nodes] = node_turn[:n_nodes]
    q2[:n_nodes] = node_p2[:n_nodes]
    return p2, b2, c2, d2, t2, q2


@njit(cache=True, inline="always")
def tether_push_into(node_point, node_below, node_cum, node_depth, node_turn, node_p2, n_nodes, top, n_push, u,
                     push_p2, push_turn, coords, exact, half):
    """:func:`tether_push` into arrays with room for ``n_push`` more nodes
    (:func:`tether_grow`); returns the new top node and the node count."""
    for k in range(n_push):
        m = n_nodes
        if exact:
            node_point[m] = -1
            node_turn[m] = push_turn[k]
            node_p2[m, 0] = push_p2[k, 0]
            node_p2[m, 1] = push_p2[k, 1]
            node_p2[m, 2] = 0
        else:
            node_point[m] = u
            node_turn[m] = 0
            for c in range(coords.shape[1]):
                node_p2[m, c] = 2 * coords[u, c]
        node_below[m] = top
        node_cum[m] = node_cum[top] + tether_piece(node_p2[top, 0], node_p2[top, 1], node_p2[top, 2], node_p2[m, 0],
                                                   node_p2[m, 1], node_p2[m, 2], half)
        node_depth[m] = node_depth[top] + 1
        top = m
        n_nodes += 1
    return top, n_nodes


@njit(cache=True, inline="always")
def _search(nb, step_len, state_cost, rewards, gamma, start, combination, elem_code, elem_w, wsum, w_state, w_path,
            risk_floor, path_hazard, fz, turns_ref, resolution, length_ref, contacts_ref, has_tether, max_length,
            blocked, shape, coords, init_stack, all_labels, bound):
    """The one search of both entry points; with ``has_tether`` each label carries its
    contact-point stack (TetherModel.step and .length on a persistent linked list of
    nodes: :func:`tether_init`, :func:`tether_step`, :func:`tether_push`), and a move whose
    tether's bound would be longer than ``max_length`` is not made (the module docstring;
    in an extruded 3-D world each label also carries the bound's 2-D stack, its top node in
    ``lab_btop``). ``bound`` is ``(bound_i, laid, reserve, padded2, coords2, bound_rows)``, one
    argument: a call of more than 30 arguments is one numba cannot inline.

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
    weighted = combination == WEIGHTED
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
    bound_i, laid, reserve, padded2, coords2, bound_rows = bound
    bmode = bound_i[0] if has_tether else BOUND_EXACT
    extruded = bmode == BOUND_EXTRUDED
    lab_btop = np.zeros(NT if extruded else 1, np.int64)
    cap = max(1024, 2 * (init_stack.shape[0] + bound_rows.shape[0])) if has_tether else 1
    node_point = np.empty(cap, np.int64)
    node_below = np.empty(cap, np.int64)
    node_cum = np.empty(cap)
    node_depth = np.empty(cap, np.int64)
    node_turn = np.zeros(cap, np.int64)
    node_p2 = np.zeros((cap, 3), np.int64)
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
    # the 2-D taut string (tether_sweep) on the padded occupancy; 3-D keeps cell contacts
    exact = has_tether and ndim == 2
    half = 0.5 * resolution
    padded = tether_padded(blocked, shape) if exact else np.ones((1, 1), np.uint8)
    # the push buffer: the 2-D string's, or in 3-D the bound's (the cell rule pushes a vertex)
    cap = 4 * (shape[0] + shape[1]) + 16 if exact else 4 * (padded2.shape[0] + padded2.shape[1]) + 16 if extruded else 1
    push_p2 = np.zeros((cap, 2), np.int64)
    push_turn = np.zeros(cap, np.int64)

    s_id = start * L + D
    acc[s_id] = state_cost[start]
    reward[s_id] = rewards[start]
    tmax0 = 0.0
    cmax0 = np.int64(0)
    if has_tether:
        n_nodes, top0, tmax0, cmax0 = tether_init(init_stack, start, node_point, node_below, node_cum, node_depth,
                                                  node_turn, node_p2, coords, half)
        lab_top[s_id] = top0
        lab_tmax[s_id] = tmax0
        lab_cmax[s_id] = cmax0
        if extruded:
            n_nodes, btop0 = tether_rows_into(bound_rows, n_nodes, node_point, node_below, node_cum, node_depth,
                                              node_turn, node_p2, half)
            lab_btop[s_id] = btop0
    axis = bound_i[1]
    anchor2 = bound_i[2]
    risk[s_id] = _risk(acc[s_id], zero, 0.0, tmax0, cmax0, combination, elem_code, elem_w, wsum, w_state, w_path,
                       risk_floor, path_hazard, fz, turns_ref, resolution, length_ref, max_length, contacts_ref)
    if weighted:
        path_term[s_id] = _r_path(zero, 0.0, tmax0, cmax0, elem_code, elem_w, wsum, turns_ref, resolution, length_ref,
                                  max_length, contacts_ref, combination, fz)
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
            new_top = 0
            n_push = 0
            new_btop = 0
            n_bpush = 0
            if has_tether:
                (new_top, n_push, tlen, cnew, seg_keys, seg_vals, seg_count, tri_keys, tri_vals,
                 tri_count) = tether_step(lab_top[lid], u, v, node_point, node_below, node_cum, node_depth,
                                          node_turn, node_p2, seg_keys, seg_vals, seg_count, tri_keys, tri_vals,
                                          tri_count, blocked, shape, strides, coords, padded, push_p2, push_turn,
                                          exact, half)
                bound = tlen
                if bmode != BOUND_EXACT:  # TetherModel.bound_length, then home_bound
                    bound = laid + nlength * resolution
                    if extruded:
                        new_btop, n_bpush, flat, _ = tether_plane_step(
                            padded2, node_p2, node_turn, node_below, node_cum, node_depth, lab_btop[lid],
                            2 * coords2[u, 0], 2 * coords2[u, 1], 2 * coords2[v, 0], 2 * coords2[v, 1], push_p2,
                            push_turn, half)
                        bound = min(bound, bound_lift(flat, 2 * coords[v, axis], anchor2, half))
                    else:  # the way home: back along the path, then the reserve
                        bound = bound + (reserve + nlength * resolution)
                if bound > max_length + 1e-9:
                    continue
                ntmax = max(lab_tmax[lid], tlen)
                ncmax = max(lab_cmax[lid], cnew)
            rp = 0.0
            if weighted:
                rp = _r_path(nturns, nlength, ntmax, ncmax, elem_code, elem_w, wsum, turns_ref, resolution,
                             length_ref, max_length, contacts_ref, combination, fz)
                nr = w_state * nacc + w_path * rp + risk_floor
            else:
                nr = _risk(nacc, nturns, nlength, ntmax, ncmax, combination, elem_code, elem_w, wsum, w_state, w_path,
                           risk_floor, path_hazard, fz, turns_ref, resolution, length_ref, max_length, contacts_ref)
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
                if n_push > 0:  # tether_push's halves (see there)
                    if n_nodes + n_push > node_point.shape[0]:
                        (node_point, node_below, node_cum, node_depth, node_turn,
                         node_p2) = tether_grow(node_point, node_below, node_cum, node_depth, node_turn, node_p2,
                                                n_nodes, n_nodes + n_push)
                    new_top, n_nodes = tether_push_into(node_point, node_below, node_cum, node_depth, node_turn,
                                                        node_p2, n_nodes, new_top, n_push, u, push_p2, push_turn,
                                                        coords, exact, half)
                lab_top[tid] = new_top
                lab_tmax[tid] = ntmax
                lab_cmax[tid] = ncmax
                if extruded:
                    if n_bpush > 0:  # the bound's corners, as the 2-D string's
                        if n_nodes + n_bpush > node_point.shape[0]:
                            (node_point, node_below, node_cum, node_depth, node_turn,
                             node_p2) = tether_grow(node_point, node_below, node_cum, node_depth, node_turn, node_p2,
                                                    n_nodes, n_nodes + n_bpush)
                        new_btop, n_nodes = tether_push_into(node_point, node_below, node_cum, node_depth, node_turn,
                                                             node_p2, n_nodes, new_btop, n_bpush, u, push_p2,
                                                             push_turn, coords2, True, half)
                    lab_btop[tid] = new_btop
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
