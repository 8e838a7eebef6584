"""The 3-D taut-tether oracle (tests/tether_oracle3d.py): hand-made scenes with known
answers, the exact cross-check on pillar worlds (the 2-D oracle's answer unfolded over the
height), and properties on random 3-D worlds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.geometry import segment_cells
from tests.tether_oracle import HomotopyOracle
from tests.tether_oracle3d import TautString3D, Undetermined, taut_length_3d

MOVES = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) != (0, 0, 0)]


def _walk(blocked, rng, n, start=None, revisit=True):
    """A random walk of legal 26-connected moves (the segment between centres touches no
    blocked closed box), revisits allowed unless ``revisit`` is false (then a simple path,
    as the planners', which stops when stuck)."""
    free = np.argwhere(~blocked)
    cur = tuple(int(v) for v in free[rng.integers(len(free))]) if start is None else start
    out = [cur]
    seen = {cur}
    for _ in range(n):
        options = []
        for m in MOVES:
            nxt = tuple(cur[i] + m[i] for i in range(3))
            if (revisit or nxt not in seen) and all(0 <= nxt[i] < blocked.shape[i] for i in range(3)) and not any(
                blocked[tuple(c)] for c in segment_cells(cur, nxt)
            ):
                options.append(nxt)
        if not options:
            break
        cur = options[int(rng.integers(len(options)))]
        out.append(cur)
        seen.add(cur)
    return out


def _world(shape, *cells):
    b = np.zeros(shape, dtype=bool)
    for c in cells:
        b[c] = True
    return b


def _polyline(anchor, contacts, end):
    return [np.array(anchor, dtype=float), *np.asarray(contacts, dtype=float), np.array(end, dtype=float)]


def _length(points) -> float:
    return sum(math.dist(a, b) for a, b in zip(points[:-1], points[1:]))


def _inside_blocked(blocked, p, margin=1e-7) -> bool:
    """Whether p lies inside a blocked box by more than ``margin`` on every axis (or
    outside the grid)."""
    c = np.floor(np.asarray(p) + 0.5).astype(int)
    if np.any(c < 0) or np.any(c >= blocked.shape):
        return True
    return bool(blocked[tuple(c)]) and bool(np.all(np.abs(np.asarray(p) - c) < 0.5 - margin))


def _check_string(blocked, anchor, route, contacts, length, laid_contacts=()):
    """Properties every answer has: it is the length of its own polyline, between the
    straight distance and the laid length, its points stay out of every blocked box
    (sampled, independently of the oracle's own test), its bends sit on lattice edges
    (two half-integer coordinates), and an edge bend makes equal angles with its edge."""
    pts = _polyline(anchor, contacts, route[-1])
    laid = [anchor, *laid_contacts, *route]
    assert length == pytest.approx(_length(pts), rel=1e-12, abs=1e-12)
    assert math.dist(anchor, route[-1]) - 1e-9 <= length <= _length(laid) + 1e-9
    for a, b in zip(pts[:-1], pts[1:]):
        for t in np.linspace(0.0, 1.0, 97):
            assert not _inside_blocked(blocked, a + t * (b - a)), (a, b, t)
    for i in range(1, len(pts) - 1):
        x = pts[i]
        on = [abs(v - math.floor(v) - 0.5) < 1e-12 for v in x]
        assert sum(on) >= 2, x
        if sum(on) == 2:
            axis = on.index(False)
            cin = (x - pts[i - 1])[axis] / np.linalg.norm(x - pts[i - 1])
            cout = (pts[i + 1] - x)[axis] / np.linalg.norm(pts[i + 1] - x)
            assert cin == pytest.approx(cout, abs=1e-10)


# -- hand-made scenes ----------------------------------------------------------------------------
def test_a_string_over_a_floating_box_bends_on_its_two_top_edges():
    b = _world((5, 5, 5), (2, 2, 2))
    route = [(0, 2, 3), (1, 2, 3), (2, 2, 3), (3, 2, 3), (4, 2, 3), (4, 2, 2)]
    length, contacts = taut_length_3d(b, (0, 2, 2), route)
    expected = math.dist((0, 2, 2), (1.5, 2, 2.5)) + 1 + math.dist((2.5, 2, 2.5), (4, 2, 2))
    assert length == pytest.approx(expected, rel=1e-12)
    # the piece between the two contacts lies on the top face: a face is no bend
    assert contacts.tolist() == [[1.5, 2.0, 2.5], [2.5, 2.0, 2.5]]
    _check_string(b, (0, 2, 2), route, contacts, length)


def test_an_oblique_string_over_a_box_edge_is_the_unfolded_straight_line():
    b = _world((5, 6, 6), (2, 2, 1))  # the box [1.5, 2.5] x [1.5, 2.5] x [0.5, 1.5]
    route = [(2, 1, 1), (3, 1, 0), (3, 2, 0), (3, 3, 0)]
    length, contacts = taut_length_3d(b, (1, 1, 2), route)
    # one bend on the box's edge y = 1.5, z = 0.5, at x = 2 by symmetry
    assert contacts.tolist() == [[2.0, 1.5, 0.5]]
    assert length == pytest.approx(2 * math.sqrt(1 + 0.25 + 2.25), rel=1e-12)
    _check_string(b, (1, 1, 2), route, contacts, length)


def test_a_string_stays_on_the_side_of_a_floating_plate_it_was_laid_over():
    """In 3-D the taut string is locally, not globally, shortest: laid over the top of a
    floating plate it stays there, though round its side is shorter."""
    b = np.zeros((5, 6, 7), dtype=bool)
    b[2, 1:4, 1:5] = True  # the plate x in [1.5, 2.5], y in [0.5, 3.5], z in [0.5, 4.5]
    over = [(0, 2, 5), (2, 2, 5), (4, 2, 5), (4, 2, 2)]
    side = [(0, 4, 2), (2, 4, 2), (4, 4, 2), (4, 2, 2)]
    length_over, contacts_over = taut_length_3d(b, (0, 2, 2), over)
    length_side, contacts_side = taut_length_3d(b, (0, 2, 2), side)
    assert length_over == pytest.approx(2 * math.hypot(1.5, 2.5) + 1, rel=1e-12)
    assert length_side == pytest.approx(2 * math.hypot(1.5, 1.5) + 1, rel=1e-12)
    assert contacts_over[:, 2].tolist() == [4.5, 4.5] and contacts_side[:, 1].tolist() == [3.5, 3.5]


def test_the_verification_rejects_slack_strings_and_pinch_crossings():
    b = _world((5, 6, 6), (2, 2, 2), (2, 3, 3))  # two boxes sharing the edge y = z = 2.5
    o = TautString3D(b)
    laid = [np.array(c, dtype=float) for c in [(1, 1, 4), (3, 1, 4), (3, 4, 1), (1, 4, 1)]]
    assert not o.verify(laid)[0]  # free but slack
    taut = [laid[0], np.array([2.5, 2.5, 2.5]), laid[-1]]
    assert o.verify(taut)[0]
    # straight through the shared edge, from one free side of it to the other
    through = [np.array([2.0, 1.5, 3.5]), np.array([2.0, 3.5, 1.5])]
    assert o.walk(through) is None and not o.verify(through)[0]
    # along the shared edge is fine (it lies in the closed free space, on one side)
    along = [np.array([0.0, 2.5, 2.5]), np.array([4.0, 2.5, 2.5])]
    assert o.walk(along) is not None


def test_a_string_around_the_end_of_two_boxes_meeting_on_an_edge_bends_at_the_corner():
    """Two boxes sharing only an edge (a pinch: the string cannot pass between them).
    Laid around the edge's end at x = 2.5 it stays there, on the corner."""
    b = _world((5, 6, 6), (2, 2, 2), (2, 3, 3))
    length, contacts = taut_length_3d(b, (1, 1, 4), [(3, 1, 4), (3, 4, 1), (1, 4, 1)])
    assert contacts.tolist() == [[2.5, 2.5, 2.5]]
    assert length == pytest.approx(2 * math.sqrt(3 * 1.5**2), rel=1e-12)
    # laid straight past the other end it never touches them
    length, contacts = taut_length_3d(b, (1, 1, 4), [(1, 4, 1)])
    assert len(contacts) == 0 and length == pytest.approx(math.sqrt(18), rel=1e-12)


def test_a_string_around_a_pillar_winds_up_its_two_edges():
    b = _world((5, 5, 4))
    b[2, 2, :] = True  # a pillar over the whole height
    route = [(1, 1, 1), (2, 1, 1), (3, 1, 2), (4, 2, 3)]
    length, contacts = taut_length_3d(b, (0, 2, 0), route)
    leg = math.hypot(1.5, 0.5)
    flat = 2 * leg + 1  # (0,2) -> (1.5,1.5) -> (2.5,1.5) -> (4,2) in the plan
    assert length == pytest.approx(math.hypot(flat, 3), rel=1e-12)
    # the bends are on the pillar's vertical edges, at the heights of the unfolded line
    assert contacts[:, :2].tolist() == [[1.5, 1.5], [2.5, 1.5]]
    assert contacts[:, 2] == pytest.approx([3 * leg / flat, 3 * (leg + 1) / flat], rel=1e-12)


def test_a_string_laid_round_a_box_and_back_has_no_contact():
    b = _world((5, 5, 5), (2, 2, 2))
    there = [(1, 1, 2), (2, 1, 2), (3, 1, 2), (3, 2, 2), (3, 3, 2)]
    back = there[-2::-1]
    length, contacts = taut_length_3d(b, (1, 2, 2), there + back)
    assert len(contacts) == 0 and length == pytest.approx(1.0)
    length, contacts = taut_length_3d(b, (1, 2, 2), there)
    assert len(contacts) == 2  # wrapped round two vertical edges on the way there


def test_a_string_that_only_grazes_an_edge_is_straight():
    b = _world((5, 6, 5), (2, 3, 2))  # the box [1.5, 2.5] x [2.5, 3.5] x [1.5, 2.5]
    # the straight line (0,4,2) -> (3,1,2) touches the box's vertical edge at (1.5, 2.5, 2),
    # the box on its far side; laid on the near side, pulled tight, it lies on that line
    route = [(0, 3, 2), (0, 2, 2), (1, 1, 2), (2, 1, 2), (3, 1, 2)]
    length, contacts = taut_length_3d(b, (0, 4, 2), route)
    assert len(contacts) == 0 and length == pytest.approx(3 * math.sqrt(2), rel=1e-12)
    # laid on the far side it wraps the box's other vertical edges instead
    length, contacts = taut_length_3d(b, (0, 4, 2), [(1, 4, 2), (2, 4, 2), (3, 4, 2), (3, 3, 2), (3, 2, 2), (3, 1, 2)])
    assert len(contacts) == 1 and length > 3 * math.sqrt(2) + 0.1


def test_laid_contacts_are_the_start_of_the_laid_curve():
    b = _world((5, 5, 5), (2, 2, 2))
    via_route = taut_length_3d(b, (0, 2, 2), [(0, 2, 3), (4, 2, 3), (4, 2, 2)])
    via_contacts = taut_length_3d(b, (0, 2, 2), [(4, 2, 2)], contacts=[(0, 2, 3), (4, 2, 3)])
    assert via_contacts[0] == pytest.approx(via_route[0], rel=1e-12)
    assert np.array_equal(via_contacts[1], via_route[1])


def test_the_oracle_object_is_reusable_and_refuses_bad_input():
    b = _world((5, 5, 5), (2, 2, 2))
    o = TautString3D(b)
    a = taut_length_3d(o, (0, 2, 2), [(0, 2, 3), (4, 2, 3), (4, 2, 2)])
    assert a[0] == pytest.approx(taut_length_3d(b, (0, 2, 2), [(0, 2, 3), (4, 2, 3), (4, 2, 2)])[0])
    with pytest.raises(ValueError, match=r"piece 0 \(1, 2, 2\) -> \(3, 2, 2\)"):
        taut_length_3d(b, (1, 2, 2), [(3, 2, 2)])
    with pytest.raises(ValueError, match="cell 1"):
        taut_length_3d(b, (1, 2, 2), [(2, 2, 2)])
    with pytest.raises(ValueError, match="3-D"):
        TautString3D(np.zeros((3, 3), dtype=bool))
    with pytest.raises(ValueError, match="route"):
        taut_length_3d(b, (1, 2, 2), [])


# -- the exact cross-check ---------------------------------------------------------------------------
def _pillar_case(rng, size=(8, 8), nz=4, density=0.35, moves=40):
    m2 = rng.random(size) < density
    b = np.repeat(m2[:, :, None], nz, axis=2)
    cells = _walk(b, rng, moves)
    proj = []
    for c in cells:
        if not proj or proj[-1] != c[:2]:
            proj.append(c[:2])
    flat = HomotopyOracle(m2).shortest(proj) if len(proj) > 1 else 0.0
    return b, cells, math.hypot(flat, cells[-1][2] - cells[0][2])


def _pillar_agreement(seed, cases, **kw):
    rng = np.random.default_rng(seed)
    checked = bent = 0
    for _ in range(cases):
        b, cells, expected = _pillar_case(rng, **kw)
        if len(cells) < 3:
            continue
        length, contacts = taut_length_3d(b, cells[0], cells[1:])
        assert length == pytest.approx(expected, rel=1e-9)
        _check_string(b, cells[0], cells[1:], contacts, length)
        checked += 1
        bent += len(contacts) > 0
    return checked, bent


@pytest.mark.slow
def test_pillar_worlds_agree_with_the_2d_oracle_unfolded():
    """A world of pillars is (2-D free space) x height: the taut string is the 2-D taut
    string of the projected route, unfolded, sqrt(L2D^2 + dz^2)."""
    checked, bent = _pillar_agreement(7, 40)
    assert checked >= 30 and bent >= 10


@pytest.mark.slow
def test_pillar_worlds_agree_with_the_2d_oracle_unfolded_at_length():
    checked, bent = _pillar_agreement(11, 100, size=(9, 9), nz=5, density=0.3, moves=50)
    assert checked >= 90 and bent >= 30


# -- properties on random 3-D worlds ---------------------------------------------------------------------
def _random_properties(seed, cases, shape, density, moves, stepwise=0):
    rng = np.random.default_rng(seed)
    done = undetermined = 0
    for _ in range(cases):
        b = rng.random(shape) < density
        cells = _walk(b, rng, moves)
        if len(cells) < 3:
            continue
        try:
            length, contacts = taut_length_3d(b, cells[0], cells[1:], stepwise=stepwise)
        except Undetermined:
            undetermined += 1
            continue
        _check_string(b, cells[0], cells[1:], contacts, length)
        done += 1
    return done, undetermined


@pytest.mark.slow
def test_random_3d_worlds_give_free_taut_strings():
    done, undetermined = _random_properties(3, 40, (10, 10, 6), 0.2, 20)
    assert done >= 35 and undetermined == 0


@pytest.mark.slow
def test_random_3d_worlds_kept_taut_give_free_taut_strings():
    done, undetermined = _random_properties(4, 15, (10, 10, 6), 0.2, 20, stepwise=1)
    assert done >= 12 and undetermined == 0


@pytest.mark.slow
def test_random_dense_3d_worlds_give_free_taut_strings():
    done, undetermined = _random_properties(5, 150, (8, 8, 8), 0.3, 30)
    assert done >= 140 and undetermined <= 0.01 * (done + undetermined)


def test_the_answer_does_not_depend_on_how_the_grid_is_turned():
    """Permuting and mirroring the axes of world and route permutes and mirrors the taut
    string: the same length, the contacts mapped (a check on every axis-specific branch)."""
    rng = np.random.default_rng(21)
    checked = 0
    for _ in range(12):
        b = rng.random((7, 6, 5)) < 0.25
        cells = _walk(b, rng, 25)
        if len(cells) < 3:
            continue
        length, contacts = taut_length_3d(b, cells[0], cells[1:])
        perm = rng.permutation(3)
        flip = rng.random(3) < 0.5
        shape = np.array(b.shape)

        def turn(p, perm=perm, flip=flip, shape=shape):
            p = np.where(flip, shape - 1 - np.asarray(p, dtype=float), np.asarray(p, dtype=float))
            return p[perm]

        tb = np.transpose(b[tuple(slice(None, None, -1) if f else slice(None) for f in flip)], perm)
        tcells = [tuple(int(v) for v in turn(c)) for c in cells]
        tlength, tcontacts = taut_length_3d(tb, tcells[0], tcells[1:])
        assert tlength == pytest.approx(length, rel=1e-12)
        assert np.allclose(tcontacts, np.array([turn(c) for c in contacts]).reshape(-1, 3), atol=1e-9)
        checked += 1
    assert checked >= 10


def test_stepwise_pulling_agrees_with_the_2d_oracle_on_pillar_worlds():
    """Kept taut after every move, the string in a pillar world is still the unfolded 2-D
    taut string: there is one locally shortest string per homotopy class there."""
    rng = np.random.default_rng(13)
    checked = bent = 0
    for _ in range(12):
        b, cells, expected = _pillar_case(rng, moves=25)
        if len(cells) < 3:
            continue
        length, contacts = taut_length_3d(b, cells[0], cells[1:], stepwise=1)
        assert length == pytest.approx(expected, rel=1e-9)
        checked += 1
        bent += len(contacts) > 0
    assert checked >= 10 and bent >= 3


@pytest.mark.slow
def test_stepwise_and_whole_pulling_can_differ_in_3d():
    """A seeded walk where the slack laid curve, pulled tight at once, catches on a wrap
    that the string kept taut along the way never makes: both are verified taut strings,
    the whole pull is longer."""
    rng = np.random.default_rng(500)
    for _ in range(14):
        b = rng.random((10, 10, 6)) < 0.2
        cells = _walk(b, rng, 20)
    whole, whole_contacts = taut_length_3d(b, cells[0], cells[1:])
    kept, kept_contacts = taut_length_3d(b, cells[0], cells[1:], stepwise=1)
    assert len(kept_contacts) == 0 and kept == pytest.approx(math.dist(cells[0], cells[-1]), rel=1e-12)
    assert len(whole_contacts) > 0 and whole > kept + 1.0
    _check_string(b, cells[0], cells[1:], whole_contacts, whole)
    assert taut_length_3d(b, cells[0], cells[1:], stepwise=3)[0] == pytest.approx(kept, rel=1e-12)
    with pytest.raises(ValueError, match="stepwise"):
        taut_length_3d(b, cells[0], cells[1:], stepwise=-1)


def test_the_compare_tool_counts_every_cell_of_its_walks():
    """``python -m tests.tether3d_compare`` (the command docs/risk-model.md's 3-D table comes
    from) on two short simple walks: every cell compared, the unsafe side counted apart."""
    from tests.tether3d_compare import run

    stats, findings = run("boxes", 5, 2, 12, 16, 1, simple=True)
    assert stats["walks"] == 2 and stats["undet"] == 0 and stats["unfree_walks"] == 0
    assert stats["compared"] == 24  # 12 moves a walk, every cell after the anchor's
    assert 0 <= stats["shorter"] <= stats["differ"] <= stats["compared"]
    assert stats["shorter_walks"] <= stats["differ_walks"] == len([f for f in findings if f[0] == "differ"])
    median, p90, worst = stats["ratio_median_p90_max"]
    assert 0 < median <= p90 <= worst
