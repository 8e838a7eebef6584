"""The paper's approximate planner: a directional, dynamical Dijkstra (Alg. 2) and
maximum-utility selection (Alg. 3).

Upper stage: one label per (vertex, incoming direction); the start has one label of
its own. Labels are closed in order of risk, as Dijkstra closes vertices. Relaxing a
closed label ``(u, i)`` along move ``d`` to ``v`` evaluates the risk of the *whole*
path to ``(u, i)`` extended by ``v`` ("dynamical") and keeps it in label ``(v, d)``
if lower ("directional": the risk of what follows depends on how ``v`` was reached).
Risk never decreases along a path, so a closed label is final.

Lower stage: for every vertex, the path of its minimum-risk label; the one with the
highest utility wins, the unit path (stay at the start) included. With
``all_labels=True`` every label's path is a candidate, not only each vertex's
minimum-risk one.

Three implementations return the same plans: ``approx`` runs the compiled search of
:mod:`planner.fast` whenever the risk model allows it (every active path element a
built-in; otherwise it falls back to the Python one), ``approx-python`` is the Python
incremental evaluator, ``approx-reference`` the literal backtrack-and-evaluate oracle.
``approx`` with ``expanded_graph=True`` runs the equivalent search on the expanded
(vertex, direction) graph with scipy's Dijkstra, for the cases listed in
:mod:`planner.fast`.

One deviation from the pseudo-code, for correctness: a relaxation into a vertex
already on the label's path is skipped, so every label holds a simple path (the
problem is defined over simple paths; without this, a zero-risk loop can tie and
double-count reward). Ties between equal risks keep the label closed first.
"""

from __future__ import annotations

import heapq
import math
import time

import numpy as np

from .base import Planner, Problem

__all__ = ["Approx", "ApproxPython", "ApproxReference"]


def _lower_stage_labels(order, risk, L, all_labels: bool) -> list[int]:
    """Labels whose paths the lower stage scores, in closing order: every label but the
    start's, or (default) each vertex's minimum-risk label, the first closed on ties."""
    if all_labels:
        return list(order[1:])
    best_at: dict[int, int] = {}
    for lid in order[1:]:
        v = lid // L
        if v not in best_at or risk[lid] < risk[best_at[v]]:
            best_at[v] = lid
    rank = {lid: k for k, lid in enumerate(order)}
    return sorted(best_at.values(), key=rank.__getitem__)


def check_label_budget(problem: Problem, max_labels, name: str) -> None:
    """Refuse a search with more labels than ``max_labels`` (None: no budget) before it
    starts: its time and memory grow with the labels, one per (vertex, incoming move)
    plus the start's, and the compiled search cannot be stopped half way.

    Raises
    ------
    PlanningBudgetExceeded
        Naming the label count and the budget.
    """
    if max_labels is None:
        return
    n, moves = problem.neighbours.shape
    labels = n * (moves + 1)
    if labels > max_labels:
        from .errors import PlanningBudgetExceeded

        raise PlanningBudgetExceeded(f"{name}: the search has {labels} labels ({n} cells x {moves + 1}), over the "
                                     f"planning budget of {max_labels} labels")


def _select(problem: Problem, candidates, name, stats):
    """Lower stage: the maximum-utility (vertex path, reward, risk) among candidates,
    the unit path first (ties keep the earlier candidate)."""
    best = None
    for vertices, reward, risk in candidates:
        u = reward / risk
        if best is None or u > best[0]:
            best = (u, vertices)
    return problem.plan_from_vertices(best[1], name, stats)


