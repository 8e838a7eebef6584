"""The compiled approximate planner returns exactly the plans of the Python ones.

``approx`` (compiled) against ``approx-reference`` (the literal Alg. 2 + 3 oracle) and
``approx-python`` (the incremental evaluator): same cells, and risk and utility equal
bitwise, on random 2-D and 3-D scenes of every connectivity, with and without a tether,
for both combinations and both lower-stage variants. Plus: the compiled geometry against
planner/geometry.py, the fall-back for custom risk elements, and the expanded-graph
search where it is documented to be equivalent.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner import Problem, RiskModel, get_planner
from planner.errors import PlanningError
from planner.fast import fast_path_available
from planner.risk import PathElement
from planner.scene import encode_occupancy
from planner.tether import TetherModel
from tests.helpers import oracle_utility, random_scene

SETTINGS = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# (shape, connectivity, tether max length in metres or None); small enough for the
# quadratic reference
SMALL = [((4, 4), 4, None), ((4, 4), 4, 2.0), ((4, 5), 8, None), ((4, 5), 8, 2.5),
         ((3, 3, 2), 6, None), ((3, 3, 2), 6, 1.6), ((3, 3, 2), 18, None), ((3, 3, 2), 18, 2.0),
         ((3, 3, 3), 26, None), ((3, 3, 3), 26, 2.0)]
# larger, against the Python incremental planner
MEDIUM = [((8, 8), 4, 4.0), ((8, 8), 8, None), ((8, 8), 8, 3.5), ((5, 5, 3), 6, 3.0),
          ((4, 4, 3), 18, None), ((4, 4, 3), 26, 2.5), ((4, 5, 3), 26, None)]


def _same(a, b):
    assert a.cells == b.cells
    assert a.risk == b.risk and a.utility == b.utility and a.reward == b.reward


@SETTINGS
@given(seed=st.integers(0, 100_000), case=st.sampled_from(SMALL),
       combination=st.sampled_from(["weighted", "probabilistic", "fuzzy"]), all_labels=st.booleans(),
       obstacles=st.sampled_from([0.0, 0.15, 0.3]))
def test_compiled_equals_reference(seed, case, combination, all_labels, obstacles):
    shape, conn, tether = case
    scene = random_scene(seed, shape, conn, obstacles=obstacles, tether=tether, combination=combination)
    problem = Problem(scene)
    fast = get_planner("approx", all_labels=all_labels).solve(problem)
    assert fast.stats["engine"] == "compiled"
    _same(fast, get_planner("approx-reference", all_labels=all_labels).solve(problem))
    assert oracle_utility(scene, fast.cells) == pytest.approx(fast.utility, rel=1e-9)


@SETTINGS
@given(seed=st.integers(0, 100_000), case=st.sampled_from(MEDIUM),
       combination=st.sampled_from(["weighted", "probabilistic", "fuzzy"]), all_labels=st.booleans(),
       gamma=st.sampled_from([0.0, 0.9, 1.0]))
def test_compiled_equals_python_incremental(seed, case, combination, all_labels, gamma):
    shape, conn, tether = case
    scene = random_scene(seed, shape, conn, obstacles=0.2, tether=tether, combination=combination, gamma=gamma)
    problem = Problem(scene)
    fast = get_planner("approx", all_labels=all_labels).solve(problem)
    slow = get_planner("approx-python", all_labels=all_labels).solve(problem)
    _same(fast, slow)
    assert fast.stats["labels"] == slow.stats["labels"]
    assert fast.stats["relaxations"] == slow.stats["relaxations"]


def test_ties_keep_the_label_closed_first():
    # An empty grid with uniform rewards: many paths tie exactly in risk; the plans must
    # still be the same (the same closing order and strict improvement).
    from planner import scene_from_dict

    for conn, occupancy in ((8, ["......"] * 6), (4, ["......"] * 6)):
        scene = scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0, "occupancy": occupancy,
                                 "start": [2, 2], "connectivity": conn, "rewards": [[1.0] * 6] * 6})
        problem = Problem(scene)
        for all_labels in (False, True):
            _same(get_planner("approx", all_labels=all_labels).solve(problem),
                  get_planner("approx-reference", all_labels=all_labels).solve(problem))


class _Detour(PathElement):
    """A custom element the compiled search does not know: it must fall back."""

    name = ""  # unregistered: only used through an explicit element list
    weight = "w_turn"
    unit = "steps"

    def initial(self, start, stack, tether_length):
        return 0

    def step(self, state, ctx):
        return state + 1

    def measure(self, state):
        return float(state)

    def risk(self, state):
        return min(1.0, state / 20)


def test_custom_path_element_falls_back_to_python():
    scene = random_scene(5, (5, 5), 8, tether=3.0)
    model = RiskModel(scene)
    model.path_elements = [*model.path_elements, _Detour(model)]
    model.path_weights = [*model.path_weights, 1.0]
    model.path_weight_sum = sum(model.path_weights)
    assert not fast_path_available(model)
    problem = Problem(scene, model)
    plan = get_planner("approx").solve(problem)
    assert plan.stats["engine"] == "python"
    _same(plan, get_planner("approx-reference").solve(problem))
    assert fast_path_available(RiskModel(scene))


@pytest.mark.slow
def test_compiled_geometry_matches_the_tether_model():
    from planner import fast_kernels as fk

    rng = np.random.default_rng(11)
    for shape in ((9, 7), (5, 6, 4)):
        blocked = rng.random(shape) < 0.2
        tm = TetherModel(blocked, 1.0, (0,) * len(shape), 100.0)
        flat = blocked.ravel().astype(np.uint8)
        dims = np.array(shape, dtype=np.int64)
        strides = np.array([int(np.prod(shape[k + 1:])) for k in range(len(shape))], dtype=np.int64)
        n = blocked.size
        for _ in range(400):
            a, b, c = (int(x) for x in rng.integers(0, n, 3))
            ca, cb, cc = (np.array(tm.cell(x), dtype=np.int64) for x in (a, b, c))
            assert fk._segment_blocked(flat, dims, strides, ca, cb) == (not tm.segment_free(a, b))
            assert fk._segment_blocked(flat, dims, strides, cb, ca) == (not tm.segment_free(a, b))
            assert fk._triangle_blocked(flat, dims, strides, ca, cb, cc) == (not tm.triangle_free(a, b, c))


@pytest.mark.slow
def test_compiled_tether_sweep_matches_the_tether_model():
    """fast_kernels.tether_sweep on an array stack (node_below[k] = k - 1), the way a
    depth-first search would call it, against TetherModel.step and .length, bitwise."""
    from planner import fast_kernels as fk
    from planner.fast import tether_stack_rows
    from tests.helpers import random_walk

    steps = 0
    for seed in range(40):
        shape, conn = ((9, 7), 8) if seed % 2 else ((8, 8), 4)
        scene = random_scene(seed, shape, conn, obstacles=0.25, tether=1e3)
        tm = TetherModel.for_scene(scene)
        pad = np.ones((shape[0] + 2, shape[1] + 2), dtype=np.uint8)
        pad[1:-1, 1:-1] = scene.blocked
        cells = random_walk(scene, np.random.default_rng(seed), max_len=30)
        stack = tm.initial(tm.index(cells[0]))
        rows = tether_stack_rows(tm, stack)
        cap = 64
        p2 = np.zeros((cap, 3), np.int64)
        turn = np.zeros(cap, np.int64)
        below = np.arange(-1, cap - 1, dtype=np.int64)
        p2[: len(rows)] = rows[:, 2:]
        turn[: len(rows)] = rows[:, 1]
        top = len(rows) - 1
        push_p2 = np.zeros((32, 2), np.int64)
        push_turn = np.zeros(32, np.int64)
        for a, b in zip(cells[:-1], cells[1:]):
            stack = tm.step(stack, tm.index(a), tm.index(b))
            base, n_push = fk.tether_sweep(pad, p2, turn, below, top, 2 * a[0], 2 * a[1], 2 * b[0], 2 * b[1],
                                           push_p2, push_turn)
            p2[base + 1 : base + 1 + n_push, :2] = push_p2[:n_push]
            turn[base + 1 : base + 1 + n_push] = push_turn[:n_push]
            top = base + n_push
            expect = tether_stack_rows(tm, stack)
            assert top + 1 == len(expect)
            assert (p2[: top + 1] == expect[:, 2:]).all() and (turn[: top + 1] == expect[:, 1]).all()
            length = 0.0
            pts = [*p2[: top + 1], np.array([2 * b[0], 2 * b[1], 0])]
            for x, y in zip(pts[:-1], pts[1:]):
                length = length + fk.tether_piece(x[0], x[1], x[2], y[0], y[1], y[2], 0.5 * tm.resolution)
            assert length == tm.length(stack, tm.index(b))
            steps += 1
    assert steps >= 300



def _chain(node_p2, node_turn, node_below, top):
    rows = []
    while top >= 0:
        rows.append((int(node_turn[top]), *(int(x) for x in node_p2[top])))
        top = node_below[top]
    return rows[::-1]


@pytest.mark.slow
def test_compiled_tether_step_functions_match_the_tether_model():
    """fast_kernels.tether_init / tether_step / tether_push, the three functions a compiled
    search steps the tether with (approx's here, exact's branch and bound), on random walks
    in 2-D (the taut string) and 3-D (the cell rule), against TetherModel.step, .length and
    .contacts, bitwise; the node arrays start full, so every push grows them, and every
    earlier label's node chain must still be its stack at the end (nodes are shared)."""
    from planner import fast_kernels as fk
    from planner.fast import tether_stack_rows
    from tests.helpers import random_walk

    steps = pushes = 0
    for seed in range(24):
        shape, conn = (((9, 7), 8), ((8, 8), 4), ((5, 6, 4), 26))[seed % 3]
        scene = random_scene(seed, shape, conn, obstacles=0.25, tether=1e3)
        tm = TetherModel.for_scene(scene)
        blocked = np.ascontiguousarray(scene.blocked.ravel(), dtype=np.uint8)
        dims = np.array(shape, dtype=np.int64)
        strides = np.array([int(np.prod(shape[k + 1:])) for k in range(len(shape))], dtype=np.int64)
        coords = np.ascontiguousarray(np.array(np.unravel_index(np.arange(blocked.size), shape)).T, dtype=np.int64)
        exact = len(shape) == 2
        padded = fk.tether_padded(blocked, dims) if exact else np.ones((1, 1), np.uint8)
        half = 0.5 * tm.resolution
        cells = random_walk(scene, np.random.default_rng(seed), max_len=30)
        vertices = [tm.index(c) for c in cells]
        stack = tm.initial(vertices[0])
        rows = tether_stack_rows(tm, stack)
        cap = len(rows)
        point, below, cum = np.empty(cap, np.int64), np.empty(cap, np.int64), np.empty(cap)
        depth, turn, p2 = np.empty(cap, np.int64), np.zeros(cap, np.int64), np.zeros((cap, 3), np.int64)
        n_nodes, top, tlen, contacts = fk.tether_init(rows, vertices[0], point, below, cum, depth, turn, p2, coords,
                                                      half)
        assert (n_nodes, top) == (len(rows), len(rows) - 1)
        assert tlen == tm.length(stack, vertices[0]) and contacts == tm.contacts(stack)
        caches = [np.full(16, -1, np.int64), np.zeros(16, np.int8), 0, np.full(16, -1, np.int64),
                  np.zeros(16, np.int8), 0]
        push_p2, push_turn = np.zeros((64, 2), np.int64), np.zeros(64, np.int64)
        labels = [(stack, top)]
        for u, v in zip(vertices[:-1], vertices[1:]):
            stack = tm.step(stack, u, v)
            (new_top, n_push, tlen, contacts, *caches) = fk.tether_step(
                top, u, v, point, below, cum, depth, turn, p2, *caches, blocked, dims, strides, coords, padded,
                push_p2, push_turn, exact, half)
            assert tlen == tm.length(stack, v) and contacts == tm.contacts(stack)
            point, below, cum, depth, turn, p2, top, n_nodes = fk.tether_push(
                point, below, cum, depth, turn, p2, n_nodes, new_top, n_push, u, push_p2, push_turn, coords, exact,
                half)
            expect = tether_stack_rows(tm, stack)
            assert _chain(p2, turn, below, top) == [tuple(int(x) for x in r[1:]) for r in expect]
            assert depth[top] == len(expect) - 1 and cum[top] + fk.tether_piece(
                *p2[top], *(2 * coords[v]), *([0] if exact else []), half) == tm.length(stack, v)
            labels.append((stack, top))
            steps += 1
            pushes += n_push
        for stack, top in labels:
            expect = tether_stack_rows(tm, stack)
            assert _chain(p2, turn, below, top) == [tuple(int(x) for x in r[1:]) for r in expect]
    assert steps >= 300 and pushes >= 30

