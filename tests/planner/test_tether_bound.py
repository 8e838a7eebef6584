"""The bound on the 3-D tether (docs/risk-model.md, "3-D: the bound"): its premises, that it
is never below the string kept taut (tests/tether_oracle3d.py), exact in extruded worlds,
resumable from a scene, and the one thing every planner and the route check hold the tether
to."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner import Problem, get_planner
from planner.errors import InfeasiblePath, SceneError
from planner.geometry import segment_cells
from planner.risk import RiskModel
from planner.route import route_problem
from planner.scene import scene_from_dict, scene_to_dict
from planner.tether import TetherModel, extruded_axis, merge_collinear
from tests.planner.test_tether_oracle3d import _walk
from tests.tether3d_compare import _box_world, _extruded_world
from tests.tether_oracle import HomotopyOracle
from tests.tether_oracle3d import Undetermined, taut_lengths_3d

#: A string kept taut is shorter than the curve it was pulled from; the oracle's lengths are
#: exact to rounding (its module docstring).
REL = 1e-9


def _scene(blocked, start, max_length, connectivity=26, anchor=None, contacts=(), bound_contacts=()):
    tether = {"max_length": max_length, "contacts": [list(c) for c in contacts],
              "bound_contacts": [list(c) for c in bound_contacts]}
    if anchor is not None:
        tether["anchor"] = list(anchor)
    return scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0,
                            "occupancy": np.asarray(blocked, dtype=int).tolist(), "start": list(start),
                            "connectivity": connectivity, "tether": tether})


# -- the premises of the proof ----------------------------------------------------------------
def test_the_bounding_curve_is_the_laid_polyline_then_the_route_and_is_free():
    """The bound's curve (TetherReplay.bound_contacts, anchor first, the route's last cell
    last) is the laid polyline followed by the route with collinear pieces merged: every
    piece free in the closed-box sense, and its length is the bound."""
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(30):
        blocked = _box_world(rng, (6, 6, 5), int(rng.integers(1, 5)))
        cells = _walk(blocked, rng, 25)
        if len(cells) < 4:
            continue
        tm = TetherModel(blocked, 1.0, cells[0], 1e3)
        contacts, route = cells[1:2], cells[2:]  # laid anchor -> cells[1] -> cells[2], then flown
        r = tm.replay(route, contacts)
        curve = [cells[0], *r.bound_contacts, route[-1]]
        for a, b in zip(curve[:-1], curve[1:]):
            assert not any(blocked[tuple(c)] for c in segment_cells(a, b))
            assert a != b
        # the same curve as the laid polyline and the route: the same vertices once merged
        assert curve == merge_collinear([cells[0], *contacts, *route])
        length = sum(math.dist(a, b) for a, b in zip(curve[:-1], curve[1:]))
        laid = math.dist(cells[0], cells[1]) + math.dist(cells[1], cells[2])
        flown = [sum(math.dist(a, b) for a, b in zip(route[:k], route[1:k + 1])) for k in range(len(route))]
        assert r.bounds[-1] == pytest.approx(length, rel=1e-12)
        assert r.bounds == pytest.approx([laid + f for f in flown], rel=1e-12)
        # and the estimate (the cell rule's polyline through some of those vertices) is never longer
        assert all(e <= b + 1e-9 for e, b in zip(r.lengths, r.bounds))
        checked += 1
    assert checked >= 20


def test_merging_keeps_every_turn_and_drops_only_straight_on_vertices():
    assert merge_collinear([(0, 0, 0), (1, 1, 0), (2, 2, 0), (2, 2, 0), (3, 3, 1)]) == [(0, 0, 0), (2, 2, 0),
                                                                                        (3, 3, 1)]
    # a way back along the same line is a turn (its length counts twice)
    assert merge_collinear([(0, 0, 0), (2, 0, 0), (1, 0, 0)]) == [(0, 0, 0), (2, 0, 0), (1, 0, 0)]
    assert merge_collinear([(1, 1, 1)]) == [(1, 1, 1)]


def _lines_uniform(blocked, axis):
    """Every line of cells along ``axis`` all blocked or all free, by brute force."""
    moved = np.moveaxis(blocked, axis, -1).reshape(-1, blocked.shape[axis])
    return all(line.all() or not line.any() for line in moved)


def test_extruded_worlds_are_detected_exactly():
    rng = np.random.default_rng(2)
    seen = {0: 0, 1: 0, 2: 0, None: 0}
    for trial in range(300):
        shape = tuple(int(x) for x in rng.integers(1, 6, 3))
        if trial % 3 == 0:
            blocked = rng.random(shape) < 0.3
        else:
            blocked = _extruded_world(rng, shape, 0.3, int(rng.integers(3)))
            if trial % 3 == 2:  # one cell flipped: usually no longer extruded
                blocked[tuple(int(rng.integers(n)) for n in shape)] ^= True
        axis = extruded_axis(blocked)
        expected = [k for k in (2, 0, 1) if _lines_uniform(blocked, k)]
        assert axis == (expected[0] if expected else None)
        seen[axis] += 1
    assert min(seen.values()) >= 10
    assert extruded_axis(np.zeros((4, 4), dtype=bool)) is None  # 2-D is exact anyway


# -- never below the string kept taut ------------------------------------------------------------
def _never_below(kind, seed, walks, moves, simple=True, stepwise=16):
    rng = np.random.default_rng(seed)
    cells_compared = 0
    ratios = []
    for _ in range(walks):
        if kind == "boxes":
            blocked = _box_world(rng, (6, 6, 5), int(rng.integers(1, 5)))
        else:
            blocked = rng.random((8, 8, 6)) < 0.15
        cells = _walk(blocked, rng, moves, revisit=not simple)
        if len(cells) < 3:
            continue
        try:
            kept = taut_lengths_3d(blocked, cells, stepwise=stepwise)
        except Undetermined:
            continue
        bounds = TetherModel(blocked, 1.0, cells[0], 1e3).replay(cells).bounds
        for k in range(1, len(cells)):
            assert bounds[k] >= kept[k] * (1 - REL), (blocked.tolist(), cells[: k + 1], bounds[k], kept[k])
            ratios.append(bounds[k] / kept[k])
            cells_compared += 1
    return cells_compared, ratios


def test_the_bound_is_never_below_the_string_kept_taut_in_box_worlds():
    """Floating boxes, bars and overhangs (the sets of tests/tether3d_compare.py): at every
    cell; docs/risk-model.md records the same check on 21,374 cells."""
    compared, _ = _never_below("boxes", 31, 6, 14)
    assert compared >= 60


@pytest.mark.slow
def test_the_bound_is_never_below_the_string_kept_taut_at_length():
    """Longer walks in both kinds of world (the oracle is the slow part: about 50 ms a cell;
    the 26,174 cells of docs/risk-model.md take ``python -m tests.tether3d_compare``)."""
    compared, ratios = _never_below("boxes", 32, 8, 24)
    more, more_ratios = _never_below("voxel", 33, 6, 24)
    assert compared + more >= 250 and min(ratios + more_ratios) >= 1 - REL


# -- exact in extruded worlds --------------------------------------------------------------------
def _unrolled(blocked, axis, anchor, cells):
    """sqrt(L_2D^2 + d^2) at every cell, L_2D from the 2-D homotopy oracle (tests/tether_oracle.py,
    nothing of planner.tether) on the projected route, consecutive repeats dropped."""
    keep = [a for a in range(3) if a != axis]
    oracle = HomotopyOracle(blocked.any(axis=axis))
    out = []
    proj = [tuple(anchor[a] for a in keep)]
    for c in cells:
        p = tuple(c[a] for a in keep)
        if p != proj[-1]:
            proj.append(p)
        flat = oracle.shortest(proj) if len(proj) > 1 else 0.0
        out.append(math.hypot(flat, c[axis] - anchor[axis]))
    return out


@pytest.mark.parametrize("axis", [2, 0])
def test_the_bound_is_exact_in_extruded_worlds(axis):
    """Pillars (extruded along z) and shelves (along x): the bound is the 2-D taut string
    of the projection unfolded over the offset, at every cell, including moves along the
    axis alone (a zero move in the projection), and the oracle's string kept taut agrees."""
    rng = np.random.default_rng(40 + axis)
    checked = bent = along = 0
    for walk in range(12):
        shape = (8, 8, 4) if axis == 2 else (5, 7, 6)
        blocked = _extruded_world(rng, shape, 0.35, axis)
        cells = _walk(blocked, rng, 20)
        if len(cells) < 3:
            continue
        tm = TetherModel(blocked, 1.0, cells[0], 1e3)
        assert tm.extruded_axis == axis
        r = tm.replay(cells)
        expected = _unrolled(blocked, axis, cells[0], cells)
        assert r.bounds == pytest.approx(expected, rel=REL, abs=1e-12)
        if walk < 4:  # the oracle is the slow part
            kept = taut_lengths_3d(blocked, cells, stepwise=4)
            assert r.bounds == pytest.approx(kept, rel=1e-7, abs=1e-12)
        checked += 1
        flown = [sum(math.dist(x, y) for x, y in zip(cells[:k], cells[1:k + 1])) for k in range(len(cells))]
        bent += any(b < f - 1e-9 for b, f in zip(r.bounds, flown))  # exact, below the general bound
        along += any(all(a[j] == b[j] for j in range(3) if j != axis) for a, b in zip(cells[:-1], cells[1:]))
    assert checked >= 10 and bent >= 5 and along >= 3


