"""The 3-D tether model against the oracle (tests/tether_oracle3d.py) on random walks.

``python -m tests.tether3d_compare WORLD SEED WALKS MOVES STEPWISE EVERY [simple] [bound]``:
WORLD ``boxes`` (6 x 6 x 5, 1-4 floating boxes), ``voxel`` (8 x 8 x 6, 15 % blocked),
``pillars`` (8 x 8 x 4, 35 % of the columns blocked over the whole height: extruded along
z) or ``shelves`` (6 x 8 x 6, 30 % of the lines along x blocked over the whole length:
extruded along x); every EVERY-th cell of each walk is compared with the oracle's tether kept
taut (pulled tight after every 1/STEPWISE of a move; 0: the whole laid curve at once), and at
every cell the model's string is checked to stay out of the blocked cells (sampled, 1e-6
inside). ``simple``: walks that never revisit a cell, like the paths the planners score
(they stop when stuck). ``bound``: compare the bound (``TetherReplay.bounds``, what
``tether.max_length`` is checked against) instead of the estimate (``lengths``).
``python -m tests.tether3d_compare plans``: the same along approx's plans (:func:`plans`).

Prints one line of counts: walks, cells compared, cells where the model differs from the
oracle by more than 1e-6 relative, cells and walks where it is *shorter* (the unsafe side:
``tether.max_length`` would pass a tether that is really longer) and the worst such cell,
and the model / oracle length ratio's median, 90th percentile and maximum (and its minimum,
unrounded); then the first finding of each walk (kind, walk, cell[, model, oracle]).

The oracle is the slow part (seconds a walk of 40 moves at STEPWISE 16, more in voxel worlds): set
VANTAGE_ORACLE_CACHE to a file to keep its lengths between runs."""
import os
import pickle
import sys
import time

import numpy as np

from planner.tether import TetherModel
from tests.planner.test_tether_oracle3d import _inside_blocked, _walk
from tests.tether_oracle3d import TautString3D, Undetermined, taut_length_3d, taut_lengths_3d

# oracle lengths by (world, seed, walk, moves, stepwise[, "simple"])
CACHE = {}
REL = 1e-6


def _box_world(rng, shape, boxes):
    """Floating boxes and overhangs: a few random boxes of 1-2 cells a side."""
    b = np.zeros(shape, dtype=bool)
    for _ in range(boxes):
        lo = rng.integers(0, shape)
        size = rng.integers(1, 3, 3)
        b[lo[0] : lo[0] + size[0], lo[1] : lo[1] + size[1], lo[2] : lo[2] + size[2]] = True
    return b


def _extruded_world(rng, shape, density, axis):
    """Every line of cells along ``axis`` all blocked (with probability ``density``) or all free."""
    flat = rng.random(tuple(n for a, n in enumerate(shape) if a != axis)) < density
    return np.repeat(np.expand_dims(flat, axis), shape[axis], axis=axis)


def world(kind, rng):
    """One random world of the kind (the module docstring)."""
    if kind == "boxes":
        return _box_world(rng, (6, 6, 5), int(rng.integers(1, 5)))
    if kind == "pillars":
        return _extruded_world(rng, (8, 8, 4), 0.35, 2)
    if kind == "shelves":
        return _extruded_world(rng, (6, 8, 6), 0.3, 0)
    return rng.random((8, 8, 6)) < 0.15


def free_string(blocked, pts, samples=257):
    for a, b in zip(pts[:-1], pts[1:]):
        for t in np.linspace(0, 1, samples):
            if _inside_blocked(blocked, a + t * (b - a), margin=1e-6):
                return False
    return True


def _oracle_lengths(oracle, cells, key, stepwise):
    if key not in CACHE:
        try:
            CACHE[key] = taut_lengths_3d(oracle, cells, stepwise=stepwise)
        except Undetermined:
            CACHE[key] = None
    return CACHE[key]


