"""The fast approximate planner's driver: when the compiled search may be used, and the
expanded-graph search.

**Compiled directional search.** :func:`directional_search` runs Alg. 2 + 3 in
:mod:`planner.fast_kernels` on arrays: the neighbour table, per-vertex state cost and
reward, per-label risk, parent and element state (label id ``v * (D + 1) + d``, the
start's own label ``d = D``). It repeats :class:`planner.approx.ApproxPython` step by
step: the same closing order (a heap keyed by (risk, push sequence)), the same skip of
relaxations into a vertex on the label's path, the same strict-improvement rule, the
same floating-point operations in the same order; so it returns the same plan, bitwise.
With a tether, each label carries its contact-point stack (a persistent linked list
shared between labels); the step is :func:`planner.fast_kernels.tether_sweep` in 2-D (the
taut string's exact sweep) and :func:`planner.fast_kernels.tether_cell_step` in 3-D (the
cell rule, its segment and triangle tests cached per search). In 3-D a move is made only
when the tether's bound fits (:func:`bound_arrays`): the route's length with the way home
(the route again and the reserve), and in an extruded world the projection's taut string,
on its own stack.

It may be used only when the risk model is the built-in one and every active path
element is a built-in it implements (:data:`FAST_ELEMENTS`); state elements are always
fine (the search only sees their per-cell sum). :func:`fast_path_available` decides.

**Expanded-graph search.** The (vertex, direction) graph has a node per label and an
edge ``(u, i) -> (v, d)`` for every legal move ``d`` from ``u`` to ``v``; with the
weighted combination and only state, turn and length risk, each edge has the additive
weight ``w_state r(v) |d| + w_path / W (w_turn [d != i] / turns_ref + w_len |d| res /
length_ref)`` (W the sum of the path weights), and the risk of a path is the start's
``w_state r(s_0) + risk_floor`` plus its edge weights. :func:`expanded_search` runs
``scipy.sparse.csgraph.dijkstra`` on it; it is also the benchmark's baseline.

What it computes is a relaxation of the directional search: it minimises over all walks
of the expanded graph, the directional search over the simple paths it builds (it skips a
relaxation into a vertex already on the label's path). Each label's expanded distance is
therefore at most the directional risk of the same label (up to rounding), whenever:

* the combination is ``weighted``, there is no tether, and the active path elements are
  among ``turns`` and ``length`` (otherwise the risk is not a sum of edge weights;
  :func:`expanded_graph` refuses);
* no path compared has more than ``turns_ref`` turns or is longer than ``length_ref``
  (past that the levels saturate at 1 and an additive weight overestimates the risk).

The two give the same label risks, and then the same plan, exactly when in addition
every label's least-weight walk is a simple path and no two candidate labels tie or
nearly tie in risk (the edge-weight sums round differently from the evaluator's running
state, and scipy breaks ties its own way). The first condition fails on almost every
grid: a label at the start vertex, or one entering a vertex "backwards", is reached most
cheaply by a walk through a U-turn, and its descendants inherit that. The lower stage
here drops labels whose tree path is not simple, so the plan is always a legal simple
path, but it may differ from the directional search's (usually a little worse).

It is an option and the benchmark's baseline (the cost of one plain shortest-path search
over the same labels), not the default.
"""

from __future__ import annotations

import time

import numpy as np

from .approx import backtrack
from .errors import PlanningError
from .risk import Length, RiskModel, TetherContacts, TetherLength, Turns

__all__ = ["FAST_ELEMENTS", "COMBINATION_CODES", "fast_path_available", "directional_search", "label_risks",
           "expanded_graph", "expanded_search", "tether_stack_rows", "bound_arrays"]

#: Built-in path elements the compiled search implements, by element class.
FAST_ELEMENTS = {Turns: 0, Length: 1, TetherLength: 2, TetherContacts: 3}

