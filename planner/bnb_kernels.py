"""Compiled kernels of the exact planner's branch and bound (numba, ``cache=True``).

The same search as :meth:`planner.bnb.BranchAndBound.solve` (the readable reference) and
the same bounds as :class:`planner.bnb._Bounder`, operation by operation in the same
order, so bounds, pruning decisions, the order children are searched in, node counts and
the plan are the reference's, bitwise; :mod:`planner.bnb` holds the driver and the rules
of when these kernels may be used, tests/planner/test_exact_compiled.py checks it.

Labels are flat scalars: vertex, incoming direction (-1 at the start), the state
integral, turns, length (cells), the tether's top node, the bound's top node (an extruded
3-D world's 2-D string, :mod:`planner.fast_kernels`' module docstring; 0 otherwise), the
longest tether so far (metres) and the most contacts so far. The tether itself is the persistent node list of
:mod:`planner.fast_kernels`, stepped only by its :func:`~planner.fast_kernels.tether_init`,
:func:`~planner.fast_kernels.tether_step` and :func:`~planner.fast_kernels.tether_push`
(one place for the tether rule: the 2-D taut string, the 3-D cell rule); the risk is its
``_risk``. A frame's nodes are dropped when the search leaves the frame; the node list starts
with room for ``n * D`` nodes plus the start's stack and grows when a 2-D step pushes more
(one step may push several corners).

The search runs in slices (:func:`resume` returns after a given node count) so that the
driver can look at the clock, the stop flag and the progress callback between slices;
all of its state lives in the arrays of :func:`new_state`.

Arguments are grouped in tuples, built by :func:`planner.bnb._compiled_model`:

``M`` (the problem): nb, move_len, state_cost (the evaluator's per-cell increment: state
risk, or log-survival), state_inc (the bound's, >= 0), state_flat, rewards, gamma_pow,
gamma, weighted, elem_code, elem_w, wsum, w_state, w_path, risk_floor, path_hazard,
turns_ref, resolution, length_ref, contacts_ref, has_tether, max_length, blocked, shape,
strides, coords, length_index, turns_index, paired, turn_step, buckets, opposite (the
reverse of each move), out_of_reach (cells beyond the tether's reach, _Bounder.out_of_reach),
bound_i, laid, coords2 (what bounds the tether in 3-D, :func:`planner.fast.bound_arrays`; its
``padded2`` is ``T``'s occupancy in an extruded world, where the cell rule needs none),
reserve (the way home owed at the start where the bound is the route, metres).
"""

from __future__ import annotations

import math

import numpy as np

from .jit import njit  # first: it gives numba its cache folder

# isort: split
from numba.typed import List

from . import fast_kernels as fk

__all__ = ["new_state", "start", "resume", "pending_bound"]

# counters (the int64 array ``C`` of the state)
N_FRAMES, PATH_LEN, BEST_LEN, NODES, PRUNED, N_NODES, SEG_COUNT, TRI_COUNT = range(8)
# resume's answer
FINISHED, NODE_LIMIT, PAUSED = 0, 1, 2
# fast_kernels' risk takes the combination's code and the fuzzy parameters; these kernels
# implement weighted and probabilistic (planner.bnb's COMPILED_COMBINATIONS), no fuzzy ones
_NO_FUZZY = np.zeros(20)


def new_state(n, D, init_stack_len, has_tether, walk_layers, padded, turn_walk=None):
    """The search's arrays for ``n`` vertices and ``D`` moves (plain numpy; the kernels
    fill them), with ``walk_layers`` layers of the walk table; ``padded`` is the 2-D
    occupancy the taut string sweeps (:func:`planner.fast_kernels.tether_padded`: the map's
    in 2-D, the projection's in an extruded 3-D world; one cell otherwise), which sizes the
    push buffers too; ``init_stack_len`` counts the start's nodes (both stacks). The first
    five are the tether's ``T``."""
    cap = init_stack_len + n * D + n + 8 if has_tether else 1
    push_cap = 4 * (padded.shape[0] + padded.shape[1]) + 16 if has_tether else 1
    ints, bytes_, floats, pairs = _tether_lists(cap, push_cap)
    frames = dict(
        count=np.zeros(n + 1, np.int64), next=np.zeros(n + 1, np.int64), mark=np.zeros(n + 1, np.int64),
        ub=np.zeros((n + 1, D)), d=np.zeros((n + 1, D), np.int64), v=np.zeros((n + 1, D), np.int64),
        acc=np.zeros((n + 1, D)), turns=np.zeros((n + 1, D), np.int64), length=np.zeros((n + 1, D)),
        top=np.zeros((n + 1, D), np.int64), tmax=np.zeros((n + 1, D)), cmax=np.zeros((n + 1, D), np.int64),
        reward=np.zeros((n + 1, D)), btop=np.zeros((n + 1, D), np.int64))
    F = tuple(frames[k] for k in ("count", "next", "mark", "ub", "d", "v", "acc", "turns", "length", "top", "tmax",
                                  "cmax", "reward", "btop"))
    # work arrays of the bound: BFS steps, Dijkstra distances, heap (room for every push),
    # BFS queue; the walk table, its entering costs and the target it was made for
    # and the turn-counting walk table (_Bounder.turn_walk_table; ``turn_walk``: its layers, the
    # turn cap, turn_coef, tlen_coef, end_cost, the largest reward and tcp_coef, or None when
    # the bound does not use it), its parameters [used, cap, turn_coef, tlen_coef, largest
    # reward, tcp_coef], end_cost, the target it was made for, its last layer's best per
    # turn count and the multipliers of its revisits (_Bounder.mu)
    layers, cap, turn_coef, tlen_coef, end_cost, q_max, tcp_coef, mu = (
        turn_walk if turn_walk is not None else (1, 0, 0.0, 0.0, np.zeros(n), 0.0, 0.0, np.zeros(n)))
    W = (np.zeros(n, np.int64), np.zeros(n), np.zeros(n * D + 2), np.zeros(n * D + 2, np.int64),
         np.zeros(n * D + 2, np.int64), np.zeros(n, np.int64), np.zeros((walk_layers, n, D)), np.zeros((n, D)),
         np.full(1, np.nan), np.zeros((n, D, layers, cap + 1)),
         np.array([1.0 if turn_walk is not None else 0.0, float(cap), float(turn_coef), float(tlen_coef),
                   float(q_max), float(tcp_coef)]),
         np.ascontiguousarray(end_cost, dtype=np.float64), np.full(1, np.nan), np.zeros(cap + 1),
         np.array(mu, dtype=np.float64))
    path = np.zeros(n + 1, np.int64)
    on_path = np.zeros(n, np.bool_)
    best_path = np.zeros(n + 1, np.int64)
    C = np.zeros(8, np.int64)
    best_u = np.zeros(1)
    return (ints, bytes_, floats, pairs, padded, F, W, path, on_path, best_path, C, best_u)


