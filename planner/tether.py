"""The taut-tether model: contact points, tether length, and the update rule.

The tether runs from its anchor through a stack of contact points (cells where it
bends around an obstacle) to the vehicle. After each move of the vehicle the stack is
updated by the rule of the authors' kinked-tether planner:

1. **Unwind**: while there is a contact point above the anchor, pop the top point
   ``top`` if the segment from the point below it (``below``) to the vehicle is
   obstacle-free and no blocked cell touches the triangle ``(below, top, vehicle)``:
   the tether would slide off the obstacle that held it.
2. **Wrap**: if the segment from the (new) top point to the vehicle touches a blocked
   cell, push the vehicle's previous cell as a new contact point.

Segments and triangles are tested exactly against closed cell boxes
(:mod:`planner.geometry`); cells outside the grid count as blocked. Length is the sum
of the straight segments anchor -> contacts -> vehicle, in metres.

This module is shared by the planner's risk elements and by the simulated vehicle, so
the tether the planner predicts is the one the simulator reports.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import segment_cells, triangle_cells

__all__ = ["TetherModel", "TetherReplay"]


@dataclass(frozen=True)
class TetherReplay:
    """The tether stepped along a route (:meth:`TetherModel.replay`).

    Attributes
    ----------
    model : TetherModel
        The model it was replayed on.
    stack : tuple of int
        The contact stack at the route's last cell (flat ids, ``stack[0]`` the anchor).
    lengths : tuple of float
        Taut length at every cell of the route, metres (``lengths[0]`` at the first).
    counts : tuple of int
        Number of contact points at every cell of the route.
    """

    model: TetherModel
    stack: tuple[int, ...]
    lengths: tuple[float, ...]
    counts: tuple[int, ...]

    @property
    def longest(self) -> float:
        """The longest taut length on the way, metres."""
        return max(self.lengths)

    @property
    def contact_cells(self) -> list[tuple[int, ...]]:
        """The contact points at the route's end, anchor side first, as cells."""
        return [self.model.cell(v) for v in self.stack[1:]]