#: Combinations the compiled search implements, by their code in planner.fast_kernels.
COMBINATION_CODES = {"weighted": 0, "probabilistic": 1, "fuzzy": 2}

_MODEL_METHODS = ("start", "extend", "risk", "_combine", "path_levels", "fuzzy_level", "_path_mean")


def fast_path_available(model: RiskModel) -> bool:
    """Whether the compiled search computes exactly what ``model``'s incremental
    evaluator does: the evaluator is not overridden and every active path element is
    a built-in of :data:`FAST_ELEMENTS` (exact class, not a subclass)."""
    if any(getattr(type(model), m) is not getattr(RiskModel, m) for m in _MODEL_METHODS):
        return False
    if model.combination not in COMBINATION_CODES:
        return False
    return all(type(e) in FAST_ELEMENTS for e in model.path_elements)


def directional_search(problem, all_labels: bool = False) -> tuple[list[int], dict]:
    """Alg. 2 + 3 compiled: the best candidate's vertex path and search statistics.

    Raises
    ------
    PlanningError
        When :func:`fast_path_available` is false for the problem's risk model.
    """
    t0 = time.perf_counter()
    best, parent, _, n_closed, relaxations = _run(problem, all_labels)
    stats = {"labels": int(n_closed), "relaxations": int(relaxations), "search_s": time.perf_counter() - t0}
    return backtrack(parent, int(best), problem.neighbours.shape[1] + 1), stats


def label_risks(problem) -> np.ndarray:
    """The risk of every label's path after the compiled search (label id ``v * (D + 1)
    + d``; inf where never reached): for analysis and tests."""
    return _run(problem, False)[2]


def _run(problem, all_labels):
    from . import fast_kernels
    from .warmup import ensure

    model = problem.risk_model
    if not fast_path_available(model):
        raise PlanningError("the compiled search implements only the built-in risk elements")
    ensure("tethered" if model.tether_model is not None else "free")
    p = model.params
    nb = np.ascontiguousarray(problem.neighbours, dtype=np.int64)
    start = problem.start
    combination = COMBINATION_CODES[model.combination]
    state_cost = model.log_survival_flat if model.combination == "probabilistic" else model.state_risk_flat
    fz = np.array(model.fuzzy if model.fuzzy is not None else [0.0] * 20, dtype=np.float64)
    # read-only, as the exact kernels' constant of the same name is to numba: one compiled
    # copy of the risk kernels serves both planners (a writable one compiled them twice)
    fz.setflags(write=False)
    codes = np.array([FAST_ELEMENTS[type(e)] for e in model.path_elements], dtype=np.int64)
    weights = np.array([float(w) for w in model.path_weights], dtype=np.float64)
    has_tether = model.tether_model is not None
    if has_tether:
        label = model.start(start)
        stack = tether_stack_rows(model.tether_model, label.stack)
        max_length = float(model.tether.max_length)
        bound = bound_arrays(model.tether_model, label)
    else:
        stack = np.zeros((1, 5), dtype=np.int64)
        max_length = 1.0
        bound = bound_arrays(None, None)
    grid = problem.grid
    coords = np.ascontiguousarray(np.array(np.unravel_index(np.arange(grid.size), grid.shape)).T, dtype=np.int64)
    return fast_kernels.directional_search(
        nb, np.ascontiguousarray(model.move_lengths, dtype=np.float64),
        np.ascontiguousarray(state_cost, dtype=np.float64), np.ascontiguousarray(problem.rewards, dtype=np.float64),
        float(problem.gamma), int(start), combination, codes, weights, float(model.path_weight_sum),
        float(p.w_state), float(p.w_path), float(p.risk_floor), float(p.path_hazard), fz, float(p.turns_ref),
        float(model.resolution), float(p.length_ref), float(p.contacts_ref), has_tether, max_length,
        np.ascontiguousarray(grid.blocked.ravel(), dtype=np.uint8), np.array(grid.shape, dtype=np.int64), coords,
        stack, bool(all_labels), *bound)


