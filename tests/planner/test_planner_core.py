"""Contract tests of the planner core: risk model, evaluator, planners, bundled scenes."""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mission.scenes import load_scene
from planner import Problem, RiskModel, get_planner, greedy_plan, plan_scene, scene_from_dict
from planner.bruteforce import count_simple_paths
from planner.errors import InfeasiblePath
from planner.geometry import line_cells, point_polyline_distance, point_segment_distance
from planner.risk import PathElement
from tests.helpers import oracle_risk, oracle_utility, random_scene, random_walk

EXACT = ["bruteforce", "exact"]
ALL = ["bruteforce", "exact", "approx", "approx-reference"]
SLOW = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
#: pytest-timeout is a hang guard: in a fresh clone the first of these tests in a worker
#: compiles every exact-planner kernel variant cold (100-200 s on an idle 2-core machine), and
#: beside a CPU hog it once ran over the suite's 300 s
COLD = pytest.mark.timeout(900)


class _Fig4Cost(PathElement):
    """A path element whose level depends on the number of cells: the paper's Fig. 4
    risks (5 to reach vertex 2, 8 to reach vertex 3 via 2) with w_path = 10."""

    name = "fig4_cost"
    weight = "w_turn"
    unit = "cells"
    LEVELS = (0.0, 0.5, 0.8)

    def initial(self, start, stack, tether_length):
        return 1

    def step(self, state, ctx):
        return state + 1

    def measure(self, state):
        return float(state)

    def risk(self, state):
        return self.LEVELS[min(state, 3) - 1]


@pytest.mark.parametrize("name", ["bruteforce", "exact", "approx", "approx-reference"])
def test_inverse_utility_example_from_the_paper(name):
    # Fig. 4: going to vertex 2 has risk 5 and reward 5 (inverse utility 1); going on to
    # vertex 3 has risk 8 and reward 16 (inverse utility 0.5), so the longer path wins.
    scene = scene_from_dict({
        "format": "vantage.scene/1", "resolution": 1.0, "occupancy": ["..."], "start": [0, 0],
        "connectivity": 4, "gamma": 1.0, "rewards": [[0, 5, 11]],
        "risk": {"w_state": 0, "w_path": 10, "risk_floor": 1e-12},
    })
    model = RiskModel(scene, path_elements=("fig4_cost",))
    assert model.evaluate([(0, 0), (0, 1)]).risk == pytest.approx(5.0)
    assert model.evaluate([(0, 0), (0, 1), (0, 2)]).risk == pytest.approx(8.0)
    plan = get_planner(name).solve(Problem(scene, risk_model=model))
    assert plan.cells == [(0, 0), (0, 1), (0, 2)]
    assert plan.reward == 16 and plan.risk / plan.reward == pytest.approx(0.5)


@pytest.mark.parametrize("combination", ["weighted", "probabilistic", "fuzzy"])
@pytest.mark.parametrize("conn,shape,tether", [(4, (4, 4), None), (8, (4, 5), 3.0), (6, (3, 3, 3), None),
                                               (26, (3, 3, 2), 2.5), (18, (3, 3, 2), None)])
def test_evaluate_matches_independent_oracle(conn, shape, tether, combination):
    rng = np.random.default_rng(7)
    for seed in range(6):
        scene = random_scene(seed, shape, conn, tether=tether, combination=combination)
        model = RiskModel(scene)
        for _ in range(5):
            path = random_walk(scene, rng)
            expected = oracle_risk(scene, path)
            if math.isinf(expected):
                with pytest.raises(InfeasiblePath):
                    model.evaluate(path)
                continue
            ev = model.evaluate(path)
            assert ev.risk == pytest.approx(expected, rel=1e-12)
            assert sum(r["contribution"] for r in ev.breakdown) == pytest.approx(ev.risk, rel=1e-12)