@njit(cache=True)
def _tether_lists(cap, push_cap):
    """The tether's arrays in typed lists, so that a kernel can swap an array it grew: the
    segment and triangle cache keys, the nodes' point, below, depth and turn, the push
    buffer's turns (``ints``), the caches' answers (``bytes_``), the nodes' cumulative
    length (``floats``), the nodes' doubled points and the push buffer's (``pairs``). Made
    here, not in Python: a typed list built by the interpreter compiles its methods first
    (2 s)."""
    ints = List()
    for size in (1 << 12, 1 << 12, cap, cap, cap, cap, push_cap):
        ints.append(np.full(size, -1, np.int64))
    bytes_ = List()
    for _ in range(2):
        bytes_.append(np.zeros(1 << 12, np.int8))
    floats = List()
    floats.append(np.zeros(cap))
    pairs = List()
    pairs.append(np.zeros((cap, 3), np.int64))
    pairs.append(np.zeros((push_cap, 2), np.int64))
    return ints, bytes_, floats, pairs


# -- labels ----------------------------------------------------------------------------------


@njit(cache=True)
def _extend(M, T, C, u, last, acc, turns, length, top, btop, tmax, cmax, v, d):
    """RiskModel.extend: the label after move ``d`` from ``u`` to ``v``; ``ok`` False when
    the tether's bound would be over its maximum (no node is made then)."""
    (nb, move_len, state_cost, state_inc, state_flat, rewards, gamma_pow, gamma, weighted, elem_code, elem_w,
     wsum, w_state, w_path, risk_floor, path_hazard, turns_ref, resolution, length_ref, contacts_ref, has_tether,
     max_length, blocked, shape, strides, coords, length_index, turns_index, paired, turn_step, buckets,
     opposite, out_of_reach, bound_i, laid, coords2, reserve) = M
    step = move_len[d]
    if weighted:
        nacc = acc + state_cost[v] * step
    else:
        nacc = acc + step * state_cost[v]
    nturns = turns + (1 if last >= 0 and d != last else 0)
    nlength = length + step
    ntop = top
    nbtop = btop
    ntmax = tmax
    ncmax = cmax
    if has_tether:
        ints, bytes_, floats, pairs, padded = T
        exact = coords.shape[1] == 2  # the taut string; 3-D: the cell rule
        half = 0.5 * resolution
        (ntop, n_push, tlen, cnew, sk, sv, sc, tk, tv, tc) = fk.tether_step(
            top, u, v, ints[2], ints[3], floats[0], ints[4], ints[5], pairs[0], ints[0], bytes_[0], C[SEG_COUNT],
            ints[1], bytes_[1], C[TRI_COUNT], blocked, shape, strides, coords, padded, pairs[1], ints[6], exact, half)
        ints[0] = sk
        bytes_[0] = sv
        C[SEG_COUNT] = sc
        ints[1] = tk
        bytes_[1] = tv
        C[TRI_COUNT] = tc
        bound = tlen
        n_bpush = 0
        if bound_i[0] != fk.BOUND_EXACT:  # TetherModel.bound_length, then home_bound
            bound = laid + nlength * resolution
            if bound_i[0] == fk.BOUND_EXTRUDED:
                nbtop, n_bpush, flat, _ = fk.tether_plane_step(
                    padded, pairs[0], ints[5], ints[3], floats[0], ints[4], btop, 2 * coords2[u, 0], 2 * coords2[u, 1],
                    2 * coords2[v, 0], 2 * coords2[v, 1], pairs[1], ints[6], half)
                bound = min(bound, fk.bound_lift(flat, 2 * coords[v, bound_i[1]], bound_i[2], half))
            else:  # the way home: back along the path, then the reserve
                bound = bound + (reserve + nlength * resolution)
        if bound > max_length + 1e-9:
            return False, nacc, nturns, nlength, ntop, nbtop, ntmax, ncmax
        if n_push > 0:  # the push buffer holds them until the next tether_step
            point, below, cum, depth, turn, p2, ntop, count = fk.tether_push(
                ints[2], ints[3], floats[0], ints[4], ints[5], pairs[0], C[N_NODES], ntop, n_push, u, pairs[1],
                ints[6], coords, exact, half)
            ints[2] = point
            ints[3] = below
            floats[0] = cum
            ints[4] = depth
            ints[5] = turn
            pairs[0] = p2
            C[N_NODES] = count
        if n_bpush > 0:  # the bound's corners (3-D: the push buffer is the bound's)
            point, below, cum, depth, turn, p2, nbtop, count = fk.tether_push(
                ints[2], ints[3], floats[0], ints[4], ints[5], pairs[0], C[N_NODES], nbtop, n_bpush, u, pairs[1],
                ints[6], coords2, True, half)
            ints[2] = point
            ints[3] = below
            floats[0] = cum
            ints[4] = depth
            ints[5] = turn
            pairs[0] = p2
            C[N_NODES] = count
        ntmax = max(tmax, tlen)
        ncmax = max(cmax, cnew)
    return True, nacc, nturns, nlength, ntop, nbtop, ntmax, ncmax