def test_a_2d_tether_is_its_own_bound():
    blocked = np.zeros((6, 6), dtype=bool)
    blocked[2, :4] = True
    tm = TetherModel(blocked, 1.0, (0, 2), 100.0)
    r = tm.replay([(0, 2), (1, 2), (1, 3), (1, 4), (2, 4), (3, 4), (3, 3), (3, 2)])
    assert r.bounds == r.lengths and r.bound_contacts == ()


# -- the floating bar, the worst case of the cell rule ---------------------------------------------
def test_the_bound_holds_round_a_floating_bar_where_the_estimate_is_short():
    from tests.planner.test_tether import _BAR_ROUTE

    blocked = np.zeros((6, 6, 5), dtype=bool)
    blocked[2:4, 3, 2] = True
    r = TetherModel(blocked, 1.0, _BAR_ROUTE[0], 1e3).replay(_BAR_ROUTE)
    kept = 7.9042898640  # the string kept taut at the end (test_tether.py's oracle run)
    assert r.lengths[-1] == pytest.approx(math.sqrt(5)) and r.lengths[-1] < kept  # the estimate
    flown = sum(math.dist(a, b) for a, b in zip(_BAR_ROUTE[:-1], _BAR_ROUTE[1:]))
    assert r.bounds[-1] == pytest.approx(flown, rel=1e-12) and r.bounds[-1] >= kept


