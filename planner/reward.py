"""Viewpoint quality from a point of interest, and the discounted path reward.

Quality of a free cell as a viewpoint on the POI (all lengths in metres):

* 0 without line of sight from the cell's centre to the POI;
* otherwise ``f_dist(d) * f_angle(theta)``, where ``d`` is the distance to the POI,
  ``f_dist`` is 1 inside the preferred band ``[near, far]`` and falls linearly to 0
  over ``falloff`` outside it, and ``f_angle`` interpolates the angle table at
  ``theta``, the horizontal angle between the POI's ``facing`` and the direction from
  the POI to the cell (1 when there is no facing). The default table prefers side
  views (90 degrees): they give the operator the depth perception that the ground
  robot's own forward camera lacks.
"""

from __future__ import annotations

import numpy as np

__all__ = ["poi_rewards", "line_of_sight", "discounted_reward"]


def line_of_sight(blocked: np.ndarray, target, samples_per_cell: int = 4) -> np.ndarray:
    """For every cell, whether the segment from its centre to ``target`` (continuous
    cell coordinates) crosses no blocked cell other than the target's own.

    The segment is sampled at ``n`` evenly spaced points (those of
    ``numpy.linspace(0, 1, n)``), ``n`` being ``samples_per_cell`` per cell of the longest
    such segment (a soft test: reward is a preference, not a safety check; the tether
    uses the exact test in :mod:`planner.geometry`). Cells outside the grid count as
    blocked. Compiled (:mod:`planner.los_kernel`; each ray stops at its first blocked
    sample), except for a small grid in a process that has not loaded the kernel yet:
    there numpy does the same arithmetic on every sample at once, in less time than
    numba's first use takes (~0.5 s); the two give the same answer (tests/planner).

    Memory and time are bounded by the grid whatever the target: the samples are made
    one at a time, not stored, and a ray stops at its first sample outside the grid
    (outside is blocked), so a target far away costs what one at the grid's border does.
    """
    shape = np.array(blocked.shape, dtype=np.int64)
    ndim = blocked.ndim
    target = np.asarray(target, dtype=np.float64)[:ndim]
    cells = np.argwhere(~blocked)
    visible = np.zeros(blocked.shape, dtype=bool)
    if len(cells) == 0 or not np.all(np.isfinite(target)):
        return visible  # no target cell to see (nothing is visible from nowhere)
    span = float(np.abs(cells - target).max(initial=0.0))
    # past 2**60 samples (a target 2.9e17 cells away) the count is capped: no ray gets that far
    n = max(2, int(min(np.ceil(span * samples_per_cell) + 1, _MAX_SAMPLES)))
    target_cell = np.floor(target + 0.5)
    strides = np.array([int(np.prod(blocked.shape[k + 1 :])) for k in range(ndim)], dtype=np.int64)
    if len(cells) * n <= _NUMPY_SAMPLES and not _kernel_loaded():
        out = _los_numpy(blocked, cells.astype(np.float64), target, target_cell, n)
    else:
        from .los_kernel import los_kernel
        from .warmup import ensure

        ensure("line_of_sight")
        out = np.zeros(len(cells), dtype=np.bool_)
        # C-ordered, as the warm-up's (np.argwhere's rows are a transposed, F-ordered array:
        # numba would compile a second copy for that layout)
        los_kernel(np.ascontiguousarray(blocked).ravel(), shape, strides, np.ascontiguousarray(cells, dtype=np.float64),
                   target, target_cell, n, out)
    visible[tuple(cells.T)] = out
    return visible


#: Most samples per ray (a bound on the count only: rays stop where they leave the grid).
_MAX_SAMPLES = float(2**60)

#: Most samples (cells x samples per ray) that :func:`_los_numpy` takes on; beyond, the
#: compiled kernel (its early exit and constant memory win).
_NUMPY_SAMPLES = 200_000


