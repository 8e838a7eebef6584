"""Exact planning by branch and bound: depth-first over simple paths, pruning every
branch whose utility bound cannot beat the incumbent.

The basic bound (``bound="basic"``), for a partial path with discounted reward R and
evaluator label ``lab``, over every extension by k >= 0 more steps (k = 0 is the path
itself):

* reward <= gamma^k * R + sum_{j<k} gamma^j * q_j, with q_0 >= q_1 >= ... the largest
  rewards of vertices not on the path: the best the k new vertices can give, the
  largest collected last (it is discounted least);
* risk >= the risk of the current path with the state term raised by the k smallest
  state risks of vertices off the path (each step spends at least one cell in its new
  vertex) and the length term by k cells; turns and tether terms keep their current
  level, which is a lower bound because they never decrease. That holds for all three
  combination strategies, since each is monotone in every term (weighted and
  probabilistic by their formulas; fuzzy by the proof in docs/risk-model.md, "fuzzy":
  non-decreasing in S and in every element's level, the levels non-decreasing in the
  measures; its bound raises the measures and applies the membership functions). A
  path element that is not one of the built-ins keeps its current level too (the
  risk-element contract is that levels never decrease).

The utility bound is the maximum over k of the ratio. Only vertices that the current
end can still reach without crossing the path count as "off the path"; that set is
recomputed per node by a flood fill on the neighbour table. Cells farther from the
tether's anchor than its maximum length are never reachable (the taut tether is at least
that straight distance, and a longer tether refuses the move); in 3-D, where the bound on
the tether refuses the move, nor are cells whose shortest route from the start, flown there
and back, is longer than the maximum less the laid polyline and the reserve (unless the
world is extruded, where the bound is the exact length, at least the straight distance, and
no way home is budgeted).

The paired bound (``bound="paired"``, the default) is the basic one made tighter in
five ways, each an upper bound on every extension's utility on its own:

1. **Straight or turning.** When the model counts turns (the built-in ``turns``
   element), an extension either repeats the last move at every step (any one direction
   at the start, where the first move is no turn) or changes direction at least once.
   The straight ones are one path per direction: they are evaluated exactly, with the
   model's own evaluator (stopping where the ray meets the path, an obstacle, the grid's
   edge or the tether's limit: no extension of an infeasible path is feasible). Every
   other extension has at least one more turn, so its risk is bounded with the turn
   term raised by one (both combinations are monotone in it). The bound is the larger
   of the straight paths' best utility and the turning extensions' bound.
2. **Rewards paired with the risk of reaching them.** For each vertex w reachable off
   the path, rho(w) is a lower bound on the risk of every turning extension that visits
   w: the prefix of the extension up to w is a walk from the path's end to w through
   vertices off the path, so it adds at least D(w) to the state integral (D: the
   least-cost such walk, a move into x costing its exact increment inc(x) * |a|, found
   by Dijkstra over the off-path vertices), at least steps(w) cells of
   length (steps: the breadth-first distance) and, as above, one turn; the risk is
   monotone in each and never decreases along the extension. Sort the reachable
   vertices by rho and cut the order into at most 12 consecutive buckets; V_b is the
   union of buckets 0..b and theta_b the least rho in bucket b. A turning extension
   with k new vertices W has its vertex of largest rank in some bucket b, so W is a
   subset of V_b (hence k <= |V_b|), its risk is >= rho of that vertex >= theta_b, and
   the basic argument applied to V_b alone bounds its reward and its risk. So its
   utility is at most max over b and 1 <= k <= |V_b| of
   reward_ub_k(V_b) / max(theta_b, risk_lb_k(V_b)). A far or dangerous reward now
   counts only with the risk that reaching it takes. Every term is at most the basic
   bound's term for the same k (V_b is a subset, the risk only larger), so the paired
   bound is never looser.
3. **The Dinkelbach test, each vertex once** (weighted combination; below). Its gain
   over k positions is also at most the sum of the k largest q(w) - lambda * w_state *
   r_state(w) over distinct vertices (a vertex is collected once, and gamma^j <= 1);
   and its fixed risk takes the extra turn for k >= 1 when the straight extensions
   (evaluated by the same node's bound) do not already beat lambda.
4. **Walks from the end** (weighted, in the Dinkelbach test). The k new cells of an
   extension are a walk w_1..w_k, w_1 a neighbour of the end off the path, each w_i
   entered by a move a_i. Their part of reward - lambda * risk is at most
   sum_i gamma^(k-i) q(w_i) - lambda * w_state * r_state(w_i) * |a_i| (the state term is
   exactly that, the others are in the fixed risk), and the most of that sum over *all*
   walks of k cells from that neighbour (revisits and the path's own cells allowed: a
   relaxation; walks never step straight back, as a simple path never does) is the
   table ``E[k-1, w_1, a_1]`` minus w_1's entering cost, by dynamic programming from the
   walk's end: E[0, y, d] = q(y), E[p, y, d] = gamma^p q(y) + max over moves e != -d,
   y -> y' of E[p-1, y', e] - lambda w_state r_state(y') |e|. The table depends on
   lambda (the incumbent) only, not on the node: it is made again when the incumbent
   improves (layers p < 256, and at most 4e6 cells; past that the term is not used). It
   pairs each reward with the risk of the cells that lead to it, which the other terms
   cannot: a far reward costs the state risk of the way there.
5. **Walks that count their turns and the tether's reach** (weighted, in the Dinkelbach
   test, when the model has the built-in turns or tether length element). Term 4's table
   again, ``F[p, y, d, t]``, split by the number t of turns the walk makes (a turn at a
   cell: the move out is not the move in; t counted up to ``TURN_CAP``, past it as that
   many), the walk's last cell paying ``target * tlen_coef * reach(y)``, reach(y) =
   min(1, |y - anchor| / max_length). An extension's turn level is
   min(1, (T + t') / turns_ref) with t' >= t + [first move turns]: its risk is at least the
   risk with no new turn plus ``turn_coef * (that level - min(1, T / turns_ref))``, the
   walk's turns charged exactly up to the cap and never more than the truth. Its tether
   level is max(L, the level at every new cell) >= reach(last cell), since the taut tether
   is at least the straight distance from its anchor: so its tether term adds at least
   ``tlen_coef * (reach(last) - L)``, which the table charges as ``reach(last)`` and the
   query credits back as ``L`` (max(0, x - L) >= x - L). With the straight extensions
   evaluated (term 1), only walks with at least one turn count. Past the table's layers
   (``TURN_WALK_HORIZON``) a walk of k cells is its last h cells, a walk of the last layer
   from anywhere (turns charged for those only), after k - h cells that pay at least
   nothing and collect at most ``q_max * sum_{j=h}^{k-1} gamma^j``. The test takes, per k,
   the smaller of this margin and terms 3-4's: both are upper bounds. Circling among a few
   cells of high reward, which fooled term 4, costs a turn at nearly every step here.
   The end cost also charges the contacts a cell forces: when the straight segment from
   the anchor to y leaves the free space, the tether at y has a contact (the model's
   stack without contacts is that segment), so the contact level is at least
   min(1, 1 / contacts_ref) there (credited back as the path's own level, as above); and
   reach(y) uses the geodesic distance from the anchor (:mod:`planner.reach`: the
   shortest curve in the free space, which every taut tether is at least as long as),
   which also takes the cells farther than the tether's maximum out of every bound.

Multipliers (term 5): a walk may still circle among a few cells of high reward once its
turns are past turns_ref (the turn level stops growing there). For a search that has not
finished after ``ASPIRE_AFTER`` nodes, :meth:`_Bounder.lagrange` gives each cell y a
multiplier mu(y) >= 0 of the constraint "at most one visit": the table's walks pay mu(y)
at every visit, and the query gives back the sum of mu over the cells the extension may
visit (those ``reachable`` marks). An extension visits each such cell at most once, so
it pays at most what it is given back: its value in the relaxation is at least its own,
for any mu >= 0. The multipliers are subgradient steps at the root against the
incumbent (made once; any are admissible, these are tight near the root); both engines
use the same ones (the compiled engine makes the tables with its kernel, bitwise the same).

Aspiration: a search that has not finished after ``ASPIRE_AFTER`` nodes starts again
with the prune test against a *floor* above the incumbent, ``u * (1 + s)`` for s in
``ASPIRATION_STEPS`` (16 % down to 1 %), and last against the incumbent itself. A
search against floor f that finishes having found a path above f has proven that path
optimal: every branch it cut could not beat the threshold it was cut against, which
was at most the final incumbent. One that finishes without such a path has proven the
optimum <= f (the certified upper bound from then on), and the next, lower floor is
tried. A high floor prunes much more, so the optimum is reached sooner when approx's
plan is a few percent short of it, and the certified gap falls with each floor
(demo-2d: with the optimum as incumbent the proof alone took 3 412 nodes before the
multipliers, while the search from approx's plan did not find the optimum in 50 s; with
both, the whole search is 1 220 nodes).

Anytime: with ``time_limit`` (seconds), ``node_limit`` or a ``stop`` event the search
returns its incumbent, the proven upper bound over everything not yet explored, and the
relative optimality gap ``(upper_bound - utility) / upper_bound`` (0 when proven).

Two engines run this search: ``"python"`` (:meth:`BranchAndBound.solve`'s loop and
:class:`_Bounder`, the readable reference) and ``"compiled"`` (:mod:`planner.bnb_kernels`,
the same operations in the same order: the same plan, bound, node counts and proof,
bitwise; for the models :func:`planner.fast.fast_path_available` accepts). The compiled
search runs in slices of nodes, so the clock, the ``stop`` flag and the progress callback
are looked at between slices (every ~20 ms) rather than at every node.
"""