# -- resuming from a scene ---------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["boxes", "pillars"])
def test_the_bound_resumes_from_the_bounding_curves_cells(kind):
    """A scene made where the vehicle is (``tether.contacts`` the estimate's cells,
    ``tether.bound_contacts`` the bounding curve's) gives the same bound on the rest of the
    route as the whole route replayed from the anchor."""
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(20):
        blocked = (_box_world(rng, (6, 6, 5), int(rng.integers(1, 5))) if kind == "boxes"
                   else _extruded_world(rng, (7, 7, 3), 0.3, 2))
        cells = _walk(blocked, rng, 24, revisit=False)
        if len(cells) < 8:
            continue
        tm = TetherModel(blocked, 1.0, cells[0], 1e3)
        whole = tm.replay(cells)
        cut = len(cells) // 2
        first = tm.replay(cells[: cut + 1])
        scene = _scene(blocked, cells[cut], 1e3, anchor=cells[0], contacts=first.scene_contacts,
                       bound_contacts=first.bound_contacts)
        assert scene_from_dict(scene_to_dict(scene)).tether == scene.tether
        t = scene.tether
        rest = TetherModel.for_scene(scene).replay(cells[cut:], t.contacts, bound_contacts=t.bound_polyline)
        assert rest.bounds == pytest.approx(whole.bounds[cut:], rel=1e-12)
        assert rest.lengths == pytest.approx(whole.lengths[cut:], rel=1e-12)  # the estimate goes on too
        # the planner's evaluator starts there as well
        ev = RiskModel(scene).evaluate(cells[cut:])
        assert ev.tether_bound == pytest.approx(whole.bounds[cut:], rel=1e-12)
        checked += 1
    assert checked >= 8


def test_the_scene_checks_bound_contacts():
    blocked = np.zeros((5, 5, 3), dtype=bool)
    blocked[2, 2, :] = True
    with pytest.raises(SceneError, match="bound_contacts"):
        _scene(blocked, (4, 4, 1), 50.0, anchor=(0, 0, 1), bound_contacts=[(2, 2, 1)])  # blocked
    with pytest.raises(SceneError, match="tether"):
        _scene(blocked, (4, 4, 1), 50.0, anchor=(0, 0, 1), bound_contacts=[(4, 0, 1), (0, 4, 1)])  # through the pillar
    floating = np.zeros((5, 5, 3), dtype=bool)
    floating[2, 2, 2] = True  # not extruded: the bound is the bounding curve
    with pytest.raises(SceneError, match="bound at the start is already 12.000 m"):
        _scene(floating, (4, 0, 1), 10.0, anchor=(0, 0, 1), bound_contacts=[(4, 0, 1), (0, 0, 1)])
    with pytest.raises(SceneError, match="3-D scenes only"):
        scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0, "occupancy": ["...", "..."],
                         "start": [0, 0], "tether": {"max_length": 5, "bound_contacts": [[1, 1]]}})
    with pytest.raises(SceneError, match="tether.bound_contacts"):
        scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0, "occupancy": [[[0]]],
                         "start": [0, 0, 0], "tether": {"max_length": 5, "bound_contacts": 3}})
    scene = _scene(floating, (4, 0, 1), 10.0, anchor=(0, 0, 1), bound_contacts=[(4, 4, 1)])
    assert RiskModel(scene).start().tether_bound == pytest.approx(4 * math.sqrt(2) + 4)
    # in an empty room (extruded along every axis) the bound is exact: the straight string
    empty = _scene(np.zeros((5, 5, 3), dtype=bool), (4, 0, 1), 10.0, anchor=(0, 0, 1), bound_contacts=[(4, 4, 1)])
    assert RiskModel(empty).start().tether_bound == pytest.approx(4.0)
    moved = scene.with_start((3, 0, 1), contacts=[])
    assert moved.tether.bound_contacts == ()  # it ended at the old start