def _unsaturated(scene, seed):
    """A risk model whose turn and length levels never saturate on these small grids, with
    the state risk perturbed so that no two paths tie in risk."""
    model = RiskModel(scene)
    model.params = dataclasses.replace(model.params, turns_ref=1000.0, length_ref=1000.0)
    for e in model.path_elements:
        e.params = model.params
    noise = np.random.default_rng(seed).random(model.state_risk_flat.shape) * 0.3
    model.state_risk_flat = np.clip(model.state_risk_flat * 0.7 + noise, 0.0, 1.0)
    return model


def _maze(seed, cells, connectivity):
    """A perfect maze (its free cells form a tree) on a grid of ``2 * cells + 1`` per axis,
    from a random depth-first walk; the start at the first room. In a tree every label
    that a simple path reaches has a simple least-weight walk: the case where the
    expanded-graph search is documented to equal the directional one."""
    from planner import scene_from_dict

    rng = np.random.default_rng(seed)
    shape = tuple(2 * c + 1 for c in cells)
    blocked = np.ones(shape, dtype=bool)
    ndim = len(cells)
    first = (0,) * ndim
    blocked[tuple(2 * c + 1 for c in first)] = False
    stack, seen = [first], {first}
    while stack:
        room = stack[-1]
        options = []
        for axis in range(ndim):
            for step in (-1, 1):
                nxt = tuple(c + (step if a == axis else 0) for a, c in enumerate(room))
                if all(0 <= c < n for c, n in zip(nxt, cells)) and nxt not in seen:
                    options.append(nxt)
        if not options:
            stack.pop()
            continue
        nxt = options[int(rng.integers(len(options)))]
        wall = tuple(r + n + 1 for r, n in zip(room, nxt))
        blocked[wall] = False
        blocked[tuple(2 * c + 1 for c in nxt)] = False
        seen.add(nxt)
        stack.append(nxt)
    rewards = np.round(rng.random(shape), 3)
    return scene_from_dict({"format": "vantage.scene/1", "resolution": 0.5, "occupancy": encode_occupancy(blocked),
                            "start": [1] * ndim, "connectivity": connectivity, "rewards": rewards.tolist()})


