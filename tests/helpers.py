"""Independent re-computation of the risk model and random scenes, for the tests.

Nothing here calls the code under test's evaluators: the oracle recomputes every
element from the docs/risk-model.md formulas with its own loops.
"""

from __future__ import annotations

import math

import numpy as np

from bench.scenes import grid_scene


def random_scene(seed: int, shape=(4, 4), connectivity=4, obstacles=0.15, gamma=0.9, tether=None,
                 combination="weighted"):
    """The benchmark's seeded random scene (:func:`bench.scenes.grid_scene`) with the
    tests' defaults: a random start, 0.5 m cells."""
    return grid_scene(shape, connectivity, obstacles=obstacles, seed=seed, gamma=gamma, tether=tether,
                      start="random", resolution=0.5, combination=combination)


def oracle_risk(scene, path):
    """Risk of a path of cells straight from the documented formulas (weighted,
    probabilistic and fuzzy), tether elements from the shared tether model."""
    from planner.tether import TetherModel

    p = scene.risk_params
    res = scene.resolution
    blocked = scene.blocked
    # state risk per cell: proximity and visibility by brute force
    free_cells = [tuple(c) for c in np.argwhere(~blocked)]
    blocked_cells = [tuple(c) for c in np.argwhere(blocked)]

    def proximity(c):
        best = math.inf
        for b in blocked_cells:
            best = min(best, math.dist(c, b))
        # cells outside the grid: nearest is one step beyond each face
        for a, n in enumerate(blocked.shape):
            best = min(best, c[a] + 1, n - c[a])
        d = best * res
        return min(1.0, max(0.0, (p.d_safe - d) / (p.d_safe - p.d_min)))

    import itertools

    dirs = [m for m in itertools.product((-1, 0, 1), repeat=blocked.ndim) if any(m)]

    def visibility(c):
        total = 0.0
        for m in dirs:
            step = res * math.sqrt(sum(x * x for x in m))
            run, k = 0.0, 1
            while True:
                q = tuple(ci + k * mi for ci, mi in zip(c, m))
                if not all(0 <= qi < n for qi, n in zip(q, blocked.shape)) or blocked[q]:
                    break
                run += step
                k += 1
                if run >= p.v_good:
                    break
            total += min(run, p.v_good)
        v = total / len(dirs)
        return min(1.0, max(0.0, (p.v_good - v) / (p.v_good - p.v_poor)))

    del free_cells

    def altitude(c):
        if blocked.ndim == 2:
            h = scene.altitude
        else:  # walk the column down and up to the nearest blocked cell or the grid's face
            down = next((k for k in range(c[2] - 1, -1, -1) if blocked[c[0], c[1], k]), -1)
            up = next((k for k in range(c[2] + 1, blocked.shape[2]) if blocked[c[0], c[1], k]), blocked.shape[2])
            h = min(c[2] - down - 0.5, up - c[2] - 0.5) * res
        return min(1.0, max(0.0, (p.alt_safe - h) / (p.alt_safe - p.alt_min)))

    def r_state(c):
        alt = p.w_alt * altitude(c) if p.w_alt > 0 else 0.0
        return (p.w_prox * proximity(c) + p.w_vis * visibility(c) + alt) / (p.w_prox + p.w_vis + p.w_alt)

    steps = [tuple(b - a for a, b in zip(path[k - 1], path[k])) for k in range(1, len(path))]
    lengths = [math.sqrt(sum(x * x for x in s)) for s in steps]
    turns = sum(1 for k in range(1, len(steps)) if steps[k] != steps[k - 1])
    L = sum(lengths) * res
    fuzzy = p.combination == "fuzzy"

    def level(x, ref, lo, hi):
        """The normalisation min(1, x / ref), or with fuzzy the shoulder membership."""
        if fuzzy:
            return 0.0 if x <= lo else 1.0 if x >= hi else (x - lo) / (hi - lo)
        return min(1.0, x / ref)

    elems = {"turns": (level(turns, p.turns_ref, p.fuzzy_turns_lo, p.fuzzy_turns_hi), p.w_turn),
             "length": (level(L, p.length_ref, p.fuzzy_length_lo, p.fuzzy_length_hi), p.w_len)}
    if scene.tether is not None:
        tm = TetherModel(blocked, res, tuple(scene.tether.anchor), scene.tether.max_length)
        ids = [tm.index(c) for c in path]
        stack = tm.initial(ids[0])
        tl, cp = [tm.length(stack, ids[0])], [len(stack) - 1]
        for a, b in zip(ids[:-1], ids[1:]):
            stack = tm.step(stack, a, b)
            tl.append(tm.length(stack, b))
            cp.append(len(stack) - 1)
        if max(_bound_lengths(scene, path, tl, lengths)) > scene.tether.max_length + 1e-9:
            return math.inf
        frac = max(tl) / scene.tether.max_length
        elems["tether_length"] = (level(frac, 1.0, p.fuzzy_tlen_lo, p.fuzzy_tlen_hi) if fuzzy else min(1.0, frac),
                                  p.w_tlen)
        elems["tether_contacts"] = (level(max(cp), p.contacts_ref, p.fuzzy_tcp_lo, p.fuzzy_tcp_hi), p.w_tcp)
    wsum = sum(w for _, w in elems.values())
    if fuzzy:
        S = r_state(path[0]) + sum(r_state(c) * l for c, l in zip(path[1:], lengths))
        return oracle_sugeno(p, S, sum(r * w for r, w in elems.values()) / wsum)
    if p.combination == "weighted":
        S = r_state(path[0]) + sum(r_state(c) * l for c, l in zip(path[1:], lengths))
        r_path = sum(r * w for r, w in elems.values()) / wsum
        return p.w_state * S + p.w_path * r_path + p.risk_floor
    survival = (1 - p.risk_floor) * (1 - p.state_hazard * r_state(path[0]))
    for c, l in zip(path[1:], lengths):
        survival *= (1 - p.state_hazard * r_state(c)) ** l
    for r, w in elems.values():
        survival *= 1 - p.path_hazard * (w / wsum) * r
    return 1 - survival