@pytest.mark.parametrize("combination", ["weighted", "probabilistic", "fuzzy"])
def test_incremental_equals_whole_path_and_elements_never_decrease(combination):
    rng = np.random.default_rng(3)
    for seed, (shape, conn) in enumerate([((5, 5), 8), ((6, 4), 4), ((3, 4, 3), 26), ((3, 3, 3), 6)] * 4):
        scene = random_scene(seed, shape, conn, tether=3.0 if seed % 2 else None, combination=combination)
        model = RiskModel(scene)
        grid = scene.grid
        for _ in range(4):
            path = random_walk(scene, rng, max_len=15)
            label = model.start()
            previous_levels = model.path_levels(label)
            previous_risk = model.risk(label)
            for k in range(1, len(path)):
                d = grid.move_index(np.subtract(path[k], path[k - 1]))
                label = model.extend(label, grid.index(path[k]), d)
                if label is None:  # tether over its limit: whole-path evaluation agrees
                    with pytest.raises(InfeasiblePath):
                        model.evaluate(path[: k + 1])
                    break
                whole = model.evaluate(path[: k + 1])
                assert model.risk(label) == whole.risk  # exactly, not approximately
                assert model.breakdown(label) == whole.breakdown
                levels = model.path_levels(label)
                assert all(b >= a for a, b in zip(previous_levels, levels))
                assert model.risk(label) >= previous_risk
                previous_levels, previous_risk = levels, model.risk(label)


def _all_simple_paths_best(scene):
    """Independent exact answer: networkx enumerates, the oracle scores."""
    g = scene.grid.to_networkx()
    start = tuple(scene.start)
    best = oracle_utility(scene, [start])
    for target in g.nodes:
        if target == start:
            continue
        for path in nx.all_simple_paths(g, start, target):
            u = oracle_utility(scene, [tuple(c) for c in path])
            best = max(best, u)
    return best


@COLD
@SLOW
@given(seed=st.integers(0, 10_000), case=st.sampled_from([((3, 4), 4, None), ((3, 3), 8, None),
                                                          ((4, 3), 4, 2.0), ((2, 2, 2), 6, None),
                                                          ((2, 2, 2), 26, None), ((3, 3), 8, 1.6)]),
       combination=st.sampled_from(["weighted", "probabilistic", "fuzzy"]))
@pytest.mark.slow
def test_exact_planners_reach_the_independent_optimum(seed, case, combination):
    shape, conn, tether = case
    scene = random_scene(seed, shape, conn, tether=tether, combination=combination)
    expected = _all_simple_paths_best(scene)
    for name in EXACT:
        plan = plan_scene(scene, name)
        assert plan.utility == pytest.approx(expected, rel=1e-9), name
        assert oracle_utility(scene, plan.cells) == pytest.approx(plan.utility, rel=1e-9)
        assert plan.stats["proven"] is True


@COLD
@SLOW
@given(seed=st.integers(0, 10_000), case=st.sampled_from([((4, 4), 4, None), ((3, 3), 8, 2.5),
                                                          ((2, 2, 2), 26, None), ((4, 3), 4, 2.0)]),
       all_labels=st.booleans())
def test_approx_never_beats_exact_and_matches_reference(seed, case, all_labels):
    shape, conn, tether = case
    scene = random_scene(seed, shape, conn, tether=tether)
    problem = Problem(scene)
    exact = get_planner("exact").solve(problem)
    fast = get_planner("approx", all_labels=all_labels).solve(problem)
    ref = get_planner("approx-reference", all_labels=all_labels).solve(problem)
    assert fast.utility <= exact.utility * (1 + 1e-12)
    assert fast.cells == ref.cells and fast.risk == ref.risk and fast.utility == ref.utility
    assert oracle_utility(scene, fast.cells) == pytest.approx(fast.utility, rel=1e-9)


@pytest.mark.parametrize("name", ALL)
def test_unit_path_wins_when_the_start_is_the_best_viewpoint(name):
    scene = scene_from_dict({
        "format": "vantage.scene/1", "resolution": 1.0, "occupancy": ["....", ".#..", "...."],
        "start": [1, 0], "connectivity": 8, "rewards": [[0, 0.1, 0, 0], [1.0, 0, 0.1, 0], [0, 0.1, 0, 0.1]],
    })
    plan = plan_scene(scene, name)
    assert plan.cells == [(1, 0)]
    assert plan.utility == pytest.approx(oracle_utility(scene, [(1, 0)]))


@pytest.mark.parametrize("name", ALL)
def test_one_cell_wide_corridor_goes_to_its_rewarding_end(name):
    # Only one simple path to each cell: approx and exact must agree, and the known
    # best is the far end when only the end is rewarding and the corridor is straight.
    scene = scene_from_dict({
        "format": "vantage.scene/1", "resolution": 1.0,
        "occupancy": ["#######", ".......", "#######"], "start": [1, 0], "connectivity": 8,
        "rewards": [[0] * 7, [0, 0, 0, 0, 0, 0, 5], [0] * 7],
    })
    plan = plan_scene(scene, name)
    assert plan.cells == [(1, j) for j in range(7)]
    assert plan.stats is not None