def load_line_of_sight() -> None:
    """Compile (or load from the cache) the line-of-sight kernel into this process, so
    that every later :func:`line_of_sight` uses it (a service's warm-up)."""
    from .los_kernel import los_kernel

    out = np.zeros(1, dtype=np.bool_)
    los_kernel(np.zeros(1, dtype=np.bool_), np.ones(1, dtype=np.int64), np.ones(1, dtype=np.int64),
               np.zeros((1, 1)), np.zeros(1), np.zeros(1), 2, out)


def _kernel_loaded() -> bool:
    """Whether this process has the compiled kernel ready (then it is the faster one)."""
    import sys

    module = sys.modules.get("planner.los_kernel")
    return module is not None and bool(module.los_kernel.signatures)


def _los_numpy(blocked, cells, target, target_cell, n) -> np.ndarray:
    """:func:`planner.los_kernel.los_kernel`'s answer by numpy: the same samples
    (``k / (n - 1)``, the last exactly 1) and the same floating-point operations, for all
    rays at once. Memory ``cells x n x ndim`` floats: only for small grids."""
    shape = np.array(blocked.shape)
    t = np.arange(n, dtype=np.float64) * (1.0 / (n - 1))
    t[-1] = 1.0
    x = np.floor(cells[:, None, :] + (target - cells)[:, None, :] * t[None, :, None] + 0.5)
    own = (x == target_cell).all(axis=2)
    outside = ((x < 0.0) | (x >= shape)).any(axis=2)
    idx = np.clip(x, 0, shape - 1).astype(np.int64)
    hit = blocked[tuple(idx[..., a] for a in range(blocked.ndim))]
    return ~((outside | hit) & ~own).any(axis=1)


def poi_rewards(scene) -> np.ndarray:
    """Viewpoint quality per cell for ``scene.poi`` (see the module docstring)."""
    cfg = scene.reward_config.resolved(scene.resolution)
    res = scene.resolution
    ndim = scene.ndim
    poi = np.asarray(scene.poi.position, dtype=np.float64)
    target = (poi[:ndim] - scene.origin_array) / res
    visible = line_of_sight(scene.blocked, target)
    centres = scene.origin_array + res * np.stack(
        np.meshgrid(*[np.arange(n) for n in scene.shape], indexing="ij"), axis=-1
    )
    offset = centres - poi[:ndim]
    with np.errstate(over="ignore"):  # a POI ~1e154 m away: inf, quality 0 (and invisible anyway)
        dist2 = (offset**2).sum(axis=-1)
        if ndim == 2 and len(poi) == 3:
            dist2 = dist2 + (scene.altitude - poi[2]) ** 2
    d = np.sqrt(dist2)
    outside_band = np.maximum(np.maximum(cfg.near - d, d - cfg.far), 0.0)
    f_dist = np.clip(1.0 - outside_band / cfg.falloff, 0.0, 1.0)
    f_angle = np.ones(scene.shape)
    if scene.poi.facing is not None:
        facing = np.asarray(scene.poi.facing, dtype=np.float64)[:2]
        horiz = offset[..., :2]
        norm = np.linalg.norm(horiz, axis=-1) * np.linalg.norm(facing)
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = np.where(norm > 0, (horiz @ facing) / norm, 1.0)
        theta = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        angles, scores = zip(*cfg.angle_table)
        f_angle = np.interp(theta, angles, scores)
    q = np.where(visible, f_dist * f_angle, 0.0)
    q[scene.blocked] = 0.0
    return q


def discounted_reward(values, gamma: float) -> float:
    """``R_0 = r(s_0)``, ``R_i = gamma * R_{i-1} + r(s_i)``; returns ``R_n``.

    Later cells weigh most: the viewpoint the path ends at counts fully, what was seen
    on the way there counts less the longer ago it was.
    """
    total = 0.0
    for k, v in enumerate(values):
        total = float(v) if k == 0 else gamma * total + float(v)
    return total