def bound_arrays(tm, label) -> tuple:
    """What bounds the tether in the compiled searches, for the model ``tm`` (None: no
    tether) and the start's label: ``(bound_i, laid, reserve, padded2, coords2, bound_rows)``.

    ``bound_i`` = (kind, axis, anchor's doubled coordinate along it): kind 0 in 2-D (the
    taut length is exact), 1 in 3-D (the bounding curve, ``laid`` metres at the start plus
    the route, held to the maximum with the way home: ``reserve`` metres plus the route,
    :meth:`planner.tether.TetherModel.home_bound`), 2 in a 3-D world extruded along
    ``axis`` (also the projection's taut string, lifted; no way home budgeted); then, for
    kind 2, the projection's occupancy with its blocked ring
    (:func:`planner.fast_kernels.tether_padded`), every vertex's projected cell and the
    bound's 2-D stack at the start (:func:`tether_stack_rows`); one-cell placeholders
    otherwise."""
    bound_i = np.zeros(3, dtype=np.int64)
    laid = reserve = 0.0
    padded2 = np.ones((1, 1), dtype=np.uint8)
    coords2 = np.zeros((1, 2), dtype=np.int64)
    rows = np.zeros((1, 5), dtype=np.int64)
    if tm is not None and not tm.exact:
        bound_i[0] = 1
        laid = float(label.bound.laid)
        reserve = float(label.bound.reserve)
        if tm.extruded_axis is not None:
            k = tm.extruded_axis
            plane = tm.plane
            bound_i[:] = (2, k, 2 * int(tm.anchor[k]))
            padded2 = np.ones((plane.shape[0] + 2, plane.shape[1] + 2), dtype=np.uint8)
            padded2[1:-1, 1:-1] = plane.blocked
            coords2 = np.ascontiguousarray(
                np.array(np.unravel_index(tm._plane_of, plane.shape)).T, dtype=np.int64)
            rows = tether_stack_rows(plane, label.bound.plane)
    return bound_i, laid, reserve, padded2, coords2, rows


def tether_stack_rows(tm, stack) -> np.ndarray:
    """A :class:`planner.tether.TetherModel` stack as the compiled kernels' rows, one per
    entry, anchor first: ``(cell id or -1, turn, doubled x, y, z)`` (a 2-D corner's cell id
    is -1 and its turn +1 / -1; a 3-D contact's turn is 0; z is 0 in 2-D)."""
    rows = np.zeros((len(stack), 5), dtype=np.int64)
    p2 = np.rint(tm.points(stack) * 2).astype(np.int64)
    for k, code in enumerate(stack):
        contact = k > 0 and tm.exact
        rows[k, 0] = -1 if contact else int(code)
        rows[k, 1] = tm._turn(code) if contact else 0
        rows[k, 2 : 2 + p2.shape[1]] = p2[k]
    return rows


def _expanded_supported(model: RiskModel) -> str | None:
    if model.combination != "weighted":
        return "the combination is not weighted"
    if model.tether_model is not None:
        return "the scene has a tether"
    if any(type(e) not in (Turns, Length) for e in model.path_elements):
        return "a path element other than turns and length is active"
    if any(getattr(type(model), m) is not getattr(RiskModel, m) for m in _MODEL_METHODS):
        return "the risk model's evaluator is overridden"
    return None


