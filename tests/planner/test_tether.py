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
    """anchor -> contacts -> vehicle, from the cells (not TetherModel.length)."""
    cells = [np.array(tm.cell(v), dtype=float) for v in (*stack, vehicle)]
    return sum(float(np.linalg.norm(b - a)) for a, b in zip(cells[:-1], cells[1:])) * tm.resolution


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
            assert r.contact_cells == [tm.cell(v) for v in stack[1:]]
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
    assert r.counts[0] == 1 and r.contact_cells[0] == (1, 4)
    assert r.lengths[0] == pytest.approx(_taut_length(tm, r.stack[:2], tm.index((3, 4))))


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