@dataclass(eq=False)
class TetherModel:
    """Tether geometry on one occupancy grid, with cached segment and triangle tests.

    Parameters
    ----------
    blocked : ndarray of bool
        Occupancy, ``True`` where blocked.
    resolution : float
        Metres per cell.
    anchor : tuple of int
        Cell where the tether is fixed (the ground robot or a tie point).
    max_length : float
        Longest the tether may be, metres.

    Stacks are tuples of flat cell ids, ``stack[0]`` being the anchor; the contact
    points are ``stack[1:]``.
    """

    blocked: np.ndarray
    resolution: float
    anchor: tuple
    max_length: float
    _segment_cache: dict = field(default_factory=dict, repr=False)
    _triangle_cache: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        self.shape = self.blocked.shape
        self.anchor_id = self.index(self.anchor)
        strides = np.array([int(np.prod(self.shape[k + 1 :])) for k in range(len(self.shape))])
        self._strides = strides

    @classmethod
    def for_scene(cls, scene, blocked=None) -> TetherModel:
        """The model of ``scene``'s tether (its anchor and maximum length) on ``blocked``
        (default: the scene's own occupancy). ``scene.tether`` must not be None."""
        t = scene.tether
        return cls(scene.blocked if blocked is None else blocked, float(scene.resolution), tuple(t.anchor),
                   float(t.max_length))

    # -- cells -------------------------------------------------------------------
    def index(self, cell) -> int:
        return int(np.ravel_multi_index(tuple(int(c) for c in cell), self.shape))

    def cell(self, vertex: int) -> tuple[int, ...]:
        return tuple(int(c) for c in np.unravel_index(int(vertex), self.shape))

    def _any_blocked(self, cells: np.ndarray) -> bool:
        shape = np.array(self.shape)
        outside = ((cells < 0) | (cells >= shape)).any(axis=1)
        if outside.any():
            return True
        return bool(self.blocked[tuple(cells.T)].any())

    # -- tests ---------------------------------------------------------------------
    def segment_free(self, u: int, v: int) -> bool:
        """Whether the straight segment between the centres of cells ``u`` and ``v``
        (flat ids) touches no blocked cell."""
        key = (u, v) if u <= v else (v, u)
        hit = self._segment_cache.get(key)
        if hit is None:
            hit = not self._any_blocked(segment_cells(self.cell(u), self.cell(v)))
            self._segment_cache[key] = hit
        return hit

    def triangle_free(self, a: int, b: int, c: int) -> bool:
        """Whether no blocked cell touches the closed triangle of three cell centres."""
        key = tuple(sorted((a, b, c)))
        hit = self._triangle_cache.get(key)
        if hit is None:
            hit = not self._any_blocked(triangle_cells(self.cell(a), self.cell(b), self.cell(c)))
            self._triangle_cache[key] = hit
        return hit

    def distance(self, u: int, v: int) -> float:
        """Euclidean distance between two cell centres, metres."""
        du = np.array(np.unravel_index(u, self.shape)) - np.array(np.unravel_index(v, self.shape))
        return float(np.sqrt((du * du).sum())) * self.resolution

    # -- the rule ----------------------------------------------------------------------
    def initial(self, vehicle: int, contacts=()) -> tuple[int, ...]:
        """The stack for a vehicle at ``vehicle`` with known contact points (flat ids).

        Raises
        ------
        ValueError
            When a tether segment of that configuration touches a blocked cell.
        """
        stack = (self.anchor_id, *(int(c) for c in contacts))
        points = (*stack, int(vehicle))
        for u, v in zip(points[:-1], points[1:]):
            if not self.segment_free(u, v):
                raise ValueError(
                    f"tether segment {self.cell(u)} -> {self.cell(v)} passes through a blocked cell"
                )
        return stack

    def step(self, stack: tuple[int, ...], previous: int, vehicle: int) -> tuple[int, ...]:
        """The stack after the vehicle moves from cell ``previous`` to ``vehicle``."""
        while len(stack) >= 2:
            below, top = stack[-2], stack[-1]
            if self.segment_free(below, vehicle) and self.triangle_free(below, top, vehicle):
                stack = stack[:-1]
            else:
                break
        if not self.segment_free(stack[-1], vehicle):
            stack = (*stack, previous)
        return stack

    def length(self, stack: tuple[int, ...], vehicle: int) -> float:
        """Taut tether length in metres: anchor -> contact points -> vehicle."""
        points = (*stack, vehicle)
        return sum(self.distance(u, v) for u, v in zip(points[:-1], points[1:]))

    def contacts(self, stack: tuple[int, ...]) -> int:
        """Number of contact points (the anchor is not one)."""
        return len(stack) - 1

    def replay(self, route, contacts=(), *, flat: bool = False) -> TetherReplay:
        """The tether stepped along ``route`` (cells, in the order the vehicle passes
        them) from the stack :meth:`initial` gives at its first cell with ``contacts``.

        With ``flat``, ``route`` and ``contacts`` are flat cell ids, else cells.

        Raises
        ------
        ValueError
            When the first configuration touches a blocked cell (:meth:`initial`), or the
            route is empty.
        ValueError, IndexError
            When a cell is not one of the model's (outside the grid, wrong dimension).
        """
        ids = [int(v) for v in route] if flat else [self.index(c) for c in route]
        if not ids:
            raise ValueError("a tether replay needs at least one cell")
        given = [int(v) for v in contacts] if flat else [self.index(c) for c in contacts]
        stack = self.initial(ids[0], given)
        lengths, counts = [self.length(stack, ids[0])], [len(stack) - 1]
        for a, b in zip(ids[:-1], ids[1:]):
            stack = self.step(stack, a, b)
            lengths.append(self.length(stack, b))
            counts.append(len(stack) - 1)
        return TetherReplay(self, stack, tuple(lengths), tuple(counts))