def run(kind, seed, cases, moves, stepwise, every, simple=False, bound=False):
    rng = np.random.default_rng(seed)
    stats = dict(walks=0, compared=0, differ_walks=0, differ=0, shorter=0, shorter_walks=0, unfree_walks=0, undet=0)
    ratios = []
    worst = (0.0, None)
    bad = []
    for w in range(cases):
        blocked = world(kind, rng)
        cells = _walk(blocked, rng, moves, revisit=not simple)
        if len(cells) < 3:
            continue
        stats["walks"] += 1
        tm = TetherModel(blocked, 1.0, cells[0], 1e3)
        try:
            r = tm.replay(cells)
        except RuntimeError:
            stats["error"] = stats.get("error", 0) + 1
            bad.append(("error", w))
            continue
        stack = tm.initial(tm.index(cells[0]))
        for k in range(1, len(cells)):
            stack = tm.step(stack, tm.index(cells[k - 1]), tm.index(cells[k]))
            pts = [np.array(p, float) for p in tm.points(stack)] + [np.array(cells[k], float)]
            if not free_string(blocked, pts):
                stats["unfree_walks"] += 1
                bad.append(("unfree", w, k))
                break
        oracle = TautString3D(blocked)
        refs = None
        if stepwise:
            key = (kind, seed, w, moves, stepwise) + (("simple",) if simple else ())
            refs = _oracle_lengths(oracle, cells, key, stepwise)
            if refs is None:
                stats["undet"] += 1
                continue
        dif = short = False
        for k in range(every, len(cells), every):
            if refs is not None:
                ref = refs[k]
            else:
                try:
                    ref, _ = taut_length_3d(oracle, cells[0], cells[1 : k + 1])
                except Undetermined:
                    stats["undet"] += 1
                    continue
            got = r.bounds[k] if bound else r.lengths[k]
            stats["compared"] += 1
            if ref > 0:
                ratios.append(got / ref)
            if abs(got - ref) > REL * ref:
                stats["differ"] += 1
                if not dif:
                    bad.append(("differ", w, k, got, ref))
                dif = True
                if got < ref:
                    stats["shorter"] += 1
                    short = True
                    if (ref - got) / ref > worst[0]:
                        worst = ((ref - got) / ref, (w, k, round(got, 4), round(ref, 4)))
        stats["differ_walks"] += dif
        stats["shorter_walks"] += short
    q = np.quantile(ratios, [0.5, 0.9, 1.0]) if ratios else [float("nan")] * 3
    stats["worst_shorter"] = f"{100 * worst[0]:.0f}% {worst[1]}" if worst[1] else "none"
    stats["ratio_median_p90_max"] = tuple(round(float(v), 3) for v in q)
    stats["ratio_min"] = float(min(ratios)) if ratios else float("nan")
    return stats, bad


def plans(seeds=40):
    """The bound and the estimate against the string kept taut along the planners' paths:
    approx's plan of demo-3d, and of random 7 x 7 x 4 26-connected scenes (20 % blocked,
    0.5 m cells, the tether anchored at the start); returns per set the (bound, estimate) /
    kept-taut ratios at every cell after the first."""
    from mission.scenes import load_scene
    from planner import Problem, get_planner
    from tests.helpers import random_scene

    def ratios(scene):
        plan = get_planner("approx").solve(Problem(scene))
        cells = [tuple(c) for c in plan.cells]
        if len(cells) < 2:
            return []
        kept = taut_lengths_3d(scene.blocked, cells, stepwise=16)
        b, e = plan.tether["length_bound"], plan.tether["length_estimate"]
        res = scene.resolution
        return [(b[k] / (kept[k] * res), e[k] / (kept[k] * res)) for k in range(1, len(cells))]

    out = {"demo-3d": ratios(load_scene("demo-3d")), "random": []}
    for seed in range(seeds):
        try:
            out["random"] += ratios(random_scene(seed, (7, 7, 4), 26, obstacles=0.2, tether=1e3))
        except Undetermined:
            continue
    return out


if __name__ == "__main__":
    if sys.argv[1] == "plans":
        for name, r in plans().items():
            b, e = np.array([x for x, _ in r]), np.array([y for _, y in r])
            print(name, "cells", len(r), "bound / kept taut median p90 max", np.round(np.quantile(b, [0.5, 0.9, 1]), 3),
                  "estimate / kept taut", np.round(np.quantile(e, [0.5, 0.9, 1]), 3), "at the end", round(b[-1], 3),
                  round(e[-1], 3))
        sys.exit(0)
    kind = sys.argv[1]
    seed, cases, moves, stepwise, every = (int(v) for v in sys.argv[2:7])
    t = time.time()
    path = os.environ.get("VANTAGE_ORACLE_CACHE")
    if path and os.path.exists(path):
        with open(path, "rb") as f:
            CACHE.update(pickle.load(f))
    s, bad = run(kind, seed, cases, moves, stepwise, every, simple="simple" in sys.argv[7:],
                 bound="bound" in sys.argv[7:])
    if path:
        with open(path, "wb") as f:
            pickle.dump(CACHE, f)
    print(s, f"{time.time()-t:.0f}s")
    for b in bad[:40]:
        print(b)
