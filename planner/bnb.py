"""Exact planning by branch and bound: depth-first over simple paths, pruning every
branch whose utility bound cannot beat the incumbent.

The bound, for a partial path with discounted reward R and evaluator label ``lab``,
over every extension by k >= 0 more steps (k = 0 is the path itself):

* reward <= gamma^k * R + sum_{j<k} gamma^j * q_j, with q_0 >= q_1 >= ... the largest
  rewards of vertices not on the path: the best the k new vertices can give, the
  largest collected last (it is discounted least);
* risk >= the risk of the current path with the state term raised by the k smallest
  state risks of vertices off the path (each step spends at least one cell in its new
  vertex) and the length term by k cells; turns and tether terms keep their current
  level, which is a lower bound because they never decrease. That holds for both
  combination strategies, since each is monotone in every term. A path element that is
  not one of the built-ins keeps its current level too (the risk-element contract is
  that levels never decrease).

The utility bound is the maximum over k of the ratio. Only vertices that the current
end can still reach without crossing the path count as "off the path"; that set is
recomputed per node by a flood fill on the neighbour table.

Anytime: with ``time_limit`` (seconds), ``node_limit`` or a ``stop`` event the search
returns its incumbent, the proven upper bound over everything not yet explored, and the
relative optimality gap ``(upper_bound - utility) / upper_bound`` (0 when proven).
"""

from __future__ import annotations

import math
import time

import numpy as np

from .base import Planner, Problem

__all__ = ["BranchAndBound"]