def _triangles(x, peaks):
    """Ruspini triangular memberships of x in the terms peaking at ``peaks`` (shoulders
    at both ends)."""
    out = []
    for k, c in enumerate(peaks):
        left = peaks[k - 1] if k > 0 else None
        right = peaks[k + 1] if k + 1 < len(peaks) else None
        if x <= c:
            mu = 1.0 if left is None else max(0.0, (x - left) / (c - left))
        else:
            mu = 1.0 if right is None else max(0.0, (right - x) / (right - c))
        out.append(mu)
    return out


def oracle_sugeno(p, S, P):
    """The fuzzy risk as the textbook zero-order Sugeno system: the nine rules' firing
    strengths (product of the input terms' memberships), the weighted average of their
    consequents (docs/risk-model.md's rule table), and beyond the last state term the
    linear extrapolation of the last interval."""
    out = (0.0, p.fuzzy_low, p.fuzzy_medium, p.fuzzy_high, p.fuzzy_very_high)
    peaks_s = (0.0, p.fuzzy_state_mid, p.fuzzy_state_high)
    peaks_p = (0.0, p.fuzzy_path_mid, 1.0)

    def sugeno(s):
        mu, nu = _triangles(s, peaks_s), _triangles(P, peaks_p)
        num = den = 0.0
        for i in range(3):
            for j in range(3):
                w = mu[i] * nu[j]
                num += w * (p.risk_floor + out[i + j])
                den += w
        return num / den

    hi, mid = p.fuzzy_state_high, p.fuzzy_state_mid
    state = S
    if state <= hi:
        return sugeno(state)
    return sugeno(hi) + (state - hi) / (hi - mid) * (sugeno(hi) - sugeno(mid))