# -- what the planners and the route check hold the tether to ------------------------------------
def _bar_scene(max_length):
    """A floating bar in a small room and a route round it: the estimate stays short
    (the cell rule lifts the string off the bar), the flown length does not."""
    blocked = np.zeros((6, 6, 5), dtype=bool)
    blocked[2:4, 3, 2] = True
    return _scene(blocked, (0, 1, 3), max_length, anchor=(0, 1, 3))


def test_evaluate_refuses_a_path_whose_bound_is_over_the_limit():
    from tests.planner.test_tether import _BAR_ROUTE

    path = list(dict.fromkeys(_BAR_ROUTE))[:12]  # a simple prefix
    model = RiskModel(_bar_scene(1e3))
    ev = model.evaluate(path)
    assert max(ev.tether_length) < max(ev.tether_bound)
    limit = 0.5 * (max(ev.tether_length) + max(ev.tether_bound))
    with pytest.raises(InfeasiblePath, match="bound"):
        RiskModel(_bar_scene(limit)).evaluate(path)
    tight = RiskModel(_bar_scene(limit))
    label = tight.start()
    for a, b in zip(path[:-1], path[1:]):
        d = tight.grid.move_index(np.subtract(b, a))
        label = tight.extend(label, tight.grid.index(b), d)
        if label is None:
            break
    assert label is None


def test_the_route_check_holds_a_3d_tether_to_its_bound():
    from tests.planner.test_tether import _BAR_ROUTE

    cells = list(dict.fromkeys(_BAR_ROUTE))[:12]
    ev = RiskModel(_bar_scene(1e3)).evaluate(cells)
    limit = 0.5 * (max(ev.tether_length) + max(ev.tether_bound))
    scene = _bar_scene(limit)
    points = [scene.cell_to_world(c) for c in cells]
    assert "tether's bound would reach" in route_problem(scene, points)
    # flown already: the bounding curve so far counts
    far = _bar_scene(1e3)
    r = TetherModel.for_scene(far).replay(cells[:6])
    here = [far.cell_to_world(c) for c in cells[5:7]]
    free = route_problem(_bar_scene(r.bounds[-1] + 1.5), here, contacts=r.scene_contacts,
                         bound_contacts=r.bound_contacts, returning=True)
    assert free == ""
    assert "bound would reach" in route_problem(_bar_scene(r.bounds[-1] + 0.5), here, contacts=r.scene_contacts,
                                                bound_contacts=r.bound_contacts, returning=True)


def test_a_plan_carries_the_bound_and_the_estimate_at_every_cell():
    from mission.render import tether_line
    from planner.risk import TETHER_3D_NOTE

    scene = _bar_scene(20.0)
    problem = Problem(scene)
    path = [(0, 1, 3), (1, 2, 3), (1, 3, 2), (1, 4, 3)]
    plan = problem.plan_from_vertices([problem.grid.index(c) for c in path], "approx")
    t = plan.to_dict()["tether"]
    assert set(t) == {"length_bound", "length_estimate", "max_length", "bound", "reserve", "way_home", "home_bound"}
    assert {len(t[k]) for k in ("length_bound", "length_estimate", "way_home", "home_bound")} == {len(path)}
    assert t["bound"] == "route" and t["max_length"] == 20.0 and t["reserve"] == 0.0
    assert t["length_bound"][-1] == pytest.approx(math.sqrt(2) + math.sqrt(2) + math.sqrt(2))
    assert t["way_home"][-1] == pytest.approx(3 * math.sqrt(2))  # back along the path
    assert t["home_bound"] == [b + w for b, w in zip(t["length_bound"], t["way_home"])]
    assert t["length_estimate"] == plan.evaluation.tether_length
    assert {r["element"]: r.get("note") for r in plan.breakdown}["tether_length"] == TETHER_3D_NOTE
    assert tether_line(t).startswith("tether     bound 4.243 m + way home 4.243 m = 8.485 m (limit 20 m, laid + "
                                     "route), estimate ")
    flat = scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0, "occupancy": ["....", "...."],
                            "start": [0, 0], "tether": {"max_length": 5}})
    p2 = Problem(flat)
    plan2 = p2.plan_from_vertices([p2.grid.index(c) for c in [(0, 0), (1, 1), (1, 2)]], "approx")
    assert plan2.tether["length_bound"] == plan2.tether["length_estimate"] and plan2.tether["bound"] == "exact"
    assert plan2.tether["reserve"] == 0.0 and "home_bound" not in plan2.tether  # the way back needs no budget
    assert tether_line(plan2.tether) == "tether     2.236 m (limit 5 m), exact"  # taut: straight
    assert "tether" not in Problem(scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0,
                                                    "occupancy": ["..."], "start": [0, 0]})).plan_from_vertices(
        [0], "approx").to_dict()


