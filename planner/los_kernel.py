"""The compiled line-of-sight kernel of :func:`planner.reward.line_of_sight`, in a module
of its own so that importing :mod:`planner.reward` does not import numba."""

from __future__ import annotations

import numpy as np

from .jit import njit

__all__ = ["los_kernel"]


@njit(cache=True, nogil=True)
def los_kernel(blocked_flat, shape, strides, cells, target, target_cell, n, out):  # pragma: no cover (compiled)
    ndim = len(shape)
    step = 1.0 / (n - 1)  # sample k is at k * step, the last at 1: numpy.linspace(0, 1, n) exactly
    for i in range(cells.shape[0]):
        ok = True
        for k in range(n):
            tk = 1.0 if k == n - 1 else k * step
            own = True
            outside = False
            flat = 0
            for a in range(ndim):
                c = cells[i, a]
                # the cell as a float: an int64 would overflow for a target far away
                x = np.floor(c + (target[a] - c) * tk + 0.5)
                if x != target_cell[a]:
                    own = False
                if x < 0.0 or x >= shape[a]:
                    outside = True
                else:
                    flat += np.int64(x) * strides[a]
            if own:
                continue
            if outside or blocked_flat[flat]:
                ok = False
                break
        out[i] = ok