def _bound_lengths(scene, path, estimate, lengths):
    """What the tether's maximum is checked against at every cell of ``path`` (the scene
    laid no contacts), from docs/risk-model.md, "3-D: the bound": 2-D, the taut length
    ``estimate``; 3-D, the straight piece from the anchor to the start plus the route
    (``lengths``, cells) and the way home (the route again and ``tether.reserve``), or in
    a world extruded along an axis the 2-D taut string of the projection unfolded over the
    height (at most the straight piece and the route; no way home)."""
    if scene.ndim == 2:
        return estimate
    from planner.tether import TetherModel

    res = scene.resolution
    anchor = tuple(scene.tether.anchor)
    out, route = [], 0.0
    for k in range(len(path)):
        if k:
            route += lengths[k - 1]
        out.append((math.dist(anchor, path[0]) + route) * res)
    b = scene.blocked
    extruded = [axis for axis in (2, 0, 1) if (b.all(axis=axis) == b.any(axis=axis)).all()]
    if not extruded:
        back, route = [], 0.0
        for k in range(len(path)):
            if k:
                route += lengths[k - 1]
            back.append(scene.tether.reserve + route * res)
        return [x + y for x, y in zip(out, back)]
    axis = extruded[0]
    keep = [a for a in range(3) if a != axis]
    plane = TetherModel(b.any(axis=axis), res, tuple(anchor[a] for a in keep), 1e9)
    ids = [plane.index(tuple(c[a] for a in keep)) for c in path]
    stack = plane.initial(ids[0])
    for k, c in enumerate(path):
        if k:
            stack = plane.step(stack, ids[k - 1], ids[k])
        lifted = math.hypot(plane.length(stack, ids[k]), (c[axis] - anchor[axis]) * res)
        out[k] = min(out[k], lifted)
    return out


def oracle_reward(scene, path):
    q = scene.viewpoint_quality
    total = 0.0
    for k, c in enumerate(path):
        total = q[c] if k == 0 else scene.gamma * total + q[c]
    return float(total)


def oracle_utility(scene, path):
    return oracle_reward(scene, path) / oracle_risk(scene, path)


def random_walk(scene, rng, max_len=12):
    """A random simple path of legal moves from the start."""
    grid = scene.grid
    nb = grid.neighbours
    path = [grid.index(scene.start)]
    seen = {path[0]}
    for _ in range(max_len):
        options = [int(w) for w in nb[path[-1]] if w >= 0 and int(w) not in seen]
        if not options:
            break
        w = options[int(rng.integers(len(options)))]
        path.append(w)
        seen.add(w)
    return [grid.cell(v) for v in path]


def oracle_line_of_sight(blocked, target, samples_per_cell=4):
    """The sampled line-of-sight test, vectorised over every cell with numpy: no early
    exit, so it is an independent check of the compiled kernel in planner.reward."""
    shape = np.array(blocked.shape)
    ndim = blocked.ndim
    target = np.asarray(target, dtype=np.float64)[:ndim]
    target_cell = np.floor(target + 0.5).astype(np.int64)
    cells = np.argwhere(~blocked)
    visible = np.zeros(blocked.shape, dtype=bool)
    if len(cells) == 0:
        return visible
    span = float(np.abs(cells - target).max(initial=0.0))
    n = max(2, int(np.ceil(span * samples_per_cell)) + 1)
    t = np.linspace(0.0, 1.0, n)
    c = cells.astype(np.float64)
    pts = c[:, None, :] + (target - c)[:, None, :] * t[None, :, None]
    idx = np.floor(pts + 0.5).astype(np.int64)
    own = (idx == target_cell).all(axis=2)
    outside = ((idx < 0) | (idx >= shape)).any(axis=2)
    hit = blocked[tuple(np.clip(idx, 0, shape - 1)[..., k] for k in range(ndim))]
    visible[tuple(cells.T)] = ~((hit | outside) & ~own).any(axis=1)
    return visible