class ApproxPython(Planner):
    """Alg. 2 + 3 with the incremental evaluator: each label carries its evaluator
    state, so a relaxation costs one step, not a backtrack and a full evaluation.
    Works with any risk element; the second oracle of the compiled search."""

    name = "approx-python"
    summary = "Alg. 2+3 with the Python incremental evaluator (any risk element)"
    options = {"all_labels": False, "max_labels": None}

    def solve(self, problem: Problem):
        check_label_budget(problem, self.config["max_labels"], self.name)
        t0 = time.perf_counter()
        model = problem.risk_model
        nb = problem.neighbours
        rewards = problem.rewards
        gamma = problem.gamma
        n, D = nb.shape
        start = problem.start
        # label id: v * (D + 1) + d, with d = D for the start's own label
        L = D + 1
        risk = np.full(n * L, math.inf)
        parent = np.full(n * L, -1, dtype=np.int64)
        closed = np.zeros(n * L, dtype=bool)
        closed_at_vertex = np.zeros(n, dtype=bool)
        labels: dict[int, object] = {}
        reward_of: dict[int, float] = {}
        s_id = start * L + D
        labels[s_id] = model.start(start)
        risk[s_id] = model.risk(labels[s_id])
        reward_of[s_id] = float(rewards[start])
        heap = [(risk[s_id], 0, s_id)]
        seq = 1
        order = []
        relaxations = 0
        while heap:
            r, _, lid = heapq.heappop(heap)
            if closed[lid]:
                continue
            closed[lid] = True
            order.append(lid)
            u = lid // L
            closed_at_vertex[u] = True
            lab = labels[lid]
            for d in range(D):
                v = int(nb[u, d])
                if v < 0:
                    continue
                tid = v * L + d
                if closed[tid]:
                    continue
                relaxations += 1
                nxt = model.extend(lab, v, d)
                if nxt is None:
                    continue
                nr = model.risk(nxt)
                if nr < risk[tid] and not (closed_at_vertex[v] and _on_path(parent, lid, v, L)):
                    risk[tid] = nr
                    parent[tid] = lid
                    labels[tid] = nxt
                    reward_of[tid] = gamma * reward_of[lid] + float(rewards[v])
                    heapq.heappush(heap, (nr, seq, tid))
                    seq += 1
        # lower stage
        chosen = _lower_stage_labels(order, risk, L, self.config["all_labels"])

        def candidates():
            yield [start], reward_of[s_id], risk[s_id]
            for lid in chosen:
                yield backtrack(parent, lid, L), reward_of[lid], risk[lid]

        stats = {"labels": len(order), "relaxations": relaxations, "time_s": time.perf_counter() - t0,
                 "all_labels": bool(self.config["all_labels"]), "engine": "python"}
        return _select(problem, candidates(), self.name, stats)


class Approx(ApproxPython):
    """Alg. 2 + 3, compiled when the risk model allows (:func:`planner.fast.fast_path_available`),
    else the Python incremental evaluator; the same plans either way.

    Options: ``all_labels`` (score every label, not only each vertex's minimum-risk one),
    ``expanded_graph`` (search the expanded (vertex, direction) graph with scipy's
    Dijkstra instead; only for the weighted combination without tether, and equal to the
    default search only under the conditions in :mod:`planner.fast`), ``max_labels`` (the
    planning budget: a search with more labels is refused before it starts,
    :func:`check_label_budget`).
    """

    name = "approx"
    summary = "the paper's Alg. 2+3: directional dynamical Dijkstra, then max utility (compiled)"
    options = {"all_labels": False, "expanded_graph": False, "max_labels": None, "engine": "compiled"}

    #: ``engine="auto"``: a search of at most this many labels runs in the Python engine
    #: while its kernel is not compiled yet (a few seconds at most, against 10-20 s of
    #: compiling); the two engines give bitwise the same plan (tests/planner).
    AUTO_PYTHON_LABELS = 5000
    #: ... and one of at most this many while the kernel is compiled but not loaded in
    #: this process: numba's first use costs ~0.5 s (its registries, its BLAS check), more
    #: than the Python engine takes for such a search (~0.2 s for demo-2d's 2304), so a
    #: one-shot ``vantage plan`` of a small scene never pays it. A service loads the kernel
    #: at start (its warm-up), so its searches are compiled.
    AUTO_PYTHON_LABELS_LOADING = 2500

    def solve(self, problem: Problem):
        from . import fast

        check_label_budget(problem, self.config["max_labels"], self.name)
        t0 = time.perf_counter()
        all_labels = bool(self.config["all_labels"])
        engine = self.config["engine"]
        if engine not in ("compiled", "auto", "python"):
            from .errors import PlanningError

            raise PlanningError(f"approx: engine must be 'compiled', 'auto' or 'python', got {engine!r}")
        reason = self.python_first(problem, fast) if engine == "auto" else "asked for" if engine == "python" else None
        if reason:
            plan = ApproxPython(all_labels=all_labels, max_labels=self.config["max_labels"]).solve(problem)
            plan.algorithm = self.name
            plan.stats.update(engine="python", engine_reason=reason)
            return plan
        if self.config["expanded_graph"]:
            vertices, stats = fast.expanded_search(problem, all_labels)
            engine = "expanded-graph"
        elif fast.fast_path_available(problem.risk_model):
            vertices, stats = fast.directional_search(problem, all_labels)
            engine = "compiled"
        else:
            return super().solve(problem)
        stats.update(time_s=time.perf_counter() - t0, all_labels=all_labels, engine=engine)
        return problem.plan_from_vertices(vertices, self.name, stats)

    #: :meth:`python_first`'s reasons.
    COLD = "compiled kernel not built yet (vantage warmup)"
    LOADING = "small search: faster than loading the compiled kernel into this process"

    def python_first(self, problem: Problem, fast=None) -> str | None:
        """Why ``engine="auto"`` runs this problem in the Python engine (:attr:`COLD` or
        :attr:`LOADING`), or None when it runs compiled."""
        import sys

        from .cachedir import kernels_cached

        if fast is None:
            from . import fast

        if self.config["expanded_graph"] or not fast.fast_path_available(problem.risk_model):
            return None
        n, moves = problem.neighbours.shape
        labels = n * (moves + 1)
        if labels > self.AUTO_PYTHON_LABELS:
            return None
        kernel = "_search_tethered" if problem.risk_model.tether_model is not None else "_search_free"
        if not kernels_cached("fast_kernels", kernel):
            return self.COLD
        module = sys.modules.get("planner.fast_kernels")
        loaded = module is not None and bool(getattr(module, kernel).signatures)
        if not loaded and labels <= self.AUTO_PYTHON_LABELS_LOADING:
            return self.LOADING
        return None