@njit(cache=True)
def _risk(M, acc, turns, length, tmax, cmax):
    """RiskModel.risk of a label (fast_kernels' ``_risk``, bitwise the evaluator's)."""
    (nb, move_len, state_cost, state_inc, state_flat, rewards, gamma_pow, gamma, weighted, elem_code, elem_w,
     wsum, w_state, w_path, risk_floor, path_hazard, turns_ref, resolution, length_ref, contacts_ref, has_tether,
     max_length, blocked, shape, strides, coords, length_index, turns_index, paired, turn_step, buckets,
     opposite, out_of_reach, bound_i, laid, coords2, reserve) = M
    return fk._risk(acc, turns, length, tmax, cmax, fk.WEIGHTED if weighted else fk.PROBABILISTIC, elem_code, elem_w,
                    wsum, w_state, w_path, risk_floor, path_hazard, _NO_FUZZY, turns_ref, resolution, length_ref,
                    max_length, contacts_ref)


@njit(cache=True)
def _risk_lb(M, acc, turns, length, tmax, cmax, d_state, d_len, d_turns):
    """_Bounder.risk_lb for one extension: the state integral raised by ``d_state``, the
    length by ``d_len`` cells and the turns by ``d_turns``, other elements at their level."""
    (nb, move_len, state_cost, state_inc, state_flat, rewards, gamma_pow, gamma, weighted, elem_code, elem_w,
     wsum, w_state, w_path, risk_floor, path_hazard, turns_ref, resolution, length_ref, contacts_ref, has_tether,
     max_length, blocked, shape, strides, coords, length_index, turns_index, paired, turn_step, buckets,
     opposite, out_of_reach, bound_i, laid, coords2, reserve) = M
    if weighted:
        r_path = 0.0
        if wsum > 0:
            for k in range(elem_code.shape[0]):
                r_path = r_path + elem_w[k] * _lb_level(M, k, turns, length, tmax, cmax, d_len, d_turns)
            r_path = r_path / wsum
        return w_state * (acc + d_state) + w_path * r_path + risk_floor
    survival = (1.0 - risk_floor) * math.exp(acc - d_state)
    for k in range(elem_code.shape[0]):
        share = elem_w[k] / wsum if wsum > 0 else 0.0
        survival = survival * (1.0 - path_hazard * share * _lb_level(M, k, turns, length, tmax, cmax, d_len,
                                                                      d_turns))
    return 1.0 - survival


@njit(cache=True, inline="always")
def _lb_level(M, k, turns, length, tmax, cmax, d_len, d_turns):
    elem_code = M[9]
    resolution, length_ref = M[17], M[18]
    turns_ref, contacts_ref, max_length = M[16], M[19], M[21]
    if k == M[26]:  # length_index
        return min(1.0, (length + d_len) * resolution / length_ref)
    if k == M[27]:  # turns_index
        return min(1.0, (turns + d_turns) / turns_ref)
    return fk._level(elem_code[k], turns, length, tmax, cmax, turns_ref, resolution, length_ref, max_length,
                     contacts_ref, fk.WEIGHTED if M[8] else fk.PROBABILISTIC, _NO_FUZZY)


@njit(cache=True)
def _lb_table(M, turns, length, tmax, cmax, K, d_turns):
    """The part of :func:`_risk_lb` that depends on the added length only, for ``d_len`` =
    0..K cells (row k) and ``d_turns``: the path term r_path (weighted, column 0) or each
    element's survival factor (probabilistic), computed as :func:`_risk_lb` does."""
    elem_code, elem_w, wsum, weighted, path_hazard = M[9], M[10], M[11], M[8], M[15]
    E = elem_code.shape[0]
    tab = np.zeros((K + 1, max(E, 1)))
    for k in range(K + 1):
        if weighted:
            r_path = 0.0
            if wsum > 0:
                for e in range(E):
                    r_path = r_path + elem_w[e] * _lb_level(M, e, turns, length, tmax, cmax, float(k), d_turns)
                r_path = r_path / wsum
            tab[k, 0] = r_path
        else:
            for e in range(E):
                share = elem_w[e] / wsum if wsum > 0 else 0.0
                tab[k, e] = 1.0 - path_hazard * share * _lb_level(M, e, turns, length, tmax, cmax, float(k), d_turns)
    return tab


@njit(cache=True, inline="always")
def _lb_from(tab, k, weighted, w_state, w_path, risk_floor, acc, d_state):
    """:func:`_risk_lb` with ``d_len = k`` from its table row (:func:`_lb_table`): the same
    operations in the same order."""
    if weighted:
        return w_state * (acc + d_state) + w_path * tab[k, 0] + risk_floor
    survival = (1.0 - risk_floor) * math.exp(acc - d_state)
    for e in range(tab.shape[1]):
        survival = survival * tab[k, e]
    return 1.0 - survival


