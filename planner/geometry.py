"""Exact segment and triangle tests against grid cells.

A cell ``c`` is the closed box ``[c - 0.5, c + 0.5]`` in cell units (its centre at the
integer coordinates ``c``). A segment or triangle *touches* a cell when it meets that
closed box, so grazing a corner counts. Endpoints are cell centres (integers), which
makes every test exact: crossing parameters are rationals and are compared as
integers, never as rounded floats.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

__all__ = ["segment_cells", "triangle_cells"]


def segment_cells(a, b) -> np.ndarray:
    """Every cell whose closed box the segment between centres ``a`` and ``b`` meets.

    Parameters
    ----------
    a, b : sequence of int
        Cell indices (2-D or 3-D) of the two endpoints.

    Returns
    -------
    ndarray of int, shape (n, ndim)
        The touched cells, without duplicates, in no particular order.

    Notes
    -----
    Along axis ``x`` the segment crosses the cell faces at parameters
    ``t = (h + 1/2) / |b_x - a_x|`` for ``h = 0 .. |b_x - a_x| - 1``. Scaled by the common
    denominator ``L`` these are integers, so crossings of two axes at the same point (the
    segment passing exactly through an edge or corner) are detected exactly; there every
    cell sharing that edge or corner is touched. Between crossings the segment stays in
    one cell, found from the midpoint.
    """
    a = np.asarray(a, dtype=np.int64)
    b = np.asarray(b, dtype=np.int64)
    d = b - a
    steps = np.abs(d)
    if not steps.any():
        return a[None, :].copy()
    L = 1
    for s in steps[steps > 0]:
        L = L * int(2 * s) // math.gcd(L, int(2 * s))
    crossing_axes: dict[int, list[int]] = {}
    for axis in np.nonzero(steps)[0]:
        s = int(steps[axis])
        for h in range(s):
            t = (2 * h + 1) * L // (2 * s)
            crossing_axes.setdefault(t, []).append(int(axis))
    times = sorted(crossing_axes)
    cells = set()
    bounds = [0, *times, L]
    for t0, t1 in zip(bounds[:-1], bounds[1:]):
        mid = (t0 + t1) / (2 * L)
        cells.add(tuple(int(v) for v in np.floor(a + d * mid + 0.5)))
    for t, axes in crossing_axes.items():
        if len(axes) < 2:
            continue
        point = a + d * (t / L)
        choices = []
        for axis in range(len(a)):
            if axis in axes:
                lo = int(math.floor(point[axis]))
                choices.append((lo, lo + 1))
            else:
                choices.append((int(math.floor(point[axis] + 0.5)),))
        cells.update(itertools.product(*choices))
    return np.array(sorted(cells), dtype=np.int64)


def _interval_overlap(p_lo, p_hi, q_lo, q_hi):
    # closed intervals overlap (touching counts)
    return (p_lo <= q_hi) & (q_lo <= p_hi)


def triangle_cells(a, b, c) -> np.ndarray:
    """Every cell whose closed box meets the closed triangle ``a, b, c`` (cell centres).

    2-D: the separating-axis test with the two grid axes and the three edge normals.
    3-D: the separating-axis test with 13 axes: the three grid axes, the triangle's
    normal, and the nine cross products of an edge with a grid axis. The last nine are
    the edge normals of the triangle's projections on the three axis planes, so the 3-D
    test is "all three axis-plane projections overlap, and the box straddles the
    triangle's plane". Degenerate (collinear) triangles work: zero axes are skipped.

    Returns
    -------
    ndarray of int, shape (n, ndim)
    """
    tri = np.array([a, b, c], dtype=np.float64)
    ndim = tri.shape[1]
    lo = tri.min(axis=0).astype(np.int64)
    hi = tri.max(axis=0).astype(np.int64)
    # A box centred on an integer c meets [lo, hi] exactly when lo <= c <= hi.
    ranges = [np.arange(lo[k], hi[k] + 1) for k in range(ndim)]
    cand = np.stack(np.meshgrid(*ranges, indexing="ij"), axis=-1).reshape(-1, ndim)
    centres = cand.astype(np.float64)
    keep = np.ones(len(cand), dtype=bool)
    edges = [tri[1] - tri[0], tri[2] - tri[1], tri[0] - tri[2]]
    axes = []
    if ndim == 2:
        axes = [np.array([-e[1], e[0]]) for e in edges]
    else:
        axes.append(np.cross(edges[0], edges[1]))
        for e in edges:
            for k in range(3):
                unit = np.zeros(3)
                unit[k] = 1.0
                axes.append(np.cross(e, unit))
    for n in axes:
        if not np.any(n):
            continue
        proj = tri @ n
        t_lo, t_hi = proj.min(), proj.max()
        c = centres @ n
        r = 0.5 * np.abs(n).sum()
        # Exact for integer inputs: every quantity is a small multiple of 0.5.
        keep &= _interval_overlap(c - r, c + r, t_lo, t_hi)
    return cand[keep]