def _expanded_distances(problem):
    from scipy.sparse.csgraph import dijkstra

    from planner.fast import expanded_graph

    graph, source, offset = expanded_graph(problem)
    return dijkstra(graph, directed=True, indices=source) + offset


@SETTINGS
@given(seed=st.integers(0, 100_000), case=st.sampled_from([((6, 6), 4), ((6, 6), 8), ((3, 4, 3), 6),
                                                          ((3, 3, 3), 18), ((3, 3, 3), 26)]))
@pytest.mark.slow
def test_expanded_graph_is_a_relaxation_of_the_directional_search(seed, case):
    from planner.fast import label_risks

    shape, conn = case
    scene = random_scene(seed, shape, conn, obstacles=0.1)
    problem = Problem(scene, _unsaturated(scene, seed))
    risk = label_risks(problem)
    reached = np.isfinite(risk)
    assert (_expanded_distances(problem)[reached] <= risk[reached] * (1 + 1e-12)).all()
    plan = get_planner("approx", expanded_graph=True).solve(problem)
    RiskModel(scene).check_path(plan.cells)  # always a legal simple path


@SETTINGS
@given(seed=st.integers(0, 100_000), case=st.sampled_from([((5, 5), 4), ((5, 5), 8), ((3, 3, 2), 6),
                                                          ((3, 2, 2), 26)]),
       all_labels=st.booleans())
@pytest.mark.slow
def test_expanded_graph_equals_directional_search_on_trees(seed, case, all_labels):
    from planner.fast import label_risks

    cells, conn = case
    scene = _maze(seed, cells, conn)
    problem = Problem(scene, _unsaturated(scene, seed))
    risk = label_risks(problem)
    reached = np.isfinite(risk)
    assert np.allclose(_expanded_distances(problem)[reached], risk[reached], rtol=1e-12, atol=0)
    directional = get_planner("approx", all_labels=all_labels).solve(problem)
    expanded = get_planner("approx", all_labels=all_labels, expanded_graph=True).solve(problem)
    assert expanded.stats["engine"] == "expanded-graph"
    assert expanded.cells == directional.cells
    assert expanded.utility == directional.utility


def test_expanded_graph_refuses_non_additive_risk():
    for tether, combination in ((3.0, "weighted"), (None, "probabilistic")):
        scene = random_scene(1, (4, 4), 8, tether=tether, combination=combination)
        with pytest.raises(PlanningError, match="expanded-graph"):
            get_planner("approx", expanded_graph=True).solve(Problem(scene))