class _Bounder:
    """Precomputed arrays for the utility bound of one problem."""

    def __init__(self, problem: Problem):
        # scipy.signal takes a third of a second to import; ``import planner`` (which
        # registers this planner) should not pay it, so it is imported at first use.
        from scipy.signal import lfilter

        self._lfilter = lfilter
        model = problem.risk_model
        self.model = model
        self.gamma = problem.gamma
        self.rewards = problem.rewards
        n = len(self.rewards)
        self.order_reward = np.argsort(-self.rewards, kind="stable")
        self.rewards_desc = self.rewards[self.order_reward]
        self.state_flat = model.state_risk_flat
        self.weighted = model.combination == "weighted"
        # per-vertex increment that a step into it adds at least (|a| >= 1)
        self.state_inc = self.state_flat if self.weighted else -model.log_survival_flat
        self.order_state = np.argsort(self.state_inc, kind="stable")
        self.state_asc = self.state_inc[self.order_state]
        self.gamma_pow = self.gamma ** np.arange(n + 1, dtype=np.float64)
        names = [e.name for e in model.path_elements]
        self.length_index = names.index("length") if "length" in names else -1
        p = model.params
        self.params = p
        self.res = model.resolution
        self.weights = np.array(model.path_weights, dtype=np.float64)
        self.wsum = model.path_weight_sum
        self.nb = problem.neighbours

    def reachable(self, v: int, on_path: np.ndarray) -> np.ndarray:
        """Steps from ``v`` to every vertex reachable without touching the path (-1 where
        unreachable, and at ``v`` itself), by breadth-first flood fill."""
        seen = on_path.copy()
        frontier = np.array([v])
        steps = np.full(len(on_path), -1, dtype=np.int64)
        nb = self.nb
        level = 0
        while len(frontier):
            level += 1
            nxt = nb[frontier].ravel()
            nxt = nxt[nxt >= 0]
            nxt = np.unique(nxt[~seen[nxt]])
            if len(nxt) == 0:
                break
            seen[nxt] = True
            steps[nxt] = level
            frontier = nxt
        return steps

    def bound(self, lab, reward: float, steps: np.ndarray) -> float:
        """Upper bound on the utility of the path ending in ``lab`` and every extension
        of it into the vertices ``steps`` marks reachable (see :meth:`reachable`)."""
        m = self.model
        available = steps > 0
        q = self.rewards_desc[available[self.order_reward]]
        K = len(q)
        k = np.arange(K + 1)
        gp = self.gamma_pow[: K + 1]
        best_sum = np.concatenate(([0.0], np.cumsum(gp[:K] * q)))
        # The vertex collected j steps before the end of a k-step extension is at most
        # k - j steps away: its reward is at most M(k - j), the best within that reach.
        # Each position's bound holds on its own, so their discounted sum bounds too.
        by_level = np.zeros(K + 1)
        np.maximum.at(by_level, np.minimum(steps[available], K), self.rewards[available])
        within = np.maximum.accumulate(by_level)  # M(d), d = 0..K
        # near_sum[k] = sum_{j<k} gamma^j M(k - j) = sum_{i=1..k} gamma^(k-i) M(i)
        near_sum = np.concatenate(([0.0], self._lfilter([1.0], [1.0, -self.gamma], within[1:])))
        reward_ub = gp * reward + np.minimum(best_sum, near_sum)
        inc = self.state_asc[available[self.order_state]]
        inc_sum = np.concatenate(([0.0], np.cumsum(inc)))
        levels = np.array(m.path_levels(lab), dtype=np.float64)
        p = self.params
        if self.length_index >= 0:
            length_cells = lab.elements[self.length_index]
            len_level = np.minimum(1.0, (length_cells + k) * self.res / p.length_ref)
        if self.weighted:
            base = levels @ self.weights if self.wsum > 0 else 0.0
            if self.length_index >= 0 and self.wsum > 0:
                w = self.weights[self.length_index]
                r_path = (base - w * levels[self.length_index] + w * len_level) / self.wsum
            else:
                r_path = base / self.wsum if self.wsum > 0 else 0.0
            risk_lb = p.w_state * (lab.state_acc + inc_sum) + p.w_path * r_path + p.risk_floor
        else:
            shares = self.weights / self.wsum if self.wsum > 0 else self.weights * 0
            factors = 1.0 - p.path_hazard * shares * levels
            survival_path = np.prod(factors)
            if self.length_index >= 0:
                j = self.length_index
                others = np.prod(np.delete(factors, j))
                survival_path = others * (1.0 - p.path_hazard * shares[j] * len_level)
            survival = (1.0 - p.risk_floor) * np.exp(lab.state_acc - inc_sum) * survival_path
            risk_lb = 1.0 - survival
        return float(np.max(reward_ub / risk_lb))


    def may_beat(self, lab, reward: float, steps: np.ndarray, target: float) -> bool:
        """Whether some extension of the path ending in ``lab`` could reach utility above
        ``target`` (weighted combination; always True otherwise).

        Utility > target means reward - target * risk > 0. Over k more steps that is at
        most ``gamma^k R - target * risk_lb_k(without state increments)`` plus, for each
        position j from the end, the best ``gamma^j q(w) - target * w_state * r_state(w)``
        over reachable w: each cell's reward is paired with its own risk, unlike the
        ratio bound, which pairs the best rewards with the least risks of other cells.
        """
        if not self.weighted:
            return True
        available = steps > 0
        q = self.rewards[available]
        if len(q) == 0:
            return True
        K = len(q)
        p = self.params
        c = target * p.w_state * self.state_flat[available]
        gp = self.gamma_pow[:K]
        best = np.max(gp[:, None] * q[None, :] - c[None, :], axis=1)  # position j = 0..K-1
        gain = np.concatenate(([0.0], np.cumsum(best)))
        k = np.arange(K + 1)
        levels = np.array(self.model.path_levels(lab), dtype=np.float64)
        if self.wsum > 0:
            base = levels @ self.weights
            if self.length_index >= 0:
                w = self.weights[self.length_index]
                len_level = np.minimum(1.0, (lab.elements[self.length_index] + k) * self.res / p.length_ref)
                r_path = (base - w * levels[self.length_index] + w * len_level) / self.wsum
            else:
                r_path = base / self.wsum
        else:
            r_path = 0.0
        fixed_risk = p.w_state * lab.state_acc + p.w_path * r_path + p.risk_floor
        margin = self.gamma_pow[: K + 1] * reward - target * fixed_risk + gain
        return bool(np.max(margin) > -1e-9 * max(1.0, target * float(np.max(fixed_risk))))