def _tight_scenes():
    """3-D scenes whose tether the bound holds in: random clutter (the route's length counts)
    and extruded worlds (exact), small enough for exact to finish."""
    from tests.helpers import random_scene

    out = []
    for seed in range(6):
        scene = random_scene(seed, (4, 4, 3), 26, obstacles=0.2, tether=1.0 + 0.2 * seed)
        out.append(scene)
        b = np.broadcast_to(scene.blocked.any(axis=2, keepdims=True), scene.blocked.shape)
        if not b[tuple(scene.start)]:
            data = scene_to_dict(scene)
            data["occupancy"] = b.astype(int).tolist()
            out.append(scene_from_dict(data))
    return out


@pytest.mark.slow
def test_the_compiled_and_python_engines_hold_the_tether_to_the_same_bound():
    """With tethers short enough for the bound to refuse moves, the compiled searches give
    the Python engines' plans (approx and exact, the same nodes), every plan within the
    bound; extruded worlds among them (their bound on its own stack in the kernels)."""
    extruded = constrained = 0
    for scene in _tight_scenes():
        problem = Problem(scene)
        model = problem.risk_model
        a = get_planner("approx", engine="compiled").solve(problem)
        b = get_planner("approx-python").solve(problem)
        assert (a.cells, a.risk) == (b.cells, b.risk)
        e = get_planner("exact", engine="compiled").solve(problem)
        f = get_planner("exact", engine="python").solve(problem)
        assert (e.cells, e.risk, e.stats["nodes"]) == (f.cells, f.risk, f.stats["nodes"])
        for plan in (a, e):
            assert max(plan.tether["length_bound"]) <= scene.tether.max_length + 1e-9
            assert max(plan.tether.get("home_bound", [0.0])) <= scene.tether.max_length + 1e-9
        extruded += model.tether_model.extruded_axis is not None
        # moves the estimate allows and the bound refuses
        start = model.start()
        for d, v in enumerate(problem.neighbours[problem.start]):
            if v >= 0 and model.extend(start, int(v), d) is None:
                constrained += 1
        loose = RiskModel(scene_from_dict({**scene_to_dict(scene), "tether": {"max_length": 1e3}}))
        constrained += a.cells != get_planner("approx-python").solve(Problem(loose.scene, loose)).cells
    assert extruded >= 3 and constrained >= 3


def test_the_exact_planner_leaves_out_cells_beyond_the_bounds_reach():
    """bnb's out_of_reach in 3-D: the laid polyline plus the shortest route from the start is
    over the limit there, so no feasible path reaches them."""
    from planner.bnb import _Bounder

    scene = _bar_scene(3.0)
    problem = Problem(scene)
    bounder = _Bounder(problem)
    far = np.flatnonzero(bounder.out_of_reach & ~scene.blocked.ravel())
    assert len(far) > 0
    start = np.array(scene.start)
    coords = np.array(np.unravel_index(far, scene.shape)).T
    # the straight distance from the anchor would leave most of them in
    assert (np.linalg.norm(coords - start, axis=1) <= 3.0).sum() > 0
    plan = get_planner("exact", engine="python").solve(problem)
    assert not set(problem.grid.index(c) for c in plan.cells) & set(far.tolist())