# -- the bound (planner.bnb._Bounder) -------------------------------------------------------


@njit(cache=True)
def _reachable(nb, v, on_path, out_of_reach, steps, queue):
    """_Bounder.reachable into ``steps``: breadth-first steps from ``v`` avoiding the path
    and the cells out of the tether's reach (-1 where unreachable and at ``v``); returns
    how many vertices are reachable."""
    n, D = nb.shape
    for x in range(n):
        steps[x] = -1
    seen_v = on_path[v]
    on_path[v] = True
    head = 0
    tail = 0
    queue[tail] = v
    tail += 1
    count = 0
    while head < tail:
        u = queue[head]
        head += 1
        level = 0 if u == v else steps[u]
        for d in range(D):
            w = nb[u, d]
            if w < 0 or on_path[w] or out_of_reach[w] or steps[w] >= 0:
                continue
            steps[w] = level + 1
            queue[tail] = w
            tail += 1
            count += 1
    on_path[v] = seen_v
    return count


@njit(cache=True)
def _count_reachable(steps):
    K = np.int64(0)  # typed: a literal 0 reaching _lb_table compiles it twice
    for x in range(steps.shape[0]):
        if steps[x] > 0:
            K += 1
    return K


@njit(cache=True)
def _dijkstra(nb, move_len, state_inc, v, on_path, out_of_reach, dist, hk, hs, hl):
    """D(w) of _Bounder.visit_risk: least state increment of a walk from ``v`` through
    vertices off the path (inf where none); a heap keyed by (distance, vertex), heapq's order."""
    n, D = nb.shape
    for x in range(n):
        dist[x] = math.inf
    dist[v] = 0.0
    size = fk._heap_push(hk, hs, hl, np.int64(0), 0.0, np.int64(v), np.int64(v))
    while size > 0:
        du = hk[0]
        u, size = fk._heap_pop(hk, hs, hl, size)
        if du > dist[u]:
            continue
        for d in range(D):
            w = nb[u, d]
            if w < 0 or on_path[w] or out_of_reach[w]:
                continue
            dw = du + state_inc[w] * move_len[d]
            if dw < dist[w]:
                dist[w] = dw
                size = fk._heap_push(hk, hs, hl, size, dw, np.int64(w), np.int64(w))


@njit(cache=True)
def _straight(M, T, C, on_path, v, last, acc, turns, length, top, btop, tmax, cmax, reward):
    """_Bounder.straight: the best utility of the straight continuations."""
    nb, gamma, rewards = M[0], M[7], M[5]
    if M[27] < 0:
        return 0.0
    best = 0.0
    D = nb.shape[1]
    lo, hi = (last, last + 1) if last >= 0 else (0, D)
    for d in range(lo, hi):
        mark = C[N_NODES]
        cu, cl, ca, ct, cn, cp, cb, cx, cc, r = v, last, acc, turns, length, top, btop, tmax, cmax, reward
        while True:
            x = nb[cu, d]
            if x < 0 or on_path[x]:
                break
            ok, ca, ct, cn, cp, cb, cx, cc = _extend(M, T, C, cu, cl, ca, ct, cn, cp, cb, cx, cc, x, d)
            if not ok:
                break
            cu, cl = x, d
            r = gamma * r + rewards[x]
            best = max(best, r / _risk(M, ca, ct, cn, cx, cc))
        C[N_NODES] = mark  # the ray's contact points are not needed again
    return best


