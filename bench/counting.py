"""A compiled counter of simple paths, for the benchmark's "paths bruteforce would
evaluate" column and its paths-per-second case.

It counts what :func:`planner.bruteforce.count_simple_paths` counts (every simple path
from the start with at least one edge, tether ignored), by the same depth-first search
on the neighbour table, in numba.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["count_simple_paths_fast"]


@njit(cache=True)
def _count(nb, start, limit):
    n, D = nb.shape
    on_path = np.zeros(n, np.bool_)
    on_path[start] = True
    path = np.empty(n + 1, np.int64)
    next_dir = np.empty(n + 1, np.int64)
    path[0] = start
    next_dir[0] = 0
    depth = 0
    count = 0
    while depth >= 0:
        v = path[depth]
        d = next_dir[depth]
        if d >= D:
            on_path[v] = False
            depth -= 1
            continue
        next_dir[depth] = d + 1
        w = nb[v, d]
        if w < 0 or on_path[w]:
            continue
        count += 1
        if count >= limit:
            return count, False
        on_path[w] = True
        depth += 1
        path[depth] = w
        next_dir[depth] = 0
    return count, True


def count_simple_paths_fast(problem, limit: int = 2**62) -> tuple[int, bool]:
    """Simple paths from the problem's start (at least one edge; tether ignored).

    Returns
    -------
    count : int
        The number of paths, or ``limit`` when counting stopped there.
    complete : bool
        False when the count reached ``limit`` (the true number is at least ``count``).
    """
    nb = np.ascontiguousarray(problem.neighbours, dtype=np.int64)
    count, complete = _count(nb, int(problem.start), int(limit))
    return int(count), bool(complete)