@pytest.mark.slow
def test_the_compiled_bound_steps_match_the_tether_model():
    """fast_kernels.tether_plane_step / bound_lift / tether_rows_into on random walks in
    extruded worlds (moves along the axis alone included), against TetherModel.bound_length,
    bitwise: the bound's 2-D string on its own nodes, sharing the arrays with another stack."""
    from planner import fast_kernels as fk
    from planner.fast import bound_arrays

    steps = pushes = 0
    rng = np.random.default_rng(9)
    for trial in range(16):
        axis = (2, 0, 1)[trial % 3]
        blocked = _extruded_world(rng, (6, 5, 4), 0.3, axis)
        cells = _walk(blocked, rng, 30)
        if len(cells) < 3:
            continue
        scene = _scene(blocked, cells[0], 1e3, anchor=cells[0])
        model = RiskModel(scene)
        tm = model.tether_model
        label = model.start()
        bound_i, laid, reserve, padded2, coords2, rows = bound_arrays(tm, label)
        assert reserve == 0.0
        assert tuple(bound_i[:2]) == (fk.BOUND_EXTRUDED, axis)
        half = 0.5 * tm.resolution
        cap = 4
        point, below, cum = np.zeros(cap, np.int64), np.zeros(cap, np.int64), np.zeros(cap)
        depth, turn, p2 = np.zeros(cap, np.int64), np.zeros(cap, np.int64), np.zeros((cap, 3), np.int64)
        point[0] = 7  # another stack's node first: the bound's start at an offset
        n_nodes, top = fk.tether_rows_into(rows, 1, point, below, cum, depth, turn, p2, half)
        assert below[1] == -1
        push_p2, push_turn = np.zeros((64, 2), np.int64), np.zeros(64, np.int64)
        coords = np.array(np.unravel_index(np.arange(blocked.size), blocked.shape)).T
        ids = [tm.index(c) for c in cells]
        route = 0.0
        for u, v in zip(ids[:-1], ids[1:]):
            step = math.dist(coords[u], coords[v])
            label = model.extend(label, v, model.grid.move_index(coords[v] - coords[u]))
            route = route + step
            new_top, n_push, flat, _ = fk.tether_plane_step(padded2, p2, turn, below, cum, depth, top,
                                                           2 * coords2[u, 0], 2 * coords2[u, 1], 2 * coords2[v, 0],
                                                           2 * coords2[v, 1], push_p2, push_turn, half)
            bound = min(laid + route * tm.resolution, fk.bound_lift(flat, 2 * coords[v, axis], bound_i[2], half))
            assert bound == label.tether_bound
            point, below, cum, depth, turn, p2, top, n_nodes = fk.tether_push(
                point, below, cum, depth, turn, p2, n_nodes, new_top, n_push, u, push_p2, push_turn, coords2, True,
                half)
            assert depth[top] == len(label.bound.plane) - 1
            steps += 1
            pushes += n_push
    assert steps >= 200 and pushes >= 20


# -- the way home (the bound is the route: 3-D, not extruded) ------------------------------------
def _corridor(max_length, reserve=0.0, connectivity=6):
    """A 5 x 2 x 2 room (1 m cells) with one cell blocked under the ceiling, so not extruded:
    the bound is the route. The best view is 4 m from the start along the floor."""
    blocked = np.zeros((5, 2, 2), dtype=bool)
    blocked[2, 1, 1] = True
    rewards = np.full(blocked.shape, 0.05)
    rewards[:, 0, 0] = [0.05, 0.1, 0.2, 0.3, 1.0]
    return scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0, "occupancy": blocked.astype(int).tolist(),
                            "rewards": rewards.tolist(), "start": [0, 0, 0], "connectivity": connectivity,
                            "tether": {"max_length": max_length, "reserve": reserve}})


_FLOOR = [(0, 0, 0), (1, 0, 0), (2, 0, 0), (3, 0, 0), (4, 0, 0)]


def _plans(problem, bruteforce=True):
    """Every engine's plan (bruteforce only where it is quick: the simple paths of a 26-connected
    room with a long tether number half a million)."""
    plans = {"approx": get_planner("approx", engine="compiled").solve(problem),
             "approx-python": get_planner("approx-python").solve(problem),
             "approx-reference": get_planner("approx-reference").solve(problem),
             "exact": get_planner("exact", engine="compiled").solve(problem),
             "exact-python": get_planner("exact", engine="python").solve(problem)}
    if bruteforce:
        plans["bruteforce"] = get_planner("bruteforce").solve(problem)
    return plans


@pytest.mark.slow
@pytest.mark.parametrize("connectivity", [6, 26])
def test_a_path_that_fits_out_but_not_back_is_refused_by_every_engine(connectivity):
    """4 m out along the floor fits a 6 m tether by the bound, out and back (8 m) does not: every
    engine, compiled and Python, refuses it and returns the same plan, whose bound with the way
    home is within the limit; with a longer tether they all fly there."""
    from planner.greedy import greedy_plan
    from tests.helpers import oracle_risk

    loose, tight = _corridor(20.0, connectivity=connectivity), _corridor(6.0, connectivity=connectivity)
    assert TetherModel.for_scene(tight).bound_kind == "route"
    for name, plan in _plans(Problem(loose), bruteforce=connectivity == 6).items():
        assert plan.cells == _FLOOR, name
    assert greedy_plan(Problem(loose)).cells == _FLOOR
    ev = RiskModel(loose).evaluate(_FLOOR)
    assert ev.tether_bound[-1] == 4.0 and ev.tether_way_home[-1] == 4.0 and ev.tether_home_bound[-1] == 8.0
    # the tight scene: out fits (4 <= 6), out and back does not (8 > 6)
    with pytest.raises(InfeasiblePath, match="with the way home would be 8.000 m"):
        RiskModel(tight).evaluate(_FLOOR)
    assert oracle_risk(tight, _FLOOR) == math.inf and oracle_risk(tight, _FLOOR[:4]) < math.inf
    model = RiskModel(tight)
    label = model.start()
    for a, b in zip(_FLOOR[:-1], _FLOOR[1:]):
        label = model.extend(label, model.grid.index(b), model.grid.move_index(np.subtract(b, a)))
        if b != _FLOOR[-1]:
            assert label is not None and label.home_bound == 2 * b[0]
    assert label is None
    problem = Problem(tight)
    plans = _plans(problem)
    first = plans["approx-python"]
    for name, plan in plans.items():
        assert (plan.cells, plan.risk) == (first.cells, first.risk), name
        assert max(plan.tether["home_bound"]) <= 6.0 + 1e-9 and _FLOOR[-1] not in plan.cells
    assert plans["exact"].stats["nodes"] == plans["exact-python"].stats["nodes"]
    assert first.cells == _FLOOR[:4] and first.tether["home_bound"][-1] == 6.0  # the limit, exactly
    assert greedy_plan(problem) is None  # the best view is out of reach there and back
    # a reserve owed at the start takes its share
    owed = Problem(_corridor(6.0, reserve=1.5, connectivity=connectivity))
    plans = _plans(owed)
    for name, plan in plans.items():
        assert plan.cells == _FLOOR[:3], name
        assert plan.tether["reserve"] == 1.5 and plan.tether["way_home"] == [1.5, 2.5, 3.5]
        assert plan.tether["home_bound"] == [1.5, 3.5, 5.5]