class BranchAndBound(Planner):
    """Exact maximum-utility path by branch and bound (see the module docstring).

    Options
    -------
    time_limit : float or None
        Seconds before returning the incumbent.
    node_limit : int or None
        Nodes expanded before returning the incumbent.
    seed : str or None
        Planner whose plan seeds the incumbent (default ``"approx"``; None for the unit path).
    progress : callable or None
        Called with a dict (nodes, pruned, utility, upper_bound, gap, elapsed) about every
        ``progress_every`` seconds.
    stop : object with ``is_set()`` or None
        When set, the search stops and returns the incumbent (Ctrl-C in the CLI).
    """

    name = "exact"
    summary = "exact branch and bound over simple paths, seeded with approx, anytime"
    options = {"time_limit": None, "node_limit": None, "seed": "approx", "progress": None,
               "progress_every": 0.5, "stop": None}

    def solve(self, problem: Problem):
        """The depth-first branch and bound (docs/planners.md, "exact").

        One loop on purpose: the search state (the stack of labels, the incumbent, the
        counters) lives in locals of this frame, which is what keeps a Python search at
        about a millisecond a node; the bound itself is :class:`_Bounder`."""
        from .base import get_planner

        t0 = time.perf_counter()
        cfg = self.config
        model = problem.risk_model
        nb = problem.neighbours
        rewards = problem.rewards
        gamma = problem.gamma
        start = problem.start
        n, D = nb.shape
        bounder = _Bounder(problem)

        root = model.start(start)
        best_u = float(rewards[start]) / model.risk(root)
        best_path = [start]
        seed_stats = {}
        if cfg["seed"]:
            seed_plan = get_planner(cfg["seed"]).solve(problem)
            seed_stats = {"seed": cfg["seed"], "seed_utility": seed_plan.utility}
            if seed_plan.utility > best_u:
                best_u = seed_plan.utility
                best_path = [problem.grid.index(c) for c in seed_plan.cells]

        on_path = np.zeros(n, dtype=bool)
        on_path[start] = True
        path = [start]
        nodes = pruned = 0
        stopped = None
        deadline = t0 + cfg["time_limit"] if cfg["time_limit"] is not None else math.inf
        node_limit = cfg["node_limit"] if cfg["node_limit"] is not None else math.inf
        stop = cfg["stop"]
        progress = cfg["progress"]
        next_report = t0 + cfg["progress_every"]

        def children(lab, reward):
            """Feasible children, best bound first, with their bounds; updates the incumbent."""
            nonlocal best_u, best_path, pruned
            out = []
            v = lab.vertex
            for d in range(D):
                w = int(nb[v, d])
                if w < 0 or on_path[w]:
                    continue
                child = model.extend(lab, w, d)
                if child is None:
                    continue
                r = gamma * reward + float(rewards[w])
                u = r / model.risk(child)
                if u > best_u:
                    best_u = u
                    best_path = path + [w]
                on_path[w] = True
                available = bounder.reachable(w, on_path)
                on_path[w] = False
                ub = bounder.bound(child, r, available)
                if ub * (1 + 1e-9) <= best_u or not bounder.may_beat(child, r, available, best_u):
                    pruned += 1
                    continue
                out.append((ub, d, child, r))
            out.sort(key=lambda c: (-c[0], c[1]))
            return out

        root_available = bounder.reachable(start, on_path)
        root_ub = bounder.bound(root, float(rewards[start]), root_available)
        # Each frame: list of pending children (ub, d, label, reward), next index.
        frames = [[children(root, float(rewards[start])), 0]]
        nodes = 1
        while frames:
            frame = frames[-1]
            kids, i = frame
            if i >= len(kids):
                frames.pop()
                if len(path) > 1:
                    on_path[path.pop()] = False
                continue
            frame[1] = i + 1
            ub, d, lab, reward = kids[i]
            if ub * (1 + 1e-9) <= best_u:  # the incumbent improved since this child was made
                pruned += 1
                continue
            now = time.perf_counter() if (nodes & 63) == 0 else 0.0
            if now:
                if now >= deadline:
                    stopped = "time_limit"
                elif stop is not None and stop.is_set():
                    stopped = "interrupted"
                elif progress is not None and now >= next_report:
                    next_report = now + cfg["progress_every"]
                    upper = max(best_u, _pending_bound(frames))
                    progress(dict(nodes=nodes, pruned=pruned, utility=best_u, upper_bound=upper,
                                  gap=_gap(best_u, upper), elapsed=now - t0))
            if nodes >= node_limit:
                stopped = "node_limit"
            if stopped:
                frame[1] = i  # this child is still pending
                break
            w = lab.vertex
            path.append(w)
            on_path[w] = True
            nodes += 1
            frames.append([children(lab, reward), 0])

        upper = best_u if not stopped else max(best_u, _pending_bound(frames))
        stats = {
            "nodes": nodes,
            "pruned": pruned,
            "upper_bound": upper,
            "root_bound": root_ub,
            "gap": _gap(best_u, upper),
            "proven": stopped is None,
            "stopped": stopped,
            "time_s": time.perf_counter() - t0,
            **seed_stats,
        }
        return problem.plan_from_vertices(best_path, self.name, stats)


def _pending_bound(frames) -> float:
    best = 0.0
    for kids, i in frames:
        for ub, *_ in kids[i:]:
            best = max(best, ub)
    return best


def _gap(utility: float, upper: float) -> float:
    if upper <= 0 or upper <= utility:
        return 0.0
    return (upper - utility) / upper