from __future__ import annotations

import heapq
import math
import time

import numpy as np

from . import fuzzy
from .base import Planner, Problem
from .errors import PlanningError
from .reach import route_reach, tether_reach
from .risk import Length, TetherContacts, TetherLength, Turns

__all__ = ["BranchAndBound", "MONOTONE_COMBINATIONS"]

#: Combinations whose risk is proven monotone in the state integral and in every path
#: element's level (docs/risk-model.md): the property every bound here relies on. A new
#: combination joins only with its proof; until then the planner refuses it.
MONOTONE_COMBINATIONS = ("weighted", "probabilistic", "fuzzy")


class _Bounder:
    """Precomputed arrays for the utility bound of one problem."""

    def __init__(self, problem: Problem, paired: bool = True, buckets: int = 12):
        model = problem.risk_model
        self.model = model
        self.gamma = problem.gamma
        self.rewards = problem.rewards
        n = len(self.rewards)
        self.order_reward = np.argsort(-self.rewards, kind="stable")
        self.rewards_desc = self.rewards[self.order_reward]
        self.state_flat = model.state_risk_flat
        self.weighted = model.combination == "weighted"
        self.fuzzy = model.fuzzy  # the packed rule parameters with the fuzzy combination, else None
        # per-vertex increment that a step into it adds at least (|a| >= 1)
        probabilistic = model.combination == "probabilistic"
        self.state_inc = -model.log_survival_flat if probabilistic else self.state_flat
        self.order_state = np.argsort(self.state_inc, kind="stable")
        self.state_asc = self.state_inc[self.order_state]
        self.gamma_pow = self.gamma ** np.arange(n + 1, dtype=np.float64)
        names = [e.name for e in model.path_elements]
        self.length_index = names.index("length") if "length" in names else -1
        self.turns_index = next((i for i, e in enumerate(model.path_elements) if type(e) is Turns), -1)
        if self.length_index >= 0 and type(model.path_elements[self.length_index]) is not Length:
            self.length_index = -1  # an element of another meaning under the same name: kept at its level
        self.paired = paired
        self._straight = (None, 0.0)
        self._walk = None
        self._adjacency = None  # per vertex: (neighbour, state increment of the move), built at first use
        # paired: every extension but the straight ones turns at least once
        self.turn_step = 1.0 if paired and self.turns_index >= 0 else 0.0
        self.buckets = buckets
        self.move_len = np.asarray(problem.grid.move_lengths, dtype=np.float64)
        # cells no feasible path visits: where every tether's bound is over the maximum, the
        # move there is refused. The tether (2-D: the taut string, which is its own bound; 3-D:
        # the estimate, and the exact length of an extruded world) is at least the geodesic from
        # the anchor (planner.reach, at least the straight distance); the 3-D bound is also at
        # most that exact length or else the laid polyline plus the route, held to the maximum
        # with the way home (the route again and the reserve), at least the shortest route from
        # the start (planner.reach.route_reach). And cells the anchor does not see have at least
        # one contact wherever the vehicle went.
        self.out_of_reach = np.zeros(n, dtype=bool)
        self.reach_level = np.zeros(n)
        self.hidden = np.zeros(n, dtype=bool)
        if model.tether_model is not None:
            tm = model.tether_model
            geodesic, self.hidden = tether_reach(problem.grid.blocked, tm.cell(tm.anchor_id))
            least = geodesic * model.resolution
            max_length = float(model.tether.max_length)
            least_bound = least
            if not tm.exact:
                start = model.start(problem.start).bound
                route = route_reach(problem.neighbours, problem.grid.move_lengths, problem.start)
                bound = start.laid + route * model.resolution
                if tm.bound_kind == "route":  # with the way home (TetherModel.home_bound)
                    least_bound = bound + (start.reserve + route * model.resolution)
                else:
                    least_bound = np.minimum(bound, least)
            self.out_of_reach = least_bound > max_length + 2e-9  # rounding of the sums: 1e-14 m
            self.reach_level = np.minimum(1.0, np.where(np.isfinite(least), least, max_length) / max_length)
        # the move back along each move (a simple path never makes it next)
        self.opposite = np.array([problem.grid.move_index(-m) for m in problem.grid.moves], dtype=np.int64)
        p = model.params
        self.params = p
        self.res = model.resolution
        self.weights = np.array(model.path_weights, dtype=np.float64)
        self.wsum = model.path_weight_sum
        self.nb = problem.neighbours
        # 5. turns and the tether's reach in the walks (weighted): each element's share of the
        # risk per unit of its level, what a walk's last cell forces on the tether (reach_level,
        # hidden), and the turns the table counts (past ``turn_cap`` turns it charges
        # ``turn_cap``: less than the truth, so admissible)
        self.tlen_index = next((i for i, e in enumerate(model.path_elements) if type(e) is TetherLength), -1)
        self.tcp_index = next((i for i, e in enumerate(model.path_elements) if type(e) is TetherContacts), -1)
        share = p.w_path / self.wsum if self.wsum > 0 else 0.0
        self.turn_coef = share * self.weights[self.turns_index] if self.turns_index >= 0 else 0.0
        self.tlen_coef = share * self.weights[self.tlen_index] if self.tlen_index >= 0 else 0.0
        self.tcp_coef = share * self.weights[self.tcp_index] if self.tcp_index >= 0 else 0.0
        # what a walk's last cell y pays per unit of target: the tether's levels it forces
        self.end_cost = (self.tlen_coef * self.reach_level
                         + self.tcp_coef * np.where(self.hidden, min(1.0, 1.0 / p.contacts_ref), 0.0))
        self.turn_cap = min(TURN_CAP, math.ceil(p.turns_ref)) if self.turns_index >= 0 else 0
        self.turn_walk = paired and self.weighted and (self.turns_index >= 0 or self.tlen_index >= 0
                                                       or self.tcp_index >= 0)
        self._turn_walk = None
        # per-cell Lagrange multipliers of "each cell at most once" in that table (0: none;
        # :meth:`lagrange` makes them), and another maker of the table (the compiled one)
        self.mu = np.zeros(n)
        self.table_builder = None

    def reachable(self, v: int, on_path: np.ndarray) -> np.ndarray:
        """Steps from ``v`` to every vertex reachable without touching the path (-1 where
        unreachable, and at ``v`` itself), by breadth-first flood fill."""
        seen = on_path | self.out_of_reach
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

    def risk_lb(self, lab, d_state, d_len, d_turns=0):
        """Lower bounds on the risk of extensions of the path ending in ``lab`` that add
        at least ``d_state`` to the state integral (in the combination's own increments,
        each >= 0), ``d_len`` cells of length and ``d_turns`` turns (arrays broadcast);
        every other path element keeps its current level. Exact for the path itself
        (all zero); monotone in each argument, as the risk is."""
        p = self.params
        levels = np.array(self.model.path_levels(lab), dtype=np.float64)
        d_state = np.asarray(d_state, dtype=np.float64)
        d_len = np.asarray(d_len, dtype=np.float64)
        d_turns = np.asarray(d_turns, dtype=np.float64)
        shape = np.broadcast_shapes(d_state.shape, d_len.shape, d_turns.shape)
        lv = [np.full(shape, x) for x in levels]
        fz = self.fuzzy
        if self.length_index >= 0:
            length_cells = lab.elements[self.length_index]
            if fz is None:
                lv[self.length_index] = np.minimum(1.0, (length_cells + d_len) * self.res / p.length_ref)
            else:
                lo, hi, _ = self.model.fuzzy_memberships[self.length_index]
                lv[self.length_index] = fuzzy.membership_array((length_cells + d_len) * self.res, lo, hi)
        if self.turns_index >= 0:
            turns = lab.elements[self.turns_index][0]
            if fz is None:
                lv[self.turns_index] = np.minimum(1.0, (turns + d_turns) / p.turns_ref)
            else:
                lo, hi, _ = self.model.fuzzy_memberships[self.turns_index]
                lv[self.turns_index] = fuzzy.membership_array(turns + d_turns, lo, hi)
        if fz is not None:
            P = sum(w * x for w, x in zip(self.weights, lv)) / self.wsum if self.wsum > 0 else 0.0
            return np.broadcast_to(fuzzy.combine_array(lab.state_acc + d_state, P, fz), shape)
        if self.weighted:
            r_path = sum(w * x for w, x in zip(self.weights, lv)) / self.wsum if self.wsum > 0 else 0.0
            return p.w_state * (lab.state_acc + d_state) + p.w_path * r_path + p.risk_floor
        # libm's exp, the evaluator's and the compiled kernels' (numpy's vectorised exp can
        # differ in the last bit, and the compiled search is tested equal to this one)
        survival = (1.0 - p.risk_floor) * _exp(lab.state_acc - d_state)
        for w, x in zip(self.weights, lv):
            share = w / self.wsum if self.wsum > 0 else 0.0
            survival = survival * (1.0 - p.path_hazard * share * x)
        return 1.0 - survival

    def bound(self, lab, reward: float, steps: np.ndarray, on_path: np.ndarray) -> float:
        """Upper bound on the utility of the path ending in ``lab`` and every extension
        of it into the vertices ``steps`` marks reachable (see :meth:`reachable`).

        ``on_path`` marks the path's vertices. When ``paired``, the vertices are also
        grouped by ``rho``, the least risk of any turning extension that visits them
        (:meth:`visit_risk`), each group's rewards are paired with its own least risk,
        and the straight extensions are evaluated exactly (module docstring)."""
        straight = self.straight(lab, reward, on_path) if self.paired else 0.0
        self._straight = (lab, straight)
        available = steps > 0
        K = int(available.sum())
        current = self.risk_lb(lab, 0.0, 0.0)
        if K == 0:
            return float(max(reward / current, straight))
        k = np.arange(K + 1)
        gp = self.gamma_pow[: K + 1]
        idx = np.flatnonzero(available)
        if not self.paired:
            bucket = np.zeros(K, dtype=np.int64)
            theta = np.array([0.0])
        else:
            rho = self.visit_risk(lab, steps, on_path)[idx]
            order = np.argsort(rho, kind="stable")
            B = min(self.buckets, K)
            # bucket b holds the vertices of ranks [edges[b], edges[b + 1]) in rho order
            edges = (np.arange(B + 1) * K) // B
            rank_bucket = np.searchsorted(edges, np.arange(K), side="right") - 1
            bucket = np.empty(K, dtype=np.int64)
            bucket[order] = rank_bucket
            theta = rho[order][edges[:-1]]  # the least rho in each bucket
        B = len(theta)
        member = bucket[None, :] <= np.arange(B)[:, None]  # (B, K): vertex in V_b
        size = member.sum(axis=1)
        r = self.rewards[idx]
        s = steps[idx]
        inc = self.state_inc[idx]
        # top-k rewards of V_b, largest first
        q = -np.sort(np.where(member, -r, np.inf), axis=1)
        q[~np.isfinite(q)] = 0.0  # past |V_b|: those k are not valid below
        best_sum = np.concatenate((np.zeros((B, 1)), np.cumsum(gp[None, :K] * q, axis=1)), axis=1)
        # M_b(d): the best reward in V_b within d steps
        by_level = np.zeros((B, K + 1))
        np.maximum.at(by_level, (bucket, np.minimum(s, K)), r)
        within = np.maximum.accumulate(np.maximum.accumulate(by_level, axis=0), axis=1)
        # near_sum[:, k] = within[:, k] + gamma * near_sum[:, k - 1]: the filter
        # scipy.signal.lfilter([1], [1, -gamma]) computes, in the same operations (that
        # module takes 0.3-2 s to import, a stop unheeded that long in a fresh worker)
        near_sum = np.zeros((B, K + 1))
        gamma = self.gamma
        for j in range(1, K + 1):
            near_sum[:, j] = within[:, j] + gamma * near_sum[:, j - 1]
        reward_ub = gp[None, :] * reward + np.minimum(best_sum, near_sum)
        inc_sorted = np.sort(np.where(member, inc, np.inf), axis=1)
        inc_sorted[~np.isfinite(inc_sorted)] = 0.0
        inc_sum = np.concatenate((np.zeros((B, 1)), np.cumsum(inc_sorted, axis=1)), axis=1)
        valid = (k[None, :] >= 1) & (k[None, :] <= size[:, None])
        inc_sum = np.where(valid, inc_sum, 0.0)
        risk = np.maximum(theta[:, None], self.risk_lb(lab, inc_sum, k[None, :], self.turn_step))
        ratio = np.where(valid, reward_ub / risk, -np.inf)
        return float(max(reward / current, np.max(ratio), straight))

    def straight(self, lab, reward: float, on_path: np.ndarray) -> float:
        """The best utility among the straight continuations of the path ending in
        ``lab``: every move repeating the last one (any single direction at the start),
        stopping at the path, the grid's edge, an obstacle or the tether's limit. These
        are the only extensions that add no turn."""
        if self.turns_index < 0:
            return 0.0
        m = self.model
        best = 0.0
        dirs = [lab.direction] if lab.direction >= 0 else range(self.nb.shape[1])
        for d in dirs:
            cur, r = lab, reward
            while True:
                x = int(self.nb[cur.vertex, d])
                if x < 0 or on_path[x]:
                    break
                cur = m.extend(cur, x, d)
                if cur is None:
                    break
                r = self.gamma * r + float(self.rewards[x])
                best = max(best, r / m.risk(cur))
        return best

    def visit_risk(self, lab, steps: np.ndarray, on_path: np.ndarray) -> np.ndarray:
        """``rho(w)``: a lower bound on the risk of every extension of the path ending in
        ``lab`` that visits ``w`` (only meaningful where ``steps > 0``).

        The prefix of such an extension up to ``w`` is a walk from the end ``v`` to
        ``w`` through vertices off the path, so it adds at least ``D(w)`` to the state
        integral (the least-cost such walk, cost ``inc(x) * |a|`` for each move into
        ``x``) and at least ``steps(w)`` cells of length; with ``turn_step`` (1 when the
        model counts turns) the extensions meant are those that turn at least once (the
        straight ones are evaluated exactly by :meth:`straight`). The risk is monotone
        in each, and the prefix's risk bounds the whole extension's."""
        v = lab.vertex
        nb = self.nb
        n, D = nb.shape
        # D(w) by Dijkstra over the vertices off the path (costs >= 0)
        if self._adjacency is None:
            ok = nb >= 0
            cost = np.where(ok, self.state_inc[np.where(ok, nb, 0)] * self.move_len[None, :], 0.0)
            self._adjacency = [list(zip(nb[u][ok[u]].tolist(), cost[u][ok[u]].tolist())) for u in range(n)]
        adjacency = self._adjacency
        blocked = (on_path | self.out_of_reach).tolist()
        dist = [math.inf] * n
        dist[v] = 0.0
        heap = [(0.0, v)]
        pop, push = heapq.heappop, heapq.heappush
        while heap:
            du, u = pop(heap)
            if du > dist[u]:
                continue
            for w, c in adjacency[u]:
                if blocked[w]:
                    continue
                dw = du + c
                if dw < dist[w]:
                    dist[w] = dw
                    push(heap, (dw, w))
        dist = np.array(dist)
        dist[~np.isfinite(dist)] = 0.0
        return self.risk_lb(lab, dist, np.maximum(steps, 0), self.turn_step)

    def may_beat(self, lab, reward: float, steps: np.ndarray, target: float) -> bool:
        """Whether some extension of the path ending in ``lab`` could reach utility above
        ``target`` (weighted combination; always True otherwise).

        Utility > target means reward - target * risk > 0. Over k more steps that is at
        most ``gamma^k R - target * risk_lb_k(without state increments)`` plus, for each
        position j from the end, the best ``gamma^j q(w) - target * w_state * r_state(w)``
        over reachable w: each cell's reward is paired with its own risk, unlike the
        ratio bound, which pairs the best rewards with the least risks of other cells.
        With ``paired``, also at most the k largest ``q(w) - target * w_state * r_state(w)``
        (each vertex used once), and, when :meth:`bound` has just evaluated this label's
        straight extensions, one more turn for all the others.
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
        if self.paired:
            # each new vertex w is collected once, at some position j: its term is at most
            # q(w) - c(w) (gamma^j <= 1, q >= 0), so k of them give at most the k largest
            col = np.concatenate(([0.0], np.cumsum(-np.sort(c - q))))
            gain = np.minimum(gain, col)
            # the straight extensions were evaluated exactly by bound(); all others turn
            straight_lab, straight = self._straight
            turn = 0.0
            if straight_lab is lab:
                if straight * (1 + 1e-9) > target:
                    return True
                turn = self.turn_step
            fixed_risk = self.risk_lb(lab, 0.0, k, np.where(k >= 1, turn, 0.0))
            # and each extension is a walk of cells from a neighbour of the end (4. above)
            gain = np.minimum(gain, self.walk_gain(lab.vertex, steps, target, K))
        else:
            fixed_risk = self.risk_lb(lab, 0.0, k)
        margin = self.gamma_pow[: K + 1] * reward - target * fixed_risk + gain
        if self.turn_walk:
            # the walks again, their turns and the tether's reach at their end counted (5. above)
            walks = self.turn_walk_gain(lab, steps, target, K, 1 if turn > 0 else 0)
            margin = np.minimum(margin, self.gamma_pow[: K + 1] * reward - target * self.risk_lb(lab, 0.0, k, 0.0)
                                + walks)
        return bool(np.max(margin) > -1e-9 * max(1.0, target * float(np.max(fixed_risk))))


    def walk_table(self, target: float):
        """``E[p, y, d]``: the most ``sum_j gamma^j q(w_j) - target * w_state * inc(w_j)`` of a
        walk of p + 1 cells starting at ``y``, entered by move ``d`` (position p from the
        end; its own entering cost not counted), that never steps straight back, each cell
        entered at its move's exact state increment, path or not; and ``enter[y, d]``,
        minus the cost of entering ``nb[y, d]`` (-inf where there is none). Layers
        p < :func:`walk_horizon`, recomputed when ``target`` changes (the incumbent improved)."""
        if self._walk is not None and self._walk[0] == target:
            return self._walk[1], self._walk[2]
        nb = self.nb
        n, D = nb.shape
        nbz = np.where(nb >= 0, nb, 0)
        ok = (nb >= 0) & ~self.out_of_reach[nbz]
        c = target * self.params.w_state * self.state_flat
        enter = np.where(ok, -(c[nbz] * self.move_len[None, :]), -np.inf)
        # allowed[d, e]: move e may follow move d (not its reverse)
        allowed = np.ones((D, D), dtype=bool)
        allowed[np.arange(D), self.opposite] = False
        E = np.empty((walk_horizon(n, D), n, D))
        E[0] = self.rewards[:, None]
        for p in range(1, len(E)):
            follow = E[p - 1][nbz, np.arange(D)[None, :]] + enter  # (y, e): continue by move e
            best = np.max(np.where(allowed[None, :, :], follow[:, None, :], -np.inf), axis=2)
            E[p] = self.gamma_pow[p] * self.rewards[:, None] + best
        self._walk = (target, E, enter)
        return E, enter

    def walk_gain(self, v: int, steps: np.ndarray, target: float, K: int) -> np.ndarray:
        """Per k = 0..K, an upper bound on ``sum_j gamma^j q(w_j) - target * w_state * inc(w_j)``
        over the k new cells of any extension from ``v`` (+inf past the table's layers): the
        extension is a walk from a neighbour of ``v`` off the path (``steps == 1``)."""
        E, enter = self.walk_table(target)
        h = min(K, len(E))
        out = np.full(K + 1, -np.inf)
        out[0] = 0.0
        for d in range(self.nb.shape[1]):
            w = int(self.nb[v, d])
            if w < 0 or steps[w] != 1:
                continue
            out[1: h + 1] = np.maximum(out[1: h + 1], E[:h, w, d] + enter[v, d])
        out[h + 1:] = np.inf
        return out

    def turn_walk_table(self, target: float) -> np.ndarray:
        """``F[p, y, d, t]``: :meth:`walk_table`'s ``E[p, y, d]`` restricted to the walks that
        turn ``t`` times (a turn at a cell: the move out of it is not the move into it; ``t``
        capped at ``turn_cap``, where it means at least that many), the walk's last cell
        paying ``target * end_cost`` (the tether length and contact levels it forces) and every
        visit its multiplier ``mu``. Layers p < :func:`turn_walk_horizon`; the same entering
        costs as :meth:`walk_table`; made again when ``target`` changes."""
        if self._turn_walk is not None and self._turn_walk[0] == target:
            return self._turn_walk[1]
        if self.table_builder is not None:  # the compiled engine's kernel: the same table, bitwise
            F = self.table_builder(target, self.mu)
            self._turn_walk = (target, F, np.max(F[-1], axis=(0, 1)))
            return F
        _, enter = self.walk_table(target)
        nb = self.nb
        n, D = nb.shape
        cap = self.turn_cap
        nbz = np.where(nb >= 0, nb, 0)
        moves = np.arange(D)
        # turning[d, e]: move e after move d is a turn that a walk may make (not straight back)
        turning = np.ones((D, D), dtype=bool)
        turning[moves, moves] = False
        turning[moves, self.opposite] = False
        F = np.full((turn_walk_horizon(n, D, cap), n, D, cap + 1), -np.inf)
        mu = self.mu
        F[0, :, :, 0] = (self.rewards - target * self.end_cost - mu)[:, None]
        for p in range(1, len(F)):
            follow = F[p - 1][nbz, moves[None, :], :] + enter[:, :, None]  # (y, e, t): on by move e
            turned = np.full_like(follow, -np.inf)  # the same, one more turn made at y
            turned[:, :, 1:] = follow[:, :, :-1]
            turned[:, :, cap] = np.maximum(turned[:, :, cap], follow[:, :, cap])
            best = np.max(np.where(turning[None, :, :, None], turned[:, None, :, :], -np.inf), axis=2)
            best = np.maximum(best, follow)  # straight on: move e == d, no turn
            F[p] = (self.gamma_pow[p] * self.rewards - mu)[:, None, None] + best
        # the best last layer anywhere, per turn count (the tail of a longer walk)
        self._turn_walk = (target, F, np.max(F[-1], axis=(0, 1)))
        return F

    def lagrange(self, problem: Problem, target: float, iterations: int | None = None, deadline: float = math.inf,
                 stop=None) -> np.ndarray:
        """Multipliers for :meth:`turn_walk_table` that tighten the root's Dinkelbach test
        against ``target``: subgradient steps on the dual of "each cell at most once". At
        each step the root's best walk is traced; a cell it visits c times moves its
        multiplier by (c - 1) times the step (Polyak's, from the root's margin), clipped
        at 0. Returns the multipliers of the smallest root margin seen (any multipliers
        >= 0 keep the bound admissible; these make it tighter at the root and near it)."""
        iterations = LAGRANGE_ITERATIONS if iterations is None else iterations
        start = problem.start
        n = len(self.rewards)
        on_path = np.zeros(n, dtype=bool)
        on_path[start] = True
        lab = problem.risk_model.start(start)
        reward = float(self.rewards[start])
        steps = self.reachable(start, on_path)
        K = int((steps > 0).sum())
        saved = self.mu
        if K == 0 or not self.turn_walk:
            return saved
        self.bound(lab, reward, steps, on_path)
        min_turns = 1 if (self.turns_index >= 0 and self._straight[1] * (1 + 1e-9) <= target) else 0
        k = np.arange(K + 1)
        base = self.gamma_pow[: K + 1] * reward - target * self.risk_lb(lab, 0.0, k, 0.0)
        best_mu, best_margin = saved, math.inf
        mu = saved.copy()
        for _ in range(iterations):
            if time.perf_counter() >= deadline or (stop is not None and stop.is_set()):
                break  # the search's limits: the multipliers so far are as admissible
            self.mu, self._turn_walk = mu, None
            margin = base + self.turn_walk_gain(lab, steps, target, K, min_turns)
            margin[0] = -math.inf
            h = len(self._turn_walk[1])
            top = float(np.max(margin[: h + 1]))
            if top < best_margin:
                best_mu, best_margin = mu.copy(), top
            if top <= 0:
                break
            visits = self._trace(lab, steps, target, int(np.argmax(margin[: h + 1])), min_turns)
            g = np.where(steps > 0, -1.0, 0.0)
            for y, c in visits.items():
                if steps[y] > 0:
                    g[y] = c - 1.0
            g[(mu <= 0) & (g < 0)] = 0.0
            norm = float(g @ g)
            if norm == 0:
                break
            mu = np.maximum(0.0, mu + (top / norm) * g)
        self.mu, self._turn_walk = saved, None
        return best_mu

    def _trace(self, lab, steps, target, k, min_turns) -> dict:
        """Cells (with their visit counts) of a best walk of ``k`` cells in
        :meth:`turn_walk_gain`'s maximum for the path ending in ``lab``."""
        F = self._turn_walk[1]
        _, enter = self.walk_table(target)
        nb, cap = self.nb, self.turn_cap
        extra = self._turn_charge(lab, target)
        best = None
        v = lab.vertex
        for d in range(nb.shape[1]):
            w = int(nb[v, d])
            if w < 0 or steps[w] != 1:
                continue
            for t in range(cap + 1):
                tt = min(cap, t + (1 if 0 <= lab.direction != d else 0))
                if tt < min_turns:
                    continue
                val = F[k - 1, w, d, t] + enter[v, d] - extra[tt]
                if best is None or val > best[0]:
                    best = (val, w, d, t)
        visits: dict = {}
        if best is None:
            return visits
        _, y, d, t = best
        for p in range(k - 1, -1, -1):
            visits[y] = visits.get(y, 0) + 1
            if p == 0:
                break
            want = F[p, y, d, t] - (self.gamma_pow[p] * self.rewards[y] - self.mu[y])
            nxt = None
            for e in range(nb.shape[1]):
                w = int(nb[y, e])
                if w < 0 or e == self.opposite[d]:
                    continue
                options = (t,) if e == d else ((t - 1, cap) if t == cap else (t - 1,))
                for tq in options:
                    if tq < 0:
                        continue
                    val = F[p - 1, w, e, tq] + enter[y, e]
                    if nxt is None or val > nxt[0]:
                        nxt = (val, w, e, tq)
            if nxt is None or not np.isfinite(nxt[0]) or abs(nxt[0] - want) > 1e-9 * max(1.0, abs(want)):
                break  # rounding: the trace stops (the multipliers are a heuristic: any are valid)
            _, y, d, t = nxt
        return visits

    def _turn_charge(self, lab, target: float) -> np.ndarray:
        """Per t = 0..turn_cap: ``target`` times the risk that t more turns add to the path
        ending in ``lab`` (0 without the built-in turns element)."""
        cap = self.turn_cap
        if self.turns_index < 0:
            return np.zeros(cap + 1)
        T0 = lab.elements[self.turns_index][0]
        ref = self.params.turns_ref
        return target * self.turn_coef * (np.minimum(1.0, (T0 + np.arange(cap + 1)) / ref) - min(1.0, T0 / ref))

    def turn_walk_gain(self, lab, steps: np.ndarray, target: float, K: int, min_turns: int) -> np.ndarray:
        """Per k = 0..K, an upper bound on the k new cells' part of ``reward - target * risk``
        over the extensions of the path ending in ``lab`` that turn at least ``min_turns``
        times, beyond the risk with no more turns and the tether at its current level:
        :meth:`turn_walk_table`'s walks, each charged the turn level its turns add and
        credited the tether level the path already has (+inf at k = 0); past the table's
        layers the best last layer anywhere plus the most the earlier cells can collect."""
        F = self.turn_walk_table(target)
        _, enter = self.walk_table(target)
        cap = self.turn_cap
        h = min(K, len(F))
        tl = np.arange(cap + 1)
        extra = self._turn_charge(lab, target)
        # the tether levels the path has already, which the table's end cost charges again
        tethered = self.model.tether_model is not None
        levels = self.model.path_levels(lab) if tethered else ()
        length_level = levels[self.tlen_index] if tethered and self.tlen_index >= 0 else 0.0
        contact_level = levels[self.tcp_index] if tethered and self.tcp_index >= 0 else 0.0
        credit = target * (self.tlen_coef * length_level + self.tcp_coef * contact_level)
        # every cell the extension may visit, at most once, gives its multiplier back (summed in
        # cell order, as the compiled engine does)
        back = self.mu[steps > 0]
        credit = credit + (float(np.cumsum(back)[-1]) if len(back) else 0.0)
        best = np.full(h, -np.inf)
        v = lab.vertex
        for d in range(self.nb.shape[1]):
            w = int(self.nb[v, d])
            if w < 0 or steps[w] != 1:
                continue
            turns = np.minimum(cap, tl + (1 if 0 <= lab.direction != d else 0))
            val = F[:h, w, d, :] + enter[v, d] - extra[turns][None, :]
            val[:, turns < min_turns] = -np.inf
            best = np.maximum(best, np.max(val, axis=1))
        out = np.full(K + 1, np.inf)
        out[1: h + 1] = best + credit
        if h < K:
            # a longer walk: its last h cells are a walk of the table's last layer from
            # anywhere, with at most their turns; the cells before pay no less than nothing
            # and collect at most the largest reward, discounted from gamma^h on
            end = np.max(self._turn_walk[2] - extra)
            geo = np.cumsum(self.gamma_pow[h:K])
            out[h + 1:] = self.rewards_desc[0] * geo + end + credit
        return out


#: Layers of the walk table (:meth:`_Bounder.walk_table`) at most, and its entries at most
#: (layers x vertices x moves): past them the walk term is not used (a longer extension
#: keeps the other terms of the test), so memory stays within 32 MB on any map.
WALK_HORIZON = 256
WALK_CELLS = 4_000_000


def walk_horizon(n: int, moves: int) -> int:
    """Layers of the walk table for ``n`` vertices and ``moves`` moves."""
    return max(1, min(n, WALK_HORIZON, WALK_CELLS // max(1, n * moves)))


#: Turns the turn-counting walk table tells apart at most (:meth:`_Bounder.turn_walk_table`),
#: and its layers at most: with the tail bound past them (:meth:`_Bounder.turn_walk_gain`),
#: 48 layers lose little (gamma^48 < 0.01 at 0.9) and cost a third of the walk table's time.
TURN_CAP = 16
TURN_WALK_HORIZON = 48

#: Aspiration (:meth:`BranchAndBound.solve`): nodes of the first search before it starts
#: again against raised targets, and the targets, relative steps above the incumbent.
ASPIRE_AFTER = 1000
ASPIRATION_STEPS = (0.16, 0.08, 0.04, 0.02, 0.01)

#: Subgradient steps :meth:`_Bounder.lagrange` takes at most.
LAGRANGE_ITERATIONS = 12


def turn_walk_horizon(n: int, moves: int, cap: int) -> int:
    """Layers of the turn-counting walk table (``cap + 1`` turn counts), the same entries
    at most as the walk table."""
    return max(1, min(n, TURN_WALK_HORIZON, WALK_CELLS // max(1, n * moves * (cap + 1))))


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
    bound : str
        ``"paired"`` (default): rewards grouped by the least risk that can reach them;
        ``"basic"``: the earlier bound without that pairing (kept for comparison).
    engine : str
        ``"auto"`` (default): ``"compiled"`` when the model allows it
        (:func:`planner.fast.fast_path_available`) unless the kernels are not compiled
        yet and the search is small or time-limited (:meth:`python_first`); else ``"python"``.
        ``"compiled"`` on a model it does not implement runs the Python reference (and
        says why in ``stats.engine_reason``).
    """

    name = "exact"
    summary = "exact branch and bound over simple paths, seeded with approx, anytime"
    options = {"time_limit": None, "node_limit": None, "seed": "approx", "progress": None,
               "progress_every": 0.5, "stop": None, "bound": "paired", "engine": "auto", "aspiration": True}

    #: ``engine="auto"``: a search of at most this many labels (cells x (moves + 1)) runs
    #: in Python while the compiled kernels are not in the cache: compiling them takes
    #: 20-40 s, more than such a search usually needs in Python (approx's rule, the same
    #: threshold); a larger one compiles, once per machine.
    AUTO_PYTHON_LABELS = 5000

    #: Combinations the compiled search implements (its bounds and risk): another one, even
    #: one the compiled approx search knows, runs the Python reference.
    COMPILED_COMBINATIONS = ("weighted", "probabilistic")

    def compiled_supported(self, problem: Problem) -> bool:
        """Whether the compiled search computes exactly what the reference does on this
        problem's model: built-in elements only (:func:`planner.fast.fast_path_available`)
        and a combination of :data:`COMPILED_COMBINATIONS`."""
        from .fast import fast_path_available

        model = problem.risk_model
        return model.combination in self.COMPILED_COMBINATIONS and fast_path_available(model)

    def python_first(self, problem: Problem) -> bool:
        """Whether ``engine="auto"`` runs this problem in Python because the kernels are
        not compiled yet and the search is small, or has a time limit (an anytime search,
        the service's: compiling would spend its budget, and a worker stopped at the limit
        would lose the compile)."""
        from .cachedir import kernels_cached

        if self.config["engine"] != "auto" or not self.compiled_supported(problem):
            return False
        if kernels_cached("bnb_kernels", "resume"):
            return False
        n, moves = problem.neighbours.shape
        return n * (moves + 1) <= self.AUTO_PYTHON_LABELS or self.config["time_limit"] is not None

    def _engine(self, problem: Problem) -> tuple[str, str | None]:
        """The engine this problem runs in, and why when it is not the one asked for."""
        engine = self.config["engine"]
        if engine not in ("auto", "compiled", "python"):
            raise PlanningError(f"exact: engine must be 'auto', 'compiled' or 'python', got {engine!r}")
        if engine == "python":
            return "python", None
        if not self.compiled_supported(problem):
            return "python", ("the compiled search implements only the built-in risk elements and the "
                              f"combinations {', '.join(self.COMPILED_COMBINATIONS)}")
        if engine == "auto" and self.python_first(problem):
            return "python", "compiled kernel not built yet (vantage warmup)"
        return "compiled", None

    def _seed(self, problem: Problem):
        """The incumbent to start from: the unit path, or the seed planner's plan when better;
        and the seed's statistics."""
        from .base import get_planner

        model, start = problem.risk_model, problem.start
        best_u = float(problem.rewards[start]) / model.risk(model.start(start))
        best_path = [start]
        seed_stats = {}
        if self.config["seed"]:
            # the Python engine's search seeded by the Python engine's approx (the same plan):
            # no kernel is loaded, or compiled, for a search that asked for none
            python = self.config.get("engine") == "python" and self.config["seed"] == "approx"
            seed_plan = get_planner(self.config["seed"], **({"engine": "python"} if python else {})).solve(problem)
            seed_stats = {"seed": self.config["seed"], "seed_utility": seed_plan.utility}
            if seed_plan.utility > best_u:
                best_u = seed_plan.utility
                best_path = [problem.grid.index(c) for c in seed_plan.cells]
        return best_u, best_path, seed_stats

    def solve(self, problem: Problem):
        """The depth-first branch and bound (docs/planners.md, "exact"), with aspiration:
        a search that has not finished after :data:`ASPIRE_AFTER` nodes starts again
        against raised targets (module docstring, "Aspiration")."""
        t0 = time.perf_counter()
        cfg = self.config
        if cfg["bound"] not in ("paired", "basic"):
            raise PlanningError(f"exact: bound must be 'paired' or 'basic', got {cfg['bound']!r}")
        if problem.risk_model.combination not in MONOTONE_COMBINATIONS:
            raise PlanningError(f"exact: the bound needs a risk monotone in every term, which the combination "
                                f"{problem.risk_model.combination!r} is not known to be (exact plans "
                                f"{', '.join(MONOTONE_COMBINATIONS)}); use bruteforce or approx")
        engine, why = self._engine(problem)
        search = self._search_compiled if engine == "compiled" else self._search_python
        bounder = _Bounder(problem, paired=cfg["bound"] == "paired")
        best_u, best_path, seed_stats = self._seed(problem)
        run = _Run(t0, cfg)
        aspire = bool(cfg["aspiration"]) and best_u > 0
        first = search(problem, bounder, best_u, best_path, run, -math.inf,
                       min(run.user_nodes, ASPIRE_AFTER) if aspire else run.user_nodes)
        root_ub = first.root_ub
        best_u, best_path, stopped = first.best_u, first.best_path, first.stopped
        upper = best_u if stopped is None else max(best_u, first.pending)
        floors = 0
        if stopped == "budget":
            if bounder.turn_walk:
                # a hard search: multipliers for the walks' revisits, made once, at the root
                # against the incumbent (planner.bnb module docstring, term 5)
                if engine == "compiled":
                    bounder.table_builder = _compiled_table_builder(problem, bounder)
                bounder.mu = bounder.lagrange(problem, best_u, deadline=run.deadline, stop=cfg["stop"])
                bounder.table_builder = None
                bounder._turn_walk = None
            # opt <= known: every search against a floor that ended without a path above it
            known = math.inf
            for step in (*ASPIRATION_STEPS, None):
                floor = best_u * (1.0 + step) if step is not None else -math.inf
                floors += 1
                res = search(problem, bounder, best_u, best_path, run, floor, run.user_nodes, known)
                best_u, best_path, stopped = res.best_u, res.best_path, res.stopped
                if stopped is not None:
                    upper = min(known, max(best_u, floor, res.pending))
                    break
                if res.found or step is None:
                    upper = best_u
                    break
                known = floor
        stats = _stats(run.nodes, run.pruned, best_u, upper, root_ub, stopped, t0, engine, seed_stats)
        stats["floors"] = floors
        if why is not None:
            stats["engine_reason"] = why
        return problem.plan_from_vertices(best_path, self.name, stats)

    def _search_python(self, problem: Problem, bounder: _Bounder, start_u: float, start_path: list, run: _Run,
                       floor: float, budget, known: float = math.inf) -> _Result:
        """One search (the Python reference), pruning against the incumbent ``start_u`` or
        ``floor`` if higher; a path is recorded only above both. ``budget``: nodes it may
        expand; ``known``: an upper bound already proven (for the progress reports).

        One loop on purpose: the search state (the stack of labels, the incumbent, the
        counters) lives in locals of this frame, which is what keeps a Python search at
        about a millisecond a node; the bound itself is :class:`_Bounder`. The compiled
        engine (:meth:`_search_compiled`) repeats it."""
        cfg = self.config
        model = problem.risk_model
        nb = problem.neighbours
        rewards = problem.rewards
        gamma = problem.gamma
        start = problem.start
        n, D = nb.shape
        root = model.start(start)
        best_u, best_path = max(start_u, floor), start_path

        on_path = np.zeros(n, dtype=bool)
        on_path[start] = True
        path = [start]
        nodes = pruned = 0
        stopped = None
        deadline = run.deadline
        stop = cfg["stop"]
        progress = cfg["progress"]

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
                ub = bounder.bound(child, r, available, on_path)
                on_path[w] = False
                if ub * (1 + 1e-9) <= best_u or not bounder.may_beat(child, r, available, best_u):
                    pruned += 1
                    continue
                out.append((ub, d, child, r))
            out.sort(key=lambda c: (-c[0], c[1]))
            return out

        root_available = bounder.reachable(start, on_path)
        root_ub = bounder.bound(root, float(rewards[start]), root_available, on_path)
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
            now = time.perf_counter() if (nodes & 15) == 0 else 0.0
            if now:
                if now >= deadline:
                    stopped = "time_limit"
                elif progress is not None and now >= run.next_report:
                    run.report(now, nodes, pruned, best_u if best_u > max(start_u, floor) else start_u,
                               min(known, max(best_u, _pending_bound(frames))))
            if nodes >= budget:
                stopped = "node_limit" if budget >= run.user_nodes else "budget"
            # at every node, not every 16: a node can take milliseconds on a field-sized scene,
            # and the service waits for this stop before it plans a new scene
            if not stopped and stop is not None and stop.is_set():
                stopped = "interrupted"
            if stopped:
                frame[1] = i  # this child is still pending
                break
            w = lab.vertex
            path.append(w)
            on_path[w] = True
            nodes += 1
            frames.append([children(lab, reward), 0])
        run.add(nodes, pruned)
        found = best_u > max(start_u, floor)
        if not found:
            best_u, best_path = start_u, start_path
        return _Result(best_u, best_path, found, stopped, _pending_bound(frames) if stopped else best_u, root_ub)

    def _search_compiled(self, problem: Problem, bounder: _Bounder, start_u: float, start_path: list, run: _Run,
                         floor: float, budget, known: float = math.inf) -> _Result:
        """:meth:`_search_python` in :mod:`planner.bnb_kernels`, slice by slice: between
        slices the driver looks at the clock, the ``stop`` flag and the progress callback,
        and sizes the next slice to take about 20 ms."""
        from . import bnb_kernels as bk
        from . import fast_kernels as fk
        from .warmup import ensure

        ensure("exact")  # compiled once per cache folder, not in every process at once
        cfg = self.config
        M, init_stack, (bound_rows, padded2) = _compiled_model(problem, bounder)
        n, D = problem.neighbours.shape
        has_tether = problem.risk_model.tether_model is not None
        # the 2-D taut string sweeps the occupancy with a ring of blocked cells (fast_kernels); in
        # an extruded 3-D world the bound's string sweeps the projection's
        padded = fk.tether_padded(M[22], M[23]) if has_tether and len(problem.grid.shape) == 2 else padded2
        state = _compiled_state(problem, bounder, M, len(init_stack) + len(bound_rows), padded)
        ints, bytes_, floats, pairs, padded, F, W, path, on_path, best_arr, C, best_box = state
        T = (ints, bytes_, floats, pairs, padded)
        best_box[0] = max(start_u, floor)
        best_arr[: len(start_path)] = start_path
        C[bk.BEST_LEN] = len(start_path)
        args = (M, T, F, W, path, on_path, best_arr, C, best_box)
        root_ub = float(bk.start(*args, init_stack, bound_rows, int(problem.start)))

        deadline = run.deadline
        node_limit = int(min(budget, np.iinfo(np.int64).max))
        stop, progress = cfg["stop"], cfg["progress"]
        stopped = None
        chunk = 1  # grows to ~20 ms of nodes: a node can take tens of milliseconds on a big tethered map
        while True:
            pause_at = int(min(node_limit, int(C[bk.NODES]) + chunk))
            ts = time.perf_counter()
            status = bk.resume(*args, node_limit, pause_at)
            now = time.perf_counter()
            if status == bk.FINISHED:
                break
            if status == bk.NODE_LIMIT:
                stopped = "node_limit" if budget >= run.user_nodes else "budget"
                break
            # a slice of about 20 ms: the stop flag is seen that soon, the calls cost nothing
            spent = now - ts
            chunk = int(min(1 << 20, max(1, chunk * 2 if spent < 0.01 else chunk // 2 if spent > 0.04 else chunk)))
            if now >= deadline:
                stopped = "time_limit"
            elif stop is not None and stop.is_set():
                stopped = "interrupted"
            if stopped:
                break
            if progress is not None and now >= run.next_report:
                best = float(best_box[0])
                run.report(now, int(C[bk.NODES]), int(C[bk.PRUNED]), best if best > max(start_u, floor) else start_u,
                           min(known, max(best, bk.pending_bound(F, C))))
        run.add(int(C[bk.NODES]), int(C[bk.PRUNED]))
        best_u = float(best_box[0])
        vertices = [int(v) for v in best_arr[: int(C[bk.BEST_LEN])]]
        found = best_u > max(start_u, floor)
        if not found:
            best_u, vertices = start_u, list(start_path)
        return _Result(best_u, vertices, found, stopped, bk.pending_bound(F, C) if stopped else best_u, root_ub)


def _compiled_state(problem: Problem, bounder: _Bounder, M, init_nodes: int, padded):
    """:func:`planner.bnb_kernels.new_state` for this problem and bounder, with room for
    ``init_nodes`` nodes at the start."""
    from . import bnb_kernels as bk

    n, D = problem.neighbours.shape
    turn_walk = None
    if bounder.turn_walk:
        turn_walk = (turn_walk_horizon(n, D, bounder.turn_cap), bounder.turn_cap, bounder.turn_coef,
                     bounder.tlen_coef, bounder.end_cost, float(bounder.rewards_desc[0]), bounder.tcp_coef, bounder.mu)
    return bk.new_state(n, D, init_nodes, problem.risk_model.tether_model is not None,
                        walk_horizon(n, D) if bounder.paired and bounder.weighted else 1, padded, turn_walk)


def build_compiled_tables(problem: Problem) -> None:
    """Build the compiled turn-walk table once (:mod:`planner.warmup`: its kernel runs only
    on hard searches, which a tiny warm-up problem never is)."""
    bounder = _Bounder(problem)
    _compiled_table_builder(problem, bounder)(0.0, bounder.mu)


def _compiled_table_builder(problem: Problem, bounder: _Bounder):
    """``builder(target, mu) -> F[p, y, d, t]``: :meth:`_Bounder.turn_walk_table` made by
    the compiled kernel (bitwise the same numbers, 5-10x sooner), for :meth:`_Bounder.lagrange`."""
    from . import bnb_kernels as bk
    from .warmup import ensure

    ensure("exact")
    M, init_stack, _ = _compiled_model(problem, bounder)
    state = _compiled_state(problem, bounder, M, len(init_stack), np.ones((1, 1), np.uint8))
    W = state[6]

    def build(target: float, mu: np.ndarray) -> np.ndarray:
        W[14][:] = mu
        return np.transpose(bk.turn_walk_table(M, W, float(target)), (2, 0, 1, 3)).copy()

    return build


class _Run:
    """The limits and counters of one :meth:`BranchAndBound.solve` across its searches."""

    def __init__(self, t0: float, cfg: dict):
        self.t0 = t0
        self.deadline = t0 + cfg["time_limit"] if cfg["time_limit"] is not None else math.inf
        self.node_limit = cfg["node_limit"] if cfg["node_limit"] is not None else math.inf
        self.progress = cfg["progress"]
        self.every = cfg["progress_every"]
        self.next_report = t0 + self.every
        self.nodes = self.pruned = 0

    @property
    def user_nodes(self):
        """Nodes the caller's node limit leaves."""
        return self.node_limit - self.nodes

    def add(self, nodes: int, pruned: int) -> None:
        self.nodes += nodes
        self.pruned += pruned

    def report(self, now: float, nodes: int, pruned: int, utility: float, upper: float) -> None:
        self.next_report = now + self.every
        upper = max(upper, utility)
        self.progress(dict(nodes=self.nodes + nodes, pruned=self.pruned + pruned, utility=utility,
                           upper_bound=upper, gap=_gap(utility, upper), elapsed=now - self.t0))


class _Result:
    """One search's answer: the incumbent, whether it is a new path (above the floor),
    why it stopped (None: finished), the bound on what it left unexplored, the root's bound."""

    __slots__ = ("best_u", "best_path", "found", "stopped", "pending", "root_ub")

    def __init__(self, best_u, best_path, found, stopped, pending, root_ub):
        self.best_u, self.best_path, self.found = best_u, best_path, found
        self.stopped, self.pending, self.root_ub = stopped, pending, root_ub


def _compiled_model(problem: Problem, bounder: _Bounder):
    """The ``M`` tuple of :mod:`planner.bnb_kernels` (its module docstring), the start's
    tether stack (:func:`planner.fast.tether_stack_rows`' rows, anchor first; one row of
    zeros without a tether) and, for an extruded 3-D world, the bound's stack rows and the
    projection's padded occupancy (:func:`planner.fast.bound_arrays`)."""
    from .fast import FAST_ELEMENTS, bound_arrays, tether_stack_rows

    model = problem.risk_model
    p = model.params
    grid = problem.grid
    f64 = np.float64
    weighted = model.combination == "weighted"
    has_tether = model.tether_model is not None
    if has_tether:
        label = model.start(problem.start)
        init_stack = tether_stack_rows(model.tether_model, label.stack)
        max_length = float(model.tether.max_length)
        bound_i, laid, reserve, padded2, coords2, bound_rows = bound_arrays(model.tether_model, label)
    else:
        init_stack = np.zeros((1, 5), dtype=np.int64)
        max_length = 1.0
        bound_i, laid, reserve, padded2, coords2, bound_rows = bound_arrays(None, None)
    shape = np.array(grid.shape, dtype=np.int64)
    strides = np.array([int(np.prod(grid.shape[k + 1:])) for k in range(len(grid.shape))], dtype=np.int64)
    coords = np.ascontiguousarray(np.array(np.unravel_index(np.arange(grid.size), grid.shape)).T, dtype=np.int64)
    M = (np.ascontiguousarray(problem.neighbours, dtype=np.int64),
         np.ascontiguousarray(model.move_lengths, dtype=f64),
         np.ascontiguousarray(model.state_risk_flat if weighted else model.log_survival_flat, dtype=f64),
         np.ascontiguousarray(bounder.state_inc, dtype=f64),
         np.ascontiguousarray(model.state_risk_flat, dtype=f64),
         np.ascontiguousarray(problem.rewards, dtype=f64),
         np.ascontiguousarray(bounder.gamma_pow, dtype=f64),
         float(problem.gamma), weighted,
         np.array([FAST_ELEMENTS[type(e)] for e in model.path_elements], dtype=np.int64),
         np.array([float(w) for w in model.path_weights], dtype=f64), float(model.path_weight_sum),
         float(p.w_state), float(p.w_path), float(p.risk_floor), float(p.path_hazard), float(p.turns_ref),
         float(model.resolution), float(p.length_ref), float(p.contacts_ref), has_tether, max_length,
         np.ascontiguousarray(grid.blocked.ravel(), dtype=np.uint8), shape, strides, coords,
         int(bounder.length_index), int(bounder.turns_index), bool(bounder.paired), float(bounder.turn_step),
         int(bounder.buckets), np.ascontiguousarray(bounder.opposite, dtype=np.int64),
         np.ascontiguousarray(bounder.out_of_reach, dtype=np.bool_), bound_i, float(laid), coords2, float(reserve))
    return M, init_stack, (bound_rows, padded2)


def _exp(x):
    """``math.exp`` elementwise (scalars and arrays)."""
    if np.ndim(x) == 0:
        return math.exp(float(x))
    x = np.asarray(x, dtype=np.float64)
    return np.fromiter((math.exp(t) for t in x.ravel()), dtype=np.float64, count=x.size).reshape(x.shape)


def _pending_bound(frames) -> float:
    best = 0.0
    for kids, i in frames:
        for ub, *_ in kids[i:]:
            best = max(best, ub)
    return best


def _stats(nodes, pruned, best_u, upper, root_ub, stopped, t0, engine, seed_stats) -> dict:
    """A search's statistics, the same keys from both engines."""
    return {"nodes": nodes, "pruned": pruned, "upper_bound": upper, "root_bound": root_ub,
            "gap": _gap(best_u, upper), "proven": stopped is None, "stopped": stopped,
            "time_s": time.perf_counter() - t0, "engine": engine, **seed_stats}


def _gap(utility: float, upper: float) -> float:
    if upper <= 0 or upper <= utility:
        return 0.0
    return (upper - utility) / upper
