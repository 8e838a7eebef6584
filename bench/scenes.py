"""Seeded random scenes of the benchmark: occupancy grids with random obstacles and
random viewpoint rewards."""

from __future__ import annotations

import numpy as np

from planner import scene_from_dict
from planner.scene import encode_occupancy

__all__ = ["grid_scene"]


def grid_scene(shape, connectivity, *, obstacles=0.1, seed=0, gamma=0.9, tether=None, start="centre",
               resolution=1.0, combination="weighted"):
    """A scene on a grid of ``shape`` cells with a fraction ``obstacles`` of random
    blocked cells and rewards uniform in [0, 1) on 70% of the cells (0 elsewhere).

    Parameters
    ----------
    shape : tuple of int
        Cells per axis (2-D or 3-D).
    connectivity : int
    obstacles : float
        Probability that a cell is blocked.
    seed : int
    gamma : float
    tether : float or None
        Maximum tether length in metres, anchored at the start; None for no tether.
    start : "centre", "random" or tuple of int
        The vehicle's cell: the grid's centre, a random cell, or this cell (made free).
    resolution : float
        Metres per cell.
    combination : str
        "weighted" or "probabilistic".
    """
    rng = np.random.default_rng(seed)
    blocked = rng.random(shape) < obstacles
    if start == "centre":
        cell = tuple(n // 2 for n in shape)
    elif start == "random":
        cell = tuple(int(rng.integers(0, n)) for n in shape)
    else:
        cell = tuple(int(c) for c in start)
    blocked[cell] = False
    rewards = np.round(rng.random(shape) * (rng.random(shape) < 0.7), 3)
    data = {
        "format": "vantage.scene/1", "resolution": resolution, "occupancy": encode_occupancy(blocked),
        "start": list(cell),
        "connectivity": connectivity, "gamma": gamma, "rewards": rewards.tolist(),
        "risk": {"combination": combination},
    }
    if tether is not None:
        data["tether"] = {"max_length": tether}
    return scene_from_dict(data)