@pytest.mark.parametrize("name", ALL)
def test_every_plan_is_a_simple_legal_path_scored_honestly(name):
    for seed in range(4):
        scene = random_scene(seed, (3, 4), 8, tether=2.5)
        plan = plan_scene(scene, name)
        RiskModel(scene).check_path(plan.cells)
        assert plan.cells[0] == tuple(scene.start)
        assert plan.utility == pytest.approx(oracle_utility(scene, plan.cells), rel=1e-9)
        assert np.allclose(plan.points, [scene.cell_to_world(c) for c in plan.cells])


def test_count_matches_networkx_all_simple_paths():
    for seed, (shape, conn) in enumerate([((4, 4), 4), ((3, 4), 8), ((2, 2, 3), 26), ((3, 3, 2), 18)]):
        scene = random_scene(seed, shape, conn)
        g = scene.grid.to_networkx()
        start = tuple(scene.start)
        expected = sum(sum(1 for _ in nx.all_simple_paths(g, start, t)) for t in g.nodes if t != start)
        assert count_simple_paths(Problem(scene)) == expected


def test_paper_grid_sizes_count():
    # The brief: about 154 thousand simple paths from a corner of an empty 5x5 grid.
    scene = scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0, "occupancy": ["....."] * 5,
                             "start": [0, 0], "connectivity": 4})
    assert 150_000 < count_simple_paths(Problem(scene)) < 160_000


def test_diagonal_moves_never_cut_a_blocked_corner():
    scene = scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0, "occupancy": ["..", "#."],
                             "start": [0, 0], "connectivity": 8})
    assert not scene.grid.legal_step((0, 0), (1, 1))
    with pytest.raises(InfeasiblePath):
        RiskModel(scene).evaluate([(0, 0), (1, 1)])


def test_demo_plan_avoids_the_narrow_passage_to_the_best_viewpoint():
    scene = load_scene("demo-2d")
    q = scene.viewpoint_quality
    best = tuple(int(c) for c in np.unravel_index(np.argmax(q), q.shape))
    # The best viewpoint sits in the pocket between the two western obstacles ...
    pocket = {(x, y) for x in range(1, 8) for y in (7, 8) if not scene.blocked[x, y]}
    passage = {(0, y) for y in range(3, 12)}  # ... behind the passage along the west wall
    assert best in pocket
    assert scene.blocked[1, 4:7].all() and scene.blocked[1, 9:12].all()
    plan = plan_scene(scene, "approx")
    assert not set(plan.cells) & (pocket | passage)
    assert plan.cells[-1] != best and q[plan.cells[-1]] < q[best]
    # The greedy choice: the minimum-risk path to the best viewpoint. With a reward only
    # there, approx's lower stage must return exactly that path.
    greedy = greedy_plan(Problem(scene))
    assert greedy.cells[-1] == best
    assert set(greedy.cells) & (pocket | passage)
    greedy_utility = oracle_utility(scene, greedy.cells)
    assert greedy_utility < plan.utility


@pytest.mark.slow
def test_3d_demo_plans_a_legal_path():
    scene = load_scene("demo-3d")
    plan = plan_scene(scene, "approx")
    RiskModel(scene).check_path(plan.cells)
    assert plan.utility > oracle_utility(scene, [tuple(scene.start)])


@pytest.mark.slow
@pytest.mark.parametrize("combination", ["weighted", "fuzzy"])
def test_greedy_is_the_minimum_risk_path_to_the_best_cell(combination):
    for seed in range(5 if combination == "weighted" else 2):  # the exhaustive check is the cost
        scene = random_scene(seed, (3, 4), 8, tether=3.0, combination=combination)
        problem = Problem(scene)
        greedy = greedy_plan(problem)
        q = problem.rewards
        best = scene.grid.cell(int(np.argmax(q)))
        if greedy is None:  # unreachable: no legal path ends there
            g = scene.grid.to_networkx()
            assert best not in g or not nx.has_path(g, tuple(scene.start), best) or best == tuple(scene.start)
            continue
        assert greedy.cells[-1] == best
        assert greedy.risk == pytest.approx(oracle_risk(scene, greedy.cells))
        # no simple path to that cell is less risky than ... at least the exhaustive minimum
        g = scene.grid.to_networkx()
        least = min(oracle_risk(scene, [tuple(c) for c in p]) for p in nx.all_simple_paths(g, tuple(scene.start), best))
        assert greedy.risk >= least * (1 - 1e-12)
        # and the literal Alg. 2 oracle, asked the same one-hot question, picks the same path
        import dataclasses

        one_hot = np.zeros(scene.shape)
        one_hot[best] = 1.0
        ref = plan_scene(dataclasses.replace(scene, rewards=one_hot, poi=None), "approx-reference")
        assert ref.cells == greedy.cells