def test_the_route_check_budgets_the_way_home_out_but_not_back():
    """route_problem on the way out holds the bound with the way home to the limit (the
    service's check before take-off); the way home itself (returning=True) only its bound.
    A route out whose return would fail is refused before it is flown."""
    scene = _corridor(6.0)
    world = [scene.cell_to_world(c) for c in _FLOOR]
    problem = route_problem(scene, world)
    assert problem.startswith("flown back home from leg 4, the tether's bound would reach 8.00 m "
                              "(bound 4.00 m + way home 4.00 m), over its maximum length of 6 m"), problem
    assert route_problem(scene, world, returning=True) == ""  # by its bound alone it fits
    out = TetherModel.for_scene(scene).replay(_FLOOR)
    back = route_problem(scene, world[::-1], contacts=out.scene_contacts, bound_contacts=out.bound_contacts,
                         returning=True)
    assert "tether's bound would reach 8.00 m" in back  # the return it would have stranded the vehicle on
    # 3 m out: out and back is 6 m, the limit, and the return then passes its own check
    assert route_problem(scene, world[:4]) == ""
    out = TetherModel.for_scene(scene).replay(_FLOOR[:4])
    assert out.home_bounds[-1] == 6.0 and out.reserve == 3.0
    assert route_problem(scene, world[3::-1], contacts=out.scene_contacts, bound_contacts=out.bound_contacts,
                         returning=True) == ""
    # the reserve: the scene's at the start, or given
    assert "way home 3.50 m" in route_problem(scene, world[:4], reserve=0.5)
    assert "way home 3.50 m" in route_problem(_corridor(6.0, reserve=0.5), world[:4])
    assert route_problem(_corridor(6.0, reserve=0.5), world[:4], reserve=0.0) == ""
    assert "not a length" in route_problem(scene, world[:2], reserve=-1.0)


@pytest.mark.parametrize("kind", ["boxes", "pillars"])
def test_the_reserve_from_a_replay_resumes_the_way_home(kind):
    """A scene made where the vehicle is, with the replay's ``bound_contacts`` and ``reserve``,
    gives the rest of the route the same bound with the way home as the whole route from
    the anchor; in an extruded world no reserve is needed (0)."""
    rng = np.random.default_rng(5)
    checked = 0
    for _ in range(20):
        blocked = (_box_world(rng, (6, 6, 5), int(rng.integers(1, 5))) if kind == "boxes"
                   else _extruded_world(rng, (7, 7, 3), 0.3, 2))
        cells = _walk(blocked, rng, 24, revisit=False)
        if len(cells) < 8:
            continue
        tm = TetherModel(blocked, 1.0, cells[0], 1e3)
        whole = tm.replay(cells)
        cut = len(cells) // 2
        first = tm.replay(cells[: cut + 1])
        if tm.bound_kind == "extruded":
            assert first.reserve == 0.0 and whole.home_bounds == whole.bounds
        else:
            flown = sum(math.dist(a, b) for a, b in zip(cells[:cut], cells[1 : cut + 1]))
            assert first.reserve == pytest.approx(flown, rel=1e-12)
        start = _scene(blocked, cells[0], 1e3)
        scene = start.with_start(cells[cut], contacts=first.scene_contacts, bound_contacts=first.bound_contacts,
                                 reserve=first.reserve)
        assert scene.tether.reserve == first.reserve
        assert scene_from_dict(scene_to_dict(scene)).tether == scene.tether
        t = scene.tether
        rest = TetherModel.for_scene(scene).replay(cells[cut:], t.contacts, bound_contacts=t.bound_polyline,
                                                   reserve=t.reserve)
        assert rest.home_bounds == pytest.approx(whole.home_bounds[cut:], rel=1e-12)
        assert rest.reserve == pytest.approx(whole.reserve, rel=1e-12)
        ev = RiskModel(scene).evaluate(cells[cut:])
        assert ev.tether_home_bound == pytest.approx(whole.home_bounds[cut:], rel=1e-12)
        checked += 1
    assert checked >= 8