def expanded_graph(problem):
    """The expanded (vertex, direction) graph with additive edge weights.

    Returns
    -------
    graph : scipy.sparse.csr_matrix, shape (n * (D + 1), n * (D + 1))
        Edge ``(u, i) -> (v, d)`` between label ids ``u * (D + 1) + i`` and
        ``v * (D + 1) + d``, weight the risk the move adds (see the module docstring).
        Only labels that can exist have out-edges: the start's own label, and ``(u, i)``
        where ``u`` can be entered by move ``i``.
    source : int
        The start's own label id.
    offset : float
        Risk of the unit path (``w_state r(s_0) + risk_floor``), to add to distances.

    Raises
    ------
    PlanningError
        When the risk is not additive over the expanded graph (see the module docstring).
    """
    from scipy import sparse

    model = problem.risk_model
    why = _expanded_supported(model)
    if why is not None:
        raise PlanningError(f"the expanded-graph search does not apply: {why}")
    p = model.params
    nb = problem.neighbours
    n, D = nb.shape
    L = D + 1
    start = problem.start
    moves = problem.grid.moves
    # direction index of each move's opposite
    opposite = np.array([problem.grid.move_index(-m) for m in moves], dtype=np.int64)
    w_turn = w_len = 0.0
    for e, w in zip(model.path_elements, model.path_weights):
        if isinstance(e, Turns):
            w_turn = float(w)
        else:
            w_len = float(w)
    scale = float(p.w_path) / model.path_weight_sum if model.path_weight_sum > 0 else 0.0
    steps = model.move_lengths
    r = model.state_risk_flat
    # sources: (u, i) for every u enterable by move i, plus the start's own label
    enter = nb[:, opposite] >= 0  # (n, D): can u be entered by move i
    src_u, src_i = np.nonzero(enter)
    src_u = np.concatenate([src_u, [start]])
    src_i = np.concatenate([src_i, [D]])
    rows, cols, vals = [], [], []
    for d in range(D):
        v = nb[src_u, d]
        ok = v >= 0
        u, i, v = src_u[ok], src_i[ok], v[ok]
        turn = ((i != D) & (i != d)).astype(np.float64)
        weight = (float(p.w_state) * r[v] * steps[d]
                  + scale * (w_turn * turn / float(p.turns_ref)
                             + w_len * steps[d] * model.resolution / float(p.length_ref)))
        rows.append(u * L + i)
        cols.append(v * L + d)
        vals.append(weight)
    rows, cols, vals = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    graph = sparse.csr_matrix((vals, (rows, cols)), shape=(n * L, n * L))
    offset = float(p.w_state) * float(r[start]) + float(p.risk_floor)
    return graph, int(start * L + D), offset


def expanded_search(problem, all_labels: bool = False) -> tuple[list[int], dict]:
    """Alg. 2 + 3 on the expanded graph: scipy's Dijkstra, then the same selection over
    the simple tree paths, each scored by its additive risk (distance plus the unit
    path's risk). The returned plan is re-evaluated exactly by the caller. See the module docstring for
    when this equals :func:`directional_search`."""
    from scipy.sparse.csgraph import dijkstra

    from . import fast_kernels
    from .warmup import ensure

    ensure("free")
    model = problem.risk_model
    t0 = time.perf_counter()
    graph, source, offset = expanded_graph(problem)
    t1 = time.perf_counter()
    dist, pred = dijkstra(graph, directed=True, indices=source, return_predecessors=True)
    t2 = time.perf_counter()
    D = problem.neighbours.shape[1]
    pred = pred.astype(np.int64)
    pred[pred < 0] = -1
    labels, rewards = fast_kernels.expanded_lower_stage(dist, pred, D, problem.start,
                                                        np.ascontiguousarray(problem.rewards, dtype=np.float64),
                                                        float(problem.gamma), bool(all_labels))
    best = [problem.start]
    unit_u = float(problem.rewards[problem.start]) / model.risk(model.start(problem.start))
    if len(labels):
        utility = rewards / (dist[labels] + offset)
        k = int(np.argmax(utility))  # the first of equal maxima
        if utility[k] > unit_u:
            best = backtrack(pred, int(labels[k]), D + 1)
    stats = {"labels": int(np.isfinite(dist).sum()), "edges": int(graph.nnz), "build_s": t1 - t0,
             "dijkstra_s": t2 - t1, "search_s": time.perf_counter() - t0}
    return best, stats