@njit(cache=True)
def _bound(M, T, C, W, on_path, v, last, acc, turns, length, top, btop, tmax, cmax, reward, straight):
    """_Bounder.bound (its docstring and the module docstring of planner.bnb), with the
    straight extensions' best utility (``straight``: already known, or < 0 to compute it)
    and the :func:`_lb_table`; ``W[0]`` holds the steps."""
    (nb, move_len, state_cost, state_inc, state_flat, rewards, gamma_pow, gamma, weighted, elem_code, elem_w,
     wsum, w_state, w_path, risk_floor, path_hazard, turns_ref, resolution, length_ref, contacts_ref, has_tether,
     max_length, blocked, shape, strides, coords, length_index, turns_index, paired, turn_step, buckets,
     opposite, out_of_reach, bound_i, laid, coords2, reserve) = M
    steps, dist, hk, hs, hl = W[0], W[1], W[2], W[3], W[4]
    if straight < 0:
        straight = (_straight(M, T, C, on_path, v, last, acc, turns, length, top, btop, tmax, cmax, reward)
                    if paired else 0.0)
    n = steps.shape[0]
    K = _count_reachable(steps)
    current = _risk_lb(M, acc, turns, length, tmax, cmax, 0.0, 0.0, 0.0)
    if K == 0:
        return max(reward / current, straight), straight, np.zeros((1, 1))
    idx = np.empty(K, np.int64)
    j = 0
    for x in range(n):
        if steps[x] > 0:
            idx[j] = x
            j += 1
    bucket = np.zeros(K, np.int64)
    # every extension bounded below has 0..K more cells and turn_step more turns
    tab = _lb_table(M, turns, length, tmax, cmax, K, turn_step)
    if not paired:
        B = 1
        theta = np.zeros(1)
    else:
        _dijkstra(nb, move_len, state_inc, v, on_path, out_of_reach, dist, hk, hs, hl)
        rho = np.empty(K)
        for j in range(K):
            x = idx[j]
            dx = dist[x] if math.isfinite(dist[x]) else 0.0
            rho[j] = _lb_from(tab, steps[x], weighted, w_state, w_path, risk_floor, acc, dx)
        order = np.argsort(rho, kind="mergesort")
        B = min(buckets, K)
        theta = np.empty(B)
        for b in range(B):
            e0 = (b * K) // B
            e1 = ((b + 1) * K) // B
            for rank in range(e0, e1):
                bucket[order[rank]] = b
            theta[b] = rho[order[e0]]
    # rewards, largest first, and increments, smallest first, each with its bucket
    r_order = np.argsort(-rewards[idx], kind="mergesort")
    i_order = np.argsort(state_inc[idx], kind="mergesort")
    # within[b, d]: the best reward with bucket <= b within d steps
    within = np.zeros((B, K + 1))
    for j in range(K):
        lev = min(steps[idx[j]], K)
        r = rewards[idx[j]]
        if r > within[bucket[j], lev]:
            within[bucket[j], lev] = r
    for b in range(B):
        for lev in range(K + 1):
            if b > 0 and within[b - 1, lev] > within[b, lev]:
                within[b, lev] = within[b - 1, lev]
    for b in range(B):
        for lev in range(1, K + 1):
            if within[b, lev - 1] > within[b, lev]:
                within[b, lev] = within[b, lev - 1]
    best = max(reward / current, straight)
    ratio_best = -math.inf
    for b in range(B):
        best_sum = 0.0
        near = 0.0
        inc_sum = 0.0
        k = 0
        ii = 0
        for jr in range(K):
            j = r_order[jr]
            if bucket[j] > b:
                continue
            # the k-th new vertex: the next-largest reward, and the next-smallest increment
            while bucket[i_order[ii]] > b:
                ii += 1
            inc_sum = inc_sum + state_inc[idx[i_order[ii]]]
            ii += 1
            best_sum = best_sum + gamma_pow[k] * rewards[idx[j]]
            near = within[b, k + 1] + gamma * near if k > 0 else within[b, 1]
            k += 1
            reward_ub = gamma_pow[k] * reward + min(best_sum, near)
            risk = max(theta[b], _lb_from(tab, k, weighted, w_state, w_path, risk_floor, acc, inc_sum))
            q = reward_ub / risk
            if q > ratio_best:
                ratio_best = q
    return max(best, ratio_best), straight, tab


@njit(cache=True)
def _may_beat(M, W, tab, v, last, acc, turns, length, tmax, cmax, reward, straight, target):
    """_Bounder.may_beat (the Dinkelbach test) against utility ``target``."""
    (nb, move_len, state_cost, state_inc, state_flat, rewards, gamma_pow, gamma, weighted, elem_code, elem_w,
     wsum, w_state, w_path, risk_floor, path_hazard, turns_ref, resolution, length_ref, contacts_ref, has_tether,
     max_length, blocked, shape, strides, coords, length_index, turns_index, paired, turn_step, buckets,
     opposite, out_of_reach, bound_i, laid, coords2, reserve) = M
    if not weighted:
        return True
    steps = W[0]
    n = steps.shape[0]
    K = 0
    for x in range(n):
        if steps[x] > 0:
            K += 1
    if K == 0:
        return True
    q = np.empty(K)
    c = np.empty(K)
    tw = target * w_state
    j = 0
    for x in range(n):
        if steps[x] > 0:
            q[j] = rewards[x]
            c[j] = tw * state_flat[x]
            j += 1
    # max over w of gamma^j q(w) - c(w): a vertex with no more reward and no less cost than
    # another is never the maximum (rounding is monotone), so only the Pareto front is scanned
    by_q = np.argsort(-q, kind="mergesort")
    front = np.empty(K, np.int64)
    m = 0
    jj = 0
    while jj < K:
        # among equal rewards, the least cost
        e = jj
        cmin = c[by_q[jj]]
        arg = by_q[jj]
        while e + 1 < K and q[by_q[e + 1]] == q[by_q[jj]]:
            e += 1
            if c[by_q[e]] < cmin:
                cmin = c[by_q[e]]
                arg = by_q[e]
        if m == 0 or cmin < c[front[m - 1]]:
            front[m] = arg
            m += 1
        jj = e + 1
    gain = np.empty(K + 1)
    gain[0] = 0.0
    for p in range(K):
        g = gamma_pow[p]
        bp = -math.inf
        for t in range(m):
            w = front[t]
            val = g * q[w] - c[w]
            if val > bp:
                bp = val
        gain[p + 1] = gain[p] + bp
    turn = 0.0
    if paired:
        diff = np.sort(c - q)
        col = 0.0
        for p in range(K):
            col = col + -diff[p]
            if col < gain[p + 1]:
                gain[p + 1] = col
        if straight * (1 + 1e-9) > target:
            return True
        turn = turn_step
        # each extension is a walk from a neighbour of the end (_Bounder.walk_gain)
        E, enter = _walk_table(M, W, target)
        h = min(K, E.shape[0])
        for k in range(1, h + 1):
            gw = -math.inf
            for d in range(nb.shape[1]):
                w = nb[v, d]
                if w < 0 or steps[w] != 1:
                    continue
                val = E[k - 1, w, d] + enter[v, d]
                if val > gw:
                    gw = val
            if gw < gain[k]:
                gain[k] = gw
    margins = np.empty(K + 1)
    fr_max = -math.inf
    for k in range(K + 1):
        if k == 0:
            fr = _risk_lb(M, acc, turns, length, tmax, cmax, 0.0, 0.0, 0.0)
        elif turn == turn_step:  # the bound's table has these rows
            fr = _lb_from(tab, k, weighted, w_state, w_path, risk_floor, acc, 0.0)
        else:
            fr = _risk_lb(M, acc, turns, length, tmax, cmax, 0.0, float(k), turn)
        if fr > fr_max:
            fr_max = fr
        margins[k] = gamma_pow[k] * reward - target * fr + gain[k]
    threshold = -1e-9 * max(1.0, target * fr_max)
    if W[10][0] == 0.0:
        return np.max(margins) > threshold
    # the walks again, their turns and the tether's reach counted (_Bounder.turn_walk_gain),
    # looked at only for the k that the margin so far lets through: the same answer
    F2 = _turn_walk_table(M, W, target)
    back = 0.0  # the multipliers of the cells the extension may visit (in cell order)
    mu = W[14]
    for x in range(n):
        if steps[x] > 0:
            back = back + mu[x]
    for k in range(K + 1):
        if not margins[k] > threshold:
            continue
        if k == 0:
            return True
        fr0 = _risk_lb(M, acc, turns, length, tmax, cmax, 0.0, float(k), 0.0)
        if k <= F2.shape[2]:
            walks = _turn_walk_gain(M, W, F2, v, last, turns, tmax, cmax, k, target, 1 if turn > 0.0 else 0, back)
        else:
            walks = _turn_walk_tail(M, W, turns, tmax, cmax, k, target, back)
        m2 = gamma_pow[k] * reward - target * fr0 + walks
        if m2 > threshold:
            return True
    return False