def _on_path(parent, lid, v, L) -> bool:
    while lid >= 0:
        if lid // L == v:
            return True
        lid = int(parent[lid])
    return False


def backtrack(parent, lid: int, L: int) -> list[int]:
    """Vertex path of label ``lid`` from its parent pointers (array or dict; -1 ends),
    label ids being ``vertex * L + direction``."""
    out = []
    while lid >= 0:
        out.append(lid // L)
        lid = int(parent[lid])
    return out[::-1]


class ApproxReference(Planner):
    """Alg. 2 + 3 exactly as the paper states them: every relaxation backtracks the
    label's path and evaluates the extended path from scratch. Slow (quadratic); kept as
    the oracle the fast planners are tested against."""

    name = "approx-reference"
    summary = "Alg. 2+3 literally: backtrack and evaluate the whole path at every relaxation (oracle)"
    options = {"all_labels": False}

    def solve(self, problem: Problem):
        from .errors import InfeasiblePath

        t0 = time.perf_counter()
        model = problem.risk_model
        grid = problem.grid
        nb = problem.neighbours
        n, D = nb.shape
        start = problem.start
        L = D + 1
        risk = {start * L + D: model.evaluate([grid.cell(start)]).risk}
        parent = {start * L + D: -1}
        closed = set()
        heap = [(risk[start * L + D], 0, start * L + D)]
        seq = 1
        order = []
        while heap:
            r, _, lid = heapq.heappop(heap)
            if lid in closed:
                continue
            closed.add(lid)
            order.append(lid)
            u = lid // L
            path_u = backtrack(parent, lid, L)
            on_path = set(path_u)
            for d in range(D):
                v = int(nb[u, d])
                if v < 0 or v in on_path:
                    continue
                tid = v * L + d
                if tid in closed:
                    continue
                try:
                    nr = model.evaluate([grid.cell(x) for x in path_u + [v]]).risk
                except InfeasiblePath:
                    continue
                if nr < risk.get(tid, math.inf):
                    risk[tid] = nr
                    parent[tid] = lid
                    heapq.heappush(heap, (nr, seq, tid))
                    seq += 1
        chosen = _lower_stage_labels(order, risk, L, self.config["all_labels"])
        rewards, gamma = problem.rewards, problem.gamma
        from .reward import discounted_reward

        def candidates():
            yield [start], float(rewards[start]), risk[start * L + D]
            for lid in chosen:
                path = backtrack(parent, lid, L)
                yield path, discounted_reward(rewards[path], gamma), risk[lid]

        stats = {"labels": len(order), "time_s": time.perf_counter() - t0,
                 "all_labels": bool(self.config["all_labels"])}
        return _select(problem, candidates(), self.name, stats)