@pytest.mark.slow
def test_a_replan_in_flight_keeps_the_way_home():
    """Flown 2 m out, then planned again from there with the replay's reserve: the new plan
    goes only as far as the whole trip out and back allows (3 m on a 6 m tether), as the
    plan from home would have."""
    home = _corridor(6.0)
    flown = TetherModel.for_scene(home).replay(_FLOOR[:3])
    scene = home.with_start(_FLOOR[2], contacts=flown.scene_contacts, bound_contacts=flown.bound_contacts,
                            reserve=flown.reserve)
    assert (scene.tether.reserve, scene.tether.bound_contacts) == (2.0, ())  # straight from the anchor
    for name, plan in _plans(Problem(scene)).items():
        assert plan.cells == _FLOOR[2:4], name
        assert plan.tether["home_bound"] == [4.0, 6.0]
    # further out than the way home allows: no scene to plan in
    gone = TetherModel.for_scene(home).replay(_FLOOR[:5])
    with pytest.raises(SceneError, match="tether.reserve"):
        home.with_start(_FLOOR[4], contacts=gone.scene_contacts, bound_contacts=gone.bound_contacts,
                        reserve=gone.reserve)
    moved = scene.with_start(_FLOOR[1], contacts=[])
    assert moved.tether.reserve == 0.0  # it was owed from the old start


def test_the_scene_checks_the_reserve():
    with pytest.raises(SceneError, match="tether.reserve"):
        _corridor(6.0, reserve=-0.5)
    with pytest.raises(SceneError, match="tether.reserve"):
        _corridor(6.0, reserve="far")
    with pytest.raises(SceneError, match="could not come back"):
        _corridor(6.0, reserve=6.5)
    with pytest.raises(SceneError, match="3-D scenes only"):
        scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0, "occupancy": ["...", "..."],
                         "start": [0, 0], "tether": {"max_length": 5, "reserve": 1.0}})
    flat = scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0, "occupancy": ["...", "..."],
                            "start": [0, 0], "tether": {"max_length": 5, "reserve": 0}})
    assert flat.tether.reserve == 0.0 and "reserve" not in scene_to_dict(flat)["tether"]
    assert scene_to_dict(_corridor(6.0, reserve=0.5))["tether"]["reserve"] == 0.5


def test_2d_and_extruded_tethers_need_no_way_home():
    """Retracing a route gives the string it had at every cell on the way out in 2-D and in
    extruded worlds: the check is the bound itself, a reserve there changes nothing."""
    blocked = np.zeros((5, 2, 2), dtype=bool)
    blocked[2, 1, :] = True  # a full-height pillar: extruded
    rewards = np.full(blocked.shape, 0.05)
    rewards[:, 0, 0] = [0.05, 0.1, 0.2, 0.3, 1.0]
    data = {"format": "vantage.scene/1", "resolution": 1.0, "occupancy": blocked.astype(int).tolist(),
            "rewards": rewards.tolist(), "start": [0, 0, 0], "connectivity": 6, "tether": {"max_length": 4.5}}
    pillar = scene_from_dict(data)
    owed = scene_from_dict({**data, "tether": {"max_length": 4.5, "reserve": 3.0}})
    assert TetherModel.for_scene(pillar).bound_kind == "extruded"
    for scene in (pillar, owed):
        ev = RiskModel(scene).evaluate(_FLOOR)
        assert ev.tether_home_bound == ev.tether_bound and ev.tether_reserve == 0.0
        plan = get_planner("approx-python").solve(Problem(scene))
        assert plan.cells == _FLOOR and "home_bound" not in plan.tether
        world = [scene.cell_to_world(c) for c in _FLOOR]
        assert route_problem(scene, world) == route_problem(scene, world, returning=True) == ""
    r = TetherModel.for_scene(owed).replay(_FLOOR, reserve=3.0)
    assert r.reserve == 0.0 and r.home_bounds == r.bounds and set(r.ways_home) == {0.0}
    flat = TetherModel(np.zeros((5, 2), dtype=bool), 1.0, (0, 0), 10.0).replay([(0, 0), (1, 0), (2, 1)])
    assert flat.reserve == 0.0 and flat.home_bounds == flat.bounds