@njit(cache=True)
def _turn_walk_tail(M, W, turns, tmax, cmax, k, target, back):
    """_Bounder.turn_walk_gain past the table's layers (``k`` > h): the best last layer
    anywhere (``W[13]``, per turn count) plus the largest reward from gamma^h on."""
    gamma_pow, turns_ref, turns_index = M[6], M[16], M[27]
    par, end_t = W[10], W[13]
    h = W[9].shape[2]
    cap = int(par[1])
    tc = target * par[2]
    base = min(1.0, turns / turns_ref)
    end = -math.inf
    for t in range(cap + 1):
        extra = tc * (min(1.0, (turns + t) / turns_ref) - base) if turns_index >= 0 else 0.0
        val = end_t[t] - extra
        if val > end:
            end = val
    geo = 0.0
    for j in range(h, k):
        geo = geo + gamma_pow[j]
    return par[4] * geo + end + (_credit(M, W, tmax, cmax, target) + back)


@njit(cache=True, nogil=True)
def turn_walk_table(M, W, target):
    """The turn-counting walk table for ``target`` with the multipliers in ``W[14]``, made
    afresh (for planner.bnb's _Bounder.lagrange), laid out ``[y, d, p, t]``."""
    W[8][0] = math.nan
    W[12][0] = math.nan
    _walk_table(M, W, target)
    return _turn_walk_table(M, W, target)


@njit(cache=True)
def _turn_walk_table(M, W, target):
    """_Bounder.turn_walk_table into ``W[9]`` (laid out ``[y, d, p, t]``: a query reads one
    end's layers together), made again only when ``target`` is not the one ``W[12]`` holds
    (after :func:`_walk_table` for the same target: its entering costs)."""
    nb, rewards, gamma_pow, opposite = M[0], M[5], M[6], M[31]
    F2, par, end_cost, made_for = W[9], W[10], W[11], W[12]
    enter = W[7]
    if made_for[0] == target:
        return F2
    n, D = nb.shape
    cap = int(par[1])
    mu = W[14]
    for y in range(n):
        e0 = rewards[y] - target * end_cost[y] - mu[y]
        for d in range(D):
            F2[y, d, 0, 0] = e0
            for t in range(1, cap + 1):
                F2[y, d, 0, t] = -math.inf
    follow = np.empty((D, cap + 1))
    turned = np.empty((D, cap + 1))
    for p in range(1, F2.shape[2]):
        for y in range(n):
            for e in range(D):  # on by move e
                w = nb[y, e]
                for t in range(cap + 1):
                    follow[e, t] = F2[w, e, p - 1, t] + enter[y, e] if w >= 0 else -math.inf
                turned[e, 0] = -math.inf  # the same, one more turn made at y
                for t in range(1, cap + 1):
                    turned[e, t] = follow[e, t - 1]
                if follow[e, cap] > turned[e, cap]:
                    turned[e, cap] = follow[e, cap]
            for d in range(D):
                for t in range(cap + 1):
                    best = follow[d, t]  # straight on, no turn
                    for e in range(D):
                        if e != d and e != opposite[d] and turned[e, t] > best:
                            best = turned[e, t]
                    F2[y, d, p, t] = (gamma_pow[p] * rewards[y] - mu[y]) + best
    end_t = W[13]  # the best last layer anywhere, per turn count
    last = F2.shape[2] - 1
    for t in range(cap + 1):
        end_t[t] = -math.inf
        for y in range(n):
            for d in range(D):
                if F2[y, d, last, t] > end_t[t]:
                    end_t[t] = F2[y, d, last, t]
    made_for[0] = target
    return F2


