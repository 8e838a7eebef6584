"""The paper's exact algorithm (Alg. 1): evaluate every simple path from the start.

Two fixes to the paper's pseudo-code: the start's own reward is counted (R_0 = r(s_0)),
and backtracking restores the saved reward instead of undoing the update by dividing
by gamma (which fails for gamma = 0 and accumulates rounding).
"""

from __future__ import annotations

import time

from .base import Planner, Problem

__all__ = ["BruteForce", "count_simple_paths"]


class BruteForce(Planner):
    """Every simple path by depth-first search; the maximum utility one wins.

    Ties keep the first path found (depth-first, moves in direction order), the unit
    path first of all.
    """

    name = "bruteforce"
    summary = "the paper's Alg. 1: enumerate every simple path (exact, exponential)"
    options = {"max_paths": None}

    def solve(self, problem: Problem):
        t0 = time.perf_counter()
        model = problem.risk_model
        nb = problem.neighbours
        rewards = problem.rewards
        gamma = problem.gamma
        start = problem.start
        label = model.start(start)
        reward0 = float(rewards[start])
        best_u = reward0 / model.risk(label)
        best_path = [start]
        on_path = bytearray(nb.shape[0])
        on_path[start] = 1
        path = [start]
        # Each frame: (label, reward, next direction to try)
        frames = [(label, reward0, 0)]
        n_paths = 0
        limit = self.config["max_paths"]
        D = nb.shape[1]
        while frames:
            label, reward, d = frames[-1]
            if d >= D:
                frames.pop()
                on_path[path.pop()] = 0
                continue
            frames[-1] = (label, reward, d + 1)
            w = int(nb[label.vertex, d])
            if w < 0 or on_path[w]:
                continue
            nxt = model.extend(label, w, d)
            if nxt is None:  # the tether would be too long: no extension either
                continue
            n_paths += 1
            r = gamma * reward + float(rewards[w])
            u = r / model.risk(nxt)
            if u > best_u:
                best_u = u
                best_path = path + [w]
            if limit is not None and n_paths >= limit:
                break
            path.append(w)
            on_path[w] = 1
            frames.append((nxt, r, 0))
        stats = {
            "paths": n_paths,
            "nodes": n_paths,
            "pruned": 0,
            "gap": 0.0 if limit is None or n_paths < limit else None,
            "proven": limit is None or n_paths < limit,
            "time_s": time.perf_counter() - t0,
        }
        return problem.plan_from_vertices(best_path, self.name, stats)


def count_simple_paths(problem: Problem) -> int:
    """Number of simple paths from the start with at least one edge (tether ignored)."""
    nb = [list(int(w) for w in row if w >= 0) for row in problem.neighbours]
    start = problem.start
    on_path = bytearray(len(nb))
    on_path[start] = 1
    count = 0
    stack = [(start, 0)]
    path = [start]
    while stack:
        v, k = stack[-1]
        row = nb[v]
        if k >= len(row):
            stack.pop()
            on_path[path.pop()] = 0
            continue
        stack[-1] = (v, k + 1)
        w = row[k]
        if on_path[w]:
            continue
        count += 1
        on_path[w] = 1
        path.append(w)
        stack.append((w, 0))
    return count

