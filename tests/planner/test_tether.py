"""The tether replay (:meth:`planner.tether.TetherModel.replay`) and the model of a scene's
tether (:meth:`TetherModel.for_scene`) against the loop each caller used to write."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mission.scenes import load_scene
from planner.tether import TetherModel
from tests.helpers import random_scene, random_walk


def _loop(tm: TetherModel, ids, contacts=()):
    """The stepping as planner/risk.py, planner/route.py and the service wrote it."""
    stack = tm.initial(ids[0], contacts)
    lengths, counts = [tm.length(stack, ids[0])], [len(stack) - 1]
    for a, b in zip(ids[:-1], ids[1:]):
        stack = tm.step(stack, a, b)
        lengths.append(tm.length(stack, b))
        counts.append(len(stack) - 1)
    return stack, lengths, counts


def _taut_length(tm: TetherModel, stack, vehicle) -> float:
    """anchor -> contacts -> vehicle, from the points (not TetherModel.length)."""
    pts = [*tm.points(stack), np.array(tm.cell(vehicle), dtype=float)]
    return sum(float(np.linalg.norm(b - a)) for a, b in zip(pts[:-1], pts[1:])) * tm.resolution


@pytest.mark.parametrize("shape,conn", [((6, 6), 8), ((7, 5), 4), ((4, 4, 3), 6)])
def test_replay_equals_the_stepping_loop(shape, conn):
    walks = 0
    for seed in range(25):
        scene = random_scene(seed, shape, conn, obstacles=0.25, tether=4.0)
        tm = TetherModel.for_scene(scene)
        cells = random_walk(scene, np.random.default_rng(seed), max_len=15)
        stack, lengths, counts = _loop(tm, [tm.index(c) for c in cells])
        replay = tm.replay(cells)
        flat = tm.replay([tm.index(c) for c in cells], flat=True)
        for r in (replay, flat):
            assert r.stack == stack
            assert r.lengths == pytest.approx(lengths)
            assert list(r.counts) == counts
            assert r.longest == pytest.approx(max(lengths))
            assert np.array_equal(r.contact_points, tm.points(stack)[1:])
        assert replay.lengths[-1] == pytest.approx(_taut_length(tm, replay.stack, tm.index(cells[-1])))
        walks += len(cells) > 1
    assert walks >= 20  # the walks really moved


def test_replay_starts_from_the_given_contacts():
    blocked = np.zeros((5, 5), dtype=bool)
    blocked[2, 1:4] = True
    tm = TetherModel(blocked, 1.0, (0, 2), 10.0)
    given = [(1, 4)]  # the tether bends at the wall's corner
    r = tm.replay([(3, 4), (4, 3)], given)
    stack, lengths, counts = _loop(tm, [tm.index((3, 4)), tm.index((4, 3))], [tm.index((1, 4))])
    assert r.stack == stack and list(r.counts) == counts and r.lengths == pytest.approx(lengths)
    # laid around the wall's end: taut, it bends at the wall's corner (1.5, 3.5)
    assert r.counts[0] == 1 and r.contact_points[0].tolist() == [1.5, 3.5]
    assert r.lengths[0] == pytest.approx(math.dist((0, 2), (1.5, 3.5)) + math.dist((1.5, 3.5), (3, 4)))


def test_for_scene_is_the_scene_tether_and_takes_another_occupancy():
    scene = load_scene("demo-2d")
    t = scene.tether
    tm = TetherModel.for_scene(scene)
    assert tm.anchor == tuple(t.anchor) and tm.max_length == float(t.max_length)
    assert tm.resolution == float(scene.resolution) and tm.blocked is scene.blocked
    free = np.zeros_like(scene.blocked)
    assert TetherModel.for_scene(scene, free).blocked is free


def test_replay_refuses_an_empty_route_and_an_unknown_shape():
    blocked = np.zeros((5, 5), dtype=bool)
    blocked[2, 1:4] = True
    tm = TetherModel(blocked, 1.0, (0, 2), 10.0)
    with pytest.raises(ValueError, match="at least one cell"):
        tm.replay([])
    with pytest.raises(ValueError, match="blocked cell"):  # straight through the wall
        tm.replay([(4, 2)])
    with pytest.raises((ValueError, IndexError)):
        tm.replay([(9, 9)])
    # around the wall: the tether wraps at its corner and unwinds on the way back
    out = [(0, 2), (1, 4), (2, 4), (3, 4), (4, 3), (4, 2)]
    r = tm.replay(out + out[-2::-1])
    assert max(r.counts) >= 1 and r.counts[-1] == 0
    assert r.longest > math.dist((0, 2), (4, 2))
    assert r.lengths[-1] == pytest.approx(0.0)


# -- the taut string (issue 15) ----------------------------------------------------------------

#: The issue's example: 6x6, 1 m cells, the wall ``####..`` across row 2, anchored at the
#: start (0, 2); 4-connected, up the near side of the wall, around its end and down the far
#: side. The cell model said 8.36 m (contacts at the cells (1, 4) and (3, 4), the first
#: recorded where the straight tether to (2, 4) only grazes the wall's corner).
WALL_PATH = [(0, 2), (1, 2), (1, 3), (1, 4), (2, 4), (3, 4), (3, 3), (3, 2), (3, 1), (3, 0), (4, 0)]


def _wall_model():
    blocked = np.zeros((6, 6), dtype=bool)
    blocked[2, :4] = True
    return TetherModel(blocked, 1.0, (0, 2), 100.0)


def test_the_wall_example_is_the_taut_string():
    tm = _wall_model()
    r = tm.replay(WALL_PATH)
    # anchor -> corner (1.5, 3.5) -> corner (2.5, 3.5) -> (4, 0): 3/sqrt 2 + 1 + sqrt(58)/2
    taut = 3 / math.sqrt(2) + 1 + math.sqrt(58) / 2
    assert r.lengths[-1] == pytest.approx(taut, rel=1e-12)
    assert round(r.lengths[-1], 2) == 6.93
    assert r.contact_points.tolist() == [[1.5, 3.5], [2.5, 3.5]]
    # at (2, 4) the straight tether from (0, 2) only grazes the corner (1.5, 3.5): no contact
    k = WALL_PATH.index((2, 4))
    assert r.counts[k] == 0 and r.lengths[k] == pytest.approx(math.dist((0, 2), (2, 4)))
    # it wraps on the next step, when the string turns into the wall
    assert r.counts[k + 1] == 1


def test_the_wall_example_was_8_36_m_on_cells():
    # the cell polyline the replay keeps for scene files is the old model's stack
    tm = _wall_model()
    r = tm.replay(WALL_PATH)
    assert r.scene_contacts == ((1, 4), (3, 4))
    cells = [(0, 2), *r.scene_contacts, (4, 0)]
    old = sum(math.dist(a, b) for a, b in zip(cells[:-1], cells[1:]))
    assert round(old, 2) == 8.36


def test_running_along_a_face_is_no_contact():
    # along the wall's far face, then past its end: the string lies on the face, no contact
    blocked = np.zeros((5, 6), dtype=bool)
    blocked[2, 1:4] = True
    tm = TetherModel(blocked, 1.0, (1, 0), 100.0)
    r = tm.replay([(1, 0), (1, 1), (1, 2), (1, 3), (1, 4), (1, 5)])
    assert max(r.counts) == 0
    r = tm.replay([(1, 0), (1, 1), (1, 2), (1, 3), (1, 4), (2, 4), (3, 4)])
    assert r.contact_points.tolist() == [[1.5, 3.5]]


def _random_cases(shapes, seeds, max_len):
    from tests.helpers import random_scene, random_walk

    for shape, conn in shapes:
        for seed in seeds:
            scene = random_scene(seed, shape, conn, obstacles=0.25, tether=1e3)
            yield scene, random_walk(scene, np.random.default_rng(seed), max_len=max_len)


@pytest.mark.parametrize("shape,conn", [((6, 6), 4), ((6, 6), 8), ((7, 5), 4), ((8, 8), 8)])
def test_taut_length_equals_the_homotopy_oracle(shape, conn):
    from tests.tether_oracle import HomotopyOracle

    compared = 0
    for scene, cells in _random_cases([(shape, conn)], range(20), 22):
        tm = TetherModel.for_scene(scene)
        oracle = HomotopyOracle(scene.blocked)
        r = tm.replay(cells)
        for k in range(1, len(cells)):
            ref = oracle.shortest(cells[: k + 1]) * scene.resolution
            assert r.lengths[k] == pytest.approx(ref, rel=1e-9), (scene.blocked.tolist(), cells[: k + 1])
            compared += 1
    assert compared >= 80  # the walks really moved


def test_the_oracle_tells_the_classes_apart():
    from tests.tether_oracle import HomotopyOracle

    blocked = np.zeros((6, 6), dtype=bool)
    blocked[2, 1:4] = True  # a hole: the wall no longer touches the border
    oracle = HomotopyOracle(blocked)
    over = [(0, 2), (1, 2), (1, 3), (1, 4), (2, 4), (3, 4), (3, 3), (3, 2), (3, 1), (3, 0), (4, 0)]
    under = [(0, 2), (1, 2), (1, 1), (1, 0), (2, 0), (3, 0), (4, 0)]
    assert oracle.shortest(over) == pytest.approx(3 / math.sqrt(2) + 1 + math.sqrt(58) / 2)
    assert oracle.shortest(under) == pytest.approx(3 / math.sqrt(2) + math.sqrt(6.5))
    tm = TetherModel(blocked, 1.0, (0, 2), 100.0)
    assert tm.replay(over).lengths[-1] == pytest.approx(oracle.shortest(over))
    assert tm.replay(under).lengths[-1] == pytest.approx(oracle.shortest(under))


def test_contacts_are_strict_bends_around_blocked_corners():
    for scene, cells in _random_cases([((8, 8), 8), ((7, 5), 4)], range(20), 25):
        tm = TetherModel.for_scene(scene)
        stack = tm.initial(tm.index(cells[0]))
        for a, b in zip(cells[:-1], cells[1:]):
            stack = tm.step(stack, tm.index(a), tm.index(b))
            pts = [*tm.points(stack), np.array(b, dtype=float)]
            for k in range(1, len(pts) - 1):
                u, w = pts[k] - pts[k - 1], pts[k + 1] - pts[k]
                turn = u[0] * w[1] - u[1] * w[0]
                assert turn != 0  # a straight string through a corner only grazes it
                # the corner is a cell corner with a blocked cell on the inner side
                corner = pts[k]
                assert (corner * 2 % 2 == 1).all()
                inner = corner + 0.25 * np.sign(w / np.linalg.norm(w) - u / np.linalg.norm(u))
                cell = tuple(int(v) for v in np.floor(inner + 0.5))
                inside = all(0 <= c < n for c, n in zip(cell, scene.shape))
                assert not inside or scene.blocked[cell]


def test_laid_contacts_give_the_stepped_string():
    # initial() with the walk's cells as the laid polyline == stepping along the walk, and
    # the replay's scene_contacts lay the same string again
    for scene, cells in _random_cases([((8, 8), 8), ((7, 5), 4)], range(20), 25):
        if len(cells) < 3:
            continue
        tm = TetherModel.for_scene(scene)
        r = tm.replay(cells)
        ids = [tm.index(c) for c in cells]
        assert tm.initial(ids[-1], ids[1:-1]) == r.stack
        assert tm.initial(ids[-1], [tm.index(c) for c in r.scene_contacts]) == r.stack


def test_a_scene_with_cell_contacts_loads_as_the_taut_string():
    # a scene written for the cell model: the tether laid through cell (1, 4) around the
    # wall's end to the start (3, 4); it loads unchanged and means the taut string
    from planner import Problem, scene_from_dict
    from planner.errors import SceneError

    data = {"format": "vantage.scene/1", "resolution": 1.0,
            "occupancy": ["......", "......", "####..", "......", "......", "......"], "start": [3, 4],
            "connectivity": 4, "tether": {"anchor": [0, 2], "max_length": 10.0, "contacts": [[1, 4]]}}
    scene = scene_from_dict(data)
    label = Problem(scene).risk_model.start()
    assert label.tether_length == pytest.approx(math.dist((0, 2), (1.5, 3.5)) + math.dist((1.5, 3.5), (3, 4)))
    assert TetherModel.for_scene(scene).points(label.stack)[1:].tolist() == [[1.5, 3.5]]
    # a laid polyline through the wall is still refused, naming the field
    with pytest.raises(SceneError, match="tether"):
        scene_from_dict(dict(data, tether={"anchor": [0, 2], "max_length": 10.0, "contacts": [[4, 2]]}))


@pytest.mark.parametrize("shape,conn,obstacles", [((8, 8), 8, 0.2), ((9, 7), 4, 0.2), ((10, 10), 8, 0.3)])
def test_taut_length_on_walks_that_loop_and_come_back(shape, conn, obstacles):
    # walks that may revisit cells: they wind around obstacles and unwind again
    from tests.helpers import random_scene
    from tests.tether_oracle import HomotopyOracle

    wrapped = 0
    for seed in range(15):
        scene = random_scene(seed, shape, conn, obstacles=obstacles, tether=1e3)
        tm, grid = TetherModel.for_scene(scene), scene.grid
        rng = np.random.default_rng(seed + 1000)
        v = grid.index(scene.start)
        cells = [grid.cell(v)]
        for _ in range(60):
            options = [int(w) for w in grid.neighbours[v] if w >= 0]
            if not options:
                break
            v = options[int(rng.integers(len(options)))]
            cells.append(grid.cell(v))
        oracle = HomotopyOracle(scene.blocked)
        r = tm.replay(cells)
        wrapped += max(r.counts) >= 2
        for k in range(5, len(cells), 5):
            ref = oracle.shortest(cells[: k + 1]) * scene.resolution
            assert r.lengths[k] == pytest.approx(ref, rel=1e-9), (scene.blocked.tolist(), cells[: k + 1])
    assert wrapped >= 3  # some walks really wound the tether around obstacles


def test_a_7_m_tether_now_allows_the_wall_path():
    # the cell model's 8.36 m made this path infeasible on a 7 m tether; the taut 6.93 m fits
    from planner import Problem, scene_from_dict

    scene = scene_from_dict({"format": "vantage.scene/1", "resolution": 1.0,
                             "occupancy": ["......", "......", "####..", "......", "......", "......"],
                             "start": [0, 2], "connectivity": 4, "tether": {"max_length": 7.0}})
    ev = Problem(scene).risk_model.evaluate(WALL_PATH)
    assert max(ev.tether_length) == pytest.approx(3 / math.sqrt(2) + 1 + math.sqrt(58) / 2)
    assert ev.contacts[-1] == 2


# the route of `python -m tests.tether3d_compare boxes 5 100 40 16 1 simple`, walk 50, to the
# cell where the 3-D rule is furthest below the string kept taut: it circles a floating bar
# (two cells) under and round, and the string kept taut winds round the bar
_BAR_ROUTE = [(0, 1, 3), (1, 2, 3), (1, 3, 2), (1, 4, 3), (0, 4, 3), (0, 4, 2), (0, 5, 1), (0, 5, 2), (1, 4, 2),
              (0, 4, 1), (1, 4, 0), (0, 5, 0), (1, 4, 1), (2, 4, 0), (3, 4, 0), (4, 4, 0), (5, 4, 0), (5, 5, 1),
              (4, 5, 2), (4, 4, 3), (3, 4, 3), (3, 3, 3), (4, 2, 3), (5, 3, 3), (4, 4, 2), (3, 4, 1), (3, 4, 2),
              (3, 5, 1), (4, 5, 1), (4, 4, 1), (5, 3, 1), (5, 3, 0), (5, 2, 0), (4, 2, 0), (4, 3, 1), (3, 2, 1),
              (2, 1, 2)]


@pytest.mark.slow
def test_the_3d_tether_is_never_shorter_than_the_string_kept_taut_round_a_floating_bar():
    # the safe side for tether.max_length: a modelled tether shorter than the real one passes
    # paths the real tether cannot fly. The limit is checked with the bound, never shorter; the
    # estimate (the cell rule, for the risk terms) lifts the string off the bar across a free
    # triangle through the cells' centres and stays short (2.24 m at the end against 7.90 m)
    from tests.tether_oracle3d import taut_lengths_3d

    blocked = np.zeros((6, 6, 5), dtype=bool)
    blocked[2:4, 3, 2] = True
    kept = taut_lengths_3d(blocked, _BAR_ROUTE, stepwise=16)
    assert kept[-1] == pytest.approx(7.9042898640, rel=1e-9)  # the oracle itself (64 steps a move agree)
    replay = TetherModel(blocked, 1.0, _BAR_ROUTE[0], 1e3).replay(_BAR_ROUTE)
    shorter = [(k, round(replay.bounds[k], 4), round(kept[k], 4)) for k in range(len(kept))
               if replay.bounds[k] < kept[k] * (1 - 1e-9)]
    assert not shorter
    assert replay.lengths[-1] == pytest.approx(math.sqrt(5)) and replay.lengths[-1] < kept[-1]  # the estimate


def test_the_3d_tether_rows_say_they_are_an_estimate():
    # the operator is asked to accept the tether numbers: in 3-D the plan card says that
    # they come from the cell rule (above), in 2-D (the taut string) it says nothing
    from mission.render import format_plan
    from planner.risk import TETHER_3D_NOTE

    for name, noted in (("demo-3d", True), ("demo-2d", False)):
        scene = load_scene(name)
        result = _three_cells_on(scene)
        notes = {r["element"]: r.get("note") for r in result.breakdown}
        assert notes["tether_length"] == notes["tether_contacts"] == (TETHER_3D_NOTE if noted else None)
        assert notes["state"] is None and notes["length"] is None
        assert (f"({TETHER_3D_NOTE})" in format_plan(scene, result)) is noted


def _three_cells_on(scene):
    """A plan of three cells from the start along the first axis, evaluated (no search, so
    nothing compiles: a cold 3-D kernel compile is half a minute of a loaded machine)."""
    from planner import Problem

    problem = Problem(scene)
    cells = [(scene.start[0] + k, *scene.start[1:]) for k in range(3)]
    return problem.plan_from_vertices([problem.grid.index(c) for c in cells], "approx")