@njit(cache=True)
def _turn_walk_gain(M, W, F2, v, last, turns, tmax, cmax, k, target, min_turns, back):
    """_Bounder.turn_walk_gain at ``k`` (1 <= k <= the table's layers) for the path ending at
    ``v`` (entered by ``last``) with ``turns`` turns and the longest tether ``tmax`` so far."""
    nb, turns_ref, turns_index = M[0], M[16], M[27]
    par = W[10]
    enter = W[7]
    steps = W[0]
    cap = int(par[1])
    tc = target * par[2]
    base = min(1.0, turns / turns_ref)
    best = -math.inf
    for d in range(nb.shape[1]):
        w = nb[v, d]
        if w < 0 or steps[w] != 1:
            continue
        turn0 = 1 if (last >= 0 and last != d) else 0
        for t in range(cap + 1):
            tt = t + turn0
            if tt > cap:
                tt = cap
            if tt < min_turns:
                continue
            extra = tc * (min(1.0, (turns + tt) / turns_ref) - base) if turns_index >= 0 else 0.0
            val = F2[w, d, k - 1, t] + enter[v, d] - extra
            if val > best:
                best = val
    return best + (_credit(M, W, tmax, cmax, target) + back)


@njit(cache=True)
def _credit(M, W, tmax, cmax, target):
    """The tether levels the path has already, which the walk table's end cost charged again
    (_Bounder.turn_walk_gain's ``credit``)."""
    par = W[10]
    length_level = min(1.0, tmax / M[21]) if M[20] else 0.0
    contact_level = min(1.0, cmax / M[19]) if M[20] else 0.0
    return target * (par[3] * length_level + par[5] * contact_level)


@njit(cache=True)
def _walk_table(M, W, target):
    """_Bounder.walk_table into ``W[6]`` (the table) and ``W[7]`` (the entering costs),
    made again only when ``target`` is not the one ``W[8]`` holds."""
    nb, move_len, state_flat, rewards, gamma_pow, w_state = M[0], M[1], M[4], M[5], M[6], M[12]
    E, enter, made_for = W[6], W[7], W[8]
    if made_for[0] == target:
        return E, enter
    n, D = nb.shape
    tw = target * w_state
    for y in range(n):
        for d in range(D):
            w = nb[y, d]
            enter[y, d] = -((tw * state_flat[w]) * move_len[d]) if w >= 0 and not M[32][w] else -math.inf
    opposite = M[31]
    for y in range(n):
        for d in range(D):
            E[0, y, d] = rewards[y]
    follow = np.empty(D)
    for p in range(1, E.shape[0]):
        for y in range(n):
            for e in range(D):  # continue by move e
                w = nb[y, e]
                follow[e] = E[p - 1, w, e] + enter[y, e] if w >= 0 else -math.inf
            for d in range(D):  # entered by move d: any continuation but straight back
                best = -math.inf
                for e in range(D):
                    if e != opposite[d] and follow[e] > best:
                        best = follow[e]
                E[p, y, d] = gamma_pow[p] * rewards[y] + best
    made_for[0] = target
    return E, enter


# -- the search --------------------------------------------------------------------------


@njit(cache=True)
def _children(M, T, F, W, path, on_path, best_path, C, best_u, f, v, last, acc, turns, length, top, btop, tmax,
              cmax, reward):
    """BranchAndBound.solve's ``children``: the feasible children of the path's end, best
    bound first (ties by direction), as frame ``f``; updates the incumbent."""
    nb, rewards, gamma = M[0], M[5], M[7]
    count, nxt, mark, kub, kd, kv, kacc, kturns, klen, ktop, ktmax, kcmax, kreward, kbtop = F
    steps = W[0]
    queue = W[5]
    mark[f] = C[N_NODES]
    plen = C[PATH_LEN]
    m = 0
    for d in range(nb.shape[1]):
        w = nb[v, d]
        if w < 0 or on_path[w]:
            continue
        ok, a2, t2, l2, p2, b2, x2, c2 = _extend(M, T, C, v, last, acc, turns, length, top, btop, tmax, cmax, w, d)
        if not ok:
            continue
        r = gamma * reward + rewards[w]
        u = r / _risk(M, a2, t2, l2, x2, c2)
        if u > best_u[0]:
            best_u[0] = u
            for k in range(plen):
                best_path[k] = path[k]
            best_path[plen] = w
            C[BEST_LEN] = plen + 1
        on_path[w] = True
        _reachable(nb, w, on_path, M[32], steps, queue)
        # The reference computes the bound, then the Dinkelbach test; the child is pruned
        # when either says so, and its bound is kept only when it is not. So the cheap test
        # goes first here (with the straight extensions and the table it needs), and the
        # bound is computed only for a child that passes it: the same decisions.
        if M[8]:  # weighted: the test applies
            straight = _straight(M, T, C, on_path, w, d, a2, t2, l2, p2, b2, x2, c2, r) if M[28] else 0.0
            tab = _lb_table(M, t2, l2, x2, c2, _count_reachable(steps), M[29])
            if not _may_beat(M, W, tab, w, d, a2, t2, l2, x2, c2, r, straight, best_u[0]):
                on_path[w] = False
                C[PRUNED] += 1
                continue
            ub, _, _ = _bound(M, T, C, W, on_path, w, d, a2, t2, l2, p2, b2, x2, c2, r, straight)
            on_path[w] = False
            if ub * (1 + 1e-9) <= best_u[0]:
                C[PRUNED] += 1
                continue
        else:
            ub, _, _ = _bound(M, T, C, W, on_path, w, d, a2, t2, l2, p2, b2, x2, c2, r, -1.0)
            on_path[w] = False
            if ub * (1 + 1e-9) <= best_u[0]:  # (the Dinkelbach test is for the weighted combination)
                C[PRUNED] += 1
                continue
        # insert in order: larger bound first, then smaller direction (d grows, so after equals)
        i = m
        while i > 0 and kub[f, i - 1] < ub:
            kub[f, i] = kub[f, i - 1]
            kd[f, i] = kd[f, i - 1]
            kv[f, i] = kv[f, i - 1]
            kacc[f, i] = kacc[f, i - 1]
            kturns[f, i] = kturns[f, i - 1]
            klen[f, i] = klen[f, i - 1]
            ktop[f, i] = ktop[f, i - 1]
            kbtop[f, i] = kbtop[f, i - 1]
            ktmax[f, i] = ktmax[f, i - 1]
            kcmax[f, i] = kcmax[f, i - 1]
            kreward[f, i] = kreward[f, i - 1]
            i -= 1
        kub[f, i] = ub
        kd[f, i] = d
        kv[f, i] = w
        kacc[f, i] = a2
        kturns[f, i] = t2
        klen[f, i] = l2
        ktop[f, i] = p2
        kbtop[f, i] = b2
        ktmax[f, i] = x2
        kcmax[f, i] = c2
        kreward[f, i] = r
        m += 1
    count[f] = m
    nxt[f] = 0


