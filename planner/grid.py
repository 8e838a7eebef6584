"""Occupancy grids as graphs: move sets, neighbour tables and cell geometry.

Cells are integer index tuples ``(i, j)`` or ``(i, j, k)``; vertex ids are their
C-order flat indices. Everything here is pure numpy on arrays.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = ["CONNECTIVITIES", "move_set", "Grid"]

#: Allowed connectivity values per number of dimensions.
CONNECTIVITIES = {2: (4, 8), 3: (6, 18, 26)}


def move_set(ndim: int, connectivity: int) -> np.ndarray:
    """The unit moves of a grid, as an ``(n_moves, ndim)`` int array.

    Moves are all non-zero offsets in {-1, 0, 1}^ndim with at most ``m`` non-zero
    components, where m = 1 for 4/6-connectivity, 2 for 8/18 and 3 for 26. The order
    is fixed (lexicographic), so a direction index means the same move everywhere.
    """
    if connectivity not in CONNECTIVITIES.get(ndim, ()):
        raise ValueError(f"connectivity {connectivity} is not valid in {ndim}-D")
    max_nonzero = {4: 1, 8: 2, 6: 1, 18: 2, 26: 3}[connectivity]
    moves = [
        m
        for m in itertools.product((-1, 0, 1), repeat=ndim)
        if 0 < sum(1 for c in m if c) <= max_nonzero
    ]
    return np.array(moves, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class Grid:
    """An occupancy grid with its move set.

    Parameters
    ----------
    blocked : ndarray of bool
        ``True`` where a cell is occupied. Cells outside the array count as blocked.
    connectivity : int
        4 or 8 in 2-D; 6, 18 or 26 in 3-D.
    """

    blocked: np.ndarray
    connectivity: int

    @property
    def shape(self) -> tuple[int, ...]:
        return self.blocked.shape

    @property
    def ndim(self) -> int:
        return self.blocked.ndim

    @property
    def size(self) -> int:
        return self.blocked.size

    @cached_property
    def moves(self) -> np.ndarray:
        """``(D, ndim)`` unit moves; direction index ``d`` is ``moves[d]``."""
        return move_set(self.ndim, self.connectivity)

    @cached_property
    def move_lengths(self) -> np.ndarray:
        """Euclidean length of each move, in cells (1, sqrt 2 or sqrt 3)."""
        return np.sqrt((self.moves**2).sum(axis=1)).astype(np.float64)

    @cached_property
    def free_flat(self) -> np.ndarray:
        return ~self.blocked.ravel()

    def index(self, cell) -> int:
        return int(np.ravel_multi_index(tuple(int(c) for c in cell), self.shape))

    def cell(self, vertex: int) -> tuple[int, ...]:
        return tuple(int(c) for c in np.unravel_index(int(vertex), self.shape))

    def inside(self, cell) -> bool:
        return len(cell) == self.ndim and all(0 <= c < n for c, n in zip(cell, self.shape))

    def is_blocked(self, cell) -> bool:
        """Whether a cell is occupied; cells outside the grid count as blocked."""
        return not self.inside(cell) or bool(self.blocked[tuple(cell)])

    @cached_property
    def neighbours(self) -> np.ndarray:
        """``(size, D)`` table: the vertex reached from each vertex by each move, or -1.

        A move is legal when its target is free and inside the grid and, for a
        diagonal move, every cell it passes between is free too: for move ``m`` from
        ``c``, each ``c + m'`` with ``m'`` a non-zero sub-move of ``m`` (some of m's
        non-zero components kept, the others zeroed) must be free. So a diagonal never
        cuts the corner of a blocked cell. Blocked vertices have no moves.
        """
        shape = self.shape
        pad = np.pad(~self.blocked, 1, constant_values=False)
        flat_ids = np.arange(self.size, dtype=np.int64).reshape(shape)
        table = np.full((self.size, len(self.moves)), -1, dtype=np.int64)
        core = tuple(slice(1, n + 1) for n in shape)
        here_free = pad[core]

        def shifted(offset):
            return pad[tuple(slice(1 + o, n + 1 + o) for o, n in zip(offset, shape))]

        for d, m in enumerate(self.moves):
            ok = here_free.copy()
            nz = [a for a in range(self.ndim) if m[a]]
            for r in range(1, len(nz) + 1):
                for keep in itertools.combinations(nz, r):
                    sub = [m[a] if a in keep else 0 for a in range(self.ndim)]
                    ok &= shifted(sub)
            target = flat_ids + sum(
                int(m[a]) * int(np.prod(shape[a + 1 :])) for a in range(self.ndim)
            )
            table[:, d] = np.where(ok, target, -1).ravel()
        return table

    def move_index(self, step) -> int:
        """Direction index of a unit move, or -1 when it is not in the move set."""
        hits = np.nonzero((self.moves == np.asarray(step)).all(axis=1))[0]
        return int(hits[0]) if len(hits) else -1

    def legal_step(self, a, b) -> bool:
        """Whether moving from cell ``a`` to cell ``b`` is one legal move."""
        if not (self.inside(a) and self.inside(b)) or self.is_blocked(a):
            return False
        d = self.move_index(np.subtract(b, a))
        return d >= 0 and int(self.neighbours[self.index(a), d]) == self.index(b)

    def to_networkx(self, weight: str = "length"):
        """The free-space graph as an undirected ``networkx.Graph`` (nodes are cell tuples,
        edges carry the move length in cells). For export, analysis and test oracles;
        the planners never use it."""
        import networkx as nx

        g = nx.Graph()
        free = np.nonzero(self.free_flat)[0]
        g.add_nodes_from(self.cell(v) for v in free)
        nb = self.neighbours
        for v in free:
            for d in range(nb.shape[1]):
                w = nb[v, d]
                if w > v:
                    g.add_edge(self.cell(v), self.cell(w), **{weight: float(self.move_lengths[d])})
        return g