@pytest.mark.parametrize("shape", [(30, 40), (12, 10, 6), (5, 7)])
def test_both_line_of_sight_engines_equal_the_vectorised_oracle(shape, monkeypatch):
    """The compiled kernel and the numpy engine (small grids in a process without the
    kernel) give the oracle's answer; line_of_sight takes each where it should."""
    import sys

    from planner import reward
    from tests.helpers import oracle_line_of_sight

    rng = np.random.default_rng(len(shape) + shape[0])
    for density in (0.05, 0.2):
        blocked = rng.random(shape) < density
        for _ in range(3):
            target = rng.random(len(shape)) * (np.array(shape) - 1)
            expected = oracle_line_of_sight(blocked, target)
            assert expected.any()
            for numpy_samples in (10**9, 0):  # every grid to numpy (no kernel loaded) / to the kernel
                monkeypatch.setattr(reward, "_NUMPY_SAMPLES", numpy_samples)
                if numpy_samples:
                    monkeypatch.delitem(sys.modules, "planner.los_kernel", raising=False)
                assert (reward.line_of_sight(blocked, target) == expected).all(), numpy_samples
                assert ("planner.los_kernel" in sys.modules) == (numpy_samples == 0)
            # once the kernel is loaded it takes every grid, however small
            monkeypatch.setattr(reward, "_NUMPY_SAMPLES", 10**9)
            assert reward._kernel_loaded()
            assert (reward.line_of_sight(blocked, target) == expected).all()


def test_line_cells_steps_one_cell_at_a_time_and_clips_to_the_grid():
    rng = np.random.default_rng(7)
    for _ in range(300):
        ndim = int(rng.integers(2, 4))
        a, b = (tuple(int(v) for v in rng.integers(-12, 12, ndim)) for _ in range(2))
        line = line_cells(a, b)
        assert line[0] == a and line[-1] == b
        assert len(line) == max(abs(p - q) for p, q in zip(a, b)) + 1
        assert all(max(abs(p - q) for p, q in zip(u, v)) == 1 for u, v in zip(line, line[1:]))
        # every cell lies within half a cell of the straight line (per axis)
        for c in line:
            assert point_segment_distance(a, b, c) <= 0.5 * math.sqrt(ndim) + 1e-9
        shape = tuple(int(v) for v in rng.integers(1, 8, ndim))
        inside = [c for c in line if all(0 <= v < n for v, n in zip(c, shape))]
        assert line_cells(a, b, shape) == inside
        assert line_cells(a, b, shape, limit=2) == inside[:2]


def test_point_distances_match_dense_sampling():
    rng = np.random.default_rng(8)
    for _ in range(200):
        points = rng.uniform(-5, 5, (int(rng.integers(1, 5)), 2))
        p = rng.uniform(-6, 6, 2)
        samples = (np.concatenate([a + np.linspace(0, 1, 2001)[:, None] * (b - a)
                                   for a, b in zip(points[:-1], points[1:])]) if len(points) > 1 else points)
        dense = float(np.min(np.linalg.norm(samples - p, axis=1)))
        got = point_polyline_distance(points, p)
        assert got <= dense + 1e-12 and math.isclose(got, dense, abs_tol=0.01)
    assert point_segment_distance((1.0, 1.0), (1.0, 1.0), (4.0, 5.0)) == 5.0  # a segment of no length


def test_small_map_distance_transform_is_bitwise_scipys():
    """obstacle_distance skips importing scipy on small maps (a faster first plan): its
    own transform must give exactly scipy's numbers, 1-D to 3-D, sparse to dense."""
    from scipy import ndimage

    from planner.risk import _edt_small

    rng = np.random.default_rng(7)
    for shape in [(1, 6), (5, 7), (16, 16), (40, 31), (9, 8, 7), (20, 3, 11)]:
        for p in (0.02, 0.3, 0.9):
            mask = np.pad(rng.random(shape) > p, 1, constant_values=False)
            assert np.array_equal(_edt_small(mask), ndimage.distance_transform_edt(mask)), (shape, p)