@njit(cache=True, nogil=True)
def start(M, T, F, W, path, on_path, best_path, C, best_u, init_stack, bound_rows, s):
    """Set up the search from the start vertex ``s`` (the incumbent already in
    ``best_path``/``best_u``), the tether's stack ``init_stack`` and, in an extruded 3-D
    world, the bound's ``bound_rows`` (:func:`planner.fast.bound_arrays`): the root's bound
    (returned) and its children as frame 0."""
    rewards = M[5]
    state_cost = M[2]
    has_tether = M[20]
    top0 = 0
    btop0 = 0
    tmax0 = 0.0
    cmax0 = 0
    if has_tether:
        ints, bytes_, floats, pairs, padded = T
        n_nodes, top0, tmax0, cmax0 = fk.tether_init(init_stack, s, ints[2], ints[3], floats[0], ints[4], ints[5],
                                                     pairs[0], M[25], 0.5 * M[17])
        if M[33][0] == fk.BOUND_EXTRUDED:
            n_nodes, btop0 = fk.tether_rows_into(bound_rows, n_nodes, ints[2], ints[3], floats[0], ints[4], ints[5],
                                                 pairs[0], 0.5 * M[17])
        C[N_NODES] = n_nodes
    acc0 = state_cost[s]
    path[0] = s
    on_path[s] = True
    C[PATH_LEN] = 1
    _reachable(M[0], s, on_path, M[32], W[0], W[5])
    # typed, not literal, constants: a literal argument makes numba compile a second copy
    # of every kernel below (the root's), some 25 s of a cold compile
    no_dir, zero = np.int64(-1), np.int64(0)
    root_ub, _, _ = _bound(M, T, C, W, on_path, s, no_dir, acc0, zero, 0.0, top0, btop0, tmax0, cmax0, rewards[s],
                           -1.0)
    _children(M, T, F, W, path, on_path, best_path, C, best_u, zero, s, no_dir, acc0, zero, 0.0, top0, btop0, tmax0,
              cmax0, rewards[s])
    C[N_FRAMES] = 1
    C[NODES] = 1
    return root_ub


@njit(cache=True, nogil=True)
def resume(M, T, F, W, path, on_path, best_path, C, best_u, node_limit, pause_at):
    """Run the depth-first loop until it finishes (FINISHED), reaches ``node_limit``
    nodes (NODE_LIMIT) or ``pause_at`` nodes (PAUSED: call again to go on); a stopped or
    paused search leaves the child it was about to expand pending."""
    count, nxt, mark, kub, kd, kv, kacc, kturns, klen, ktop, ktmax, kcmax, kreward, kbtop = F
    while C[N_FRAMES] > 0:
        f = C[N_FRAMES] - 1
        i = nxt[f]
        if i >= count[f]:
            C[N_FRAMES] -= 1
            C[N_NODES] = mark[f]
            if C[PATH_LEN] > 1:
                C[PATH_LEN] -= 1
                on_path[path[C[PATH_LEN]]] = False
            continue
        nxt[f] = i + 1
        if kub[f, i] * (1 + 1e-9) <= best_u[0]:  # the incumbent improved since this child was made
            C[PRUNED] += 1
            continue
        if C[NODES] >= node_limit:
            nxt[f] = i
            return NODE_LIMIT
        if C[NODES] >= pause_at:
            nxt[f] = i
            return PAUSED
        w = kv[f, i]
        path[C[PATH_LEN]] = w
        C[PATH_LEN] += 1
        on_path[w] = True
        C[NODES] += 1
        _children(M, T, F, W, path, on_path, best_path, C, best_u, f + 1, w, kd[f, i], kacc[f, i], kturns[f, i],
                  klen[f, i], ktop[f, i], kbtop[f, i], ktmax[f, i], kcmax[f, i], kreward[f, i])
        C[N_FRAMES] += 1
    return FINISHED


def pending_bound(F, C) -> float:
    """The largest bound among the children not yet explored (``_pending_bound``)."""
    count, nxt, _, kub = F[0], F[1], F[2], F[3]
    best = 0.0
    for f in range(int(C[N_FRAMES])):
        if nxt[f] < count[f]:
            best = max(best, float(kub[f, nxt[f]:count[f]].max()))
    return best


def _drop_stale_cache() -> None:
    """This module's kernels inline fast_kernels' (the tether rule, the risk, the heap):
    numba's cache does not know, so when fast_kernels.py changes this module's cached
    kernels are dropped (:func:`planner.cachedir.drop_stale`)."""
    from .cachedir import drop_stale

    folder = getattr(getattr(resume, "_cache", None), "_cache_path", None)  # numba's, per source folder
    if folder is not None:
        drop_stale(folder, __name__.rpartition(".")[2], [fk.__file__])


_drop_stale_cache()
