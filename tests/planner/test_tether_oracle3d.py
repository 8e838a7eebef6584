"""The 3-D taut-tether oracle (tests/tether_oracle3d.py): hand-made scenes with known
answers, the exact cross-check on pillar worlds (the 2-D oracle's answer unfolded over the
height), and properties on random 3-D worlds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.geometry import segment_cells
from tests.tether_oracle import HomotopyOracle
from tests.tether_oracle3d import TautString3D, taut_length_3d

MOVES = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) != (0, 0, 0)]


def _walk(blocked, rng, n, start=None):
    """A random walk of legal 26-connected moves (the segment between centres touches no
    blocked closed box), revisits allowed."""
    free = np.argwhere(~blocked)
    cur = tuple(int(v) for v in free[rng.integers(len(free))]) if start is None else start
    out = [cur]
    for _ in range(n):
        options = []
        for m in MOVES:
            nxt = tuple(cur[i] + m[i] for i in range(3))
            if all(0 <= nxt[i] < blocked.shape[i] for i in range(3)) and not any(
                blocked[tuple(c)] for c in segment_cells(cur, nxt)
            ):
                options.append(nxt)
        if not options:
            break
        cur = options[int(rng.integers(len(options)))]
        out.append(cur)
    return out


def _box_world(shape, *cells):
    b = np.zeros(shape, dtype=bool)
    for c in cells:
        b[c] = True
    return b


# -- hand-made scenes --------------------------------------------------------------------------
def test_a_string_over_a_floating_box_bends_on_its_two_top_edges():
    b = _box_world((5, 5, 5), (2, 2, 2))
    route = [(0, 2, 3), (1, 2, 3), (2, 2, 3), (3, 2, 3), (4, 2, 3), (4, 2, 2)]
    length, contacts = taut_length_3d(b, (0, 2, 2), route)
    expected = math.dist((0, 2, 2), (1.5, 2, 2.5)) + 1 + math.dist((2.5, 2, 2.5), (4, 2, 2))
    assert length == pytest.approx(expected, rel=1e-12)
    assert contacts.tolist() == [[1.5, 2.0, 2.5], [2.5, 2.0, 2.5]]


def test_the_pillar_world_cross_check_on_random_scenes():
    rng = np.random.default_rng(7)
    checked = bent = 0
    for _ in range(40):
        m2 = rng.random((8, 8)) < 0.35
        b = np.repeat(m2[:, :, None], 4, axis=2)
        cells = _walk(b, rng, 40)
        if len(cells) < 3:
            continue
        length, contacts = taut_length_3d(b, cells[0], cells[1:])
        proj = []
        for c in cells:
            if not proj or proj[-1] != c[:2]:
                proj.append(c[:2])
        flat = HomotopyOracle(m2).shortest(proj) if len(proj) > 1 else 0.0
        assert length == pytest.approx(math.hypot(flat, cells[-1][2] - cells[0][2]), rel=1e-9)
        checked += 1
        bent += len(contacts) > 0
    assert checked >= 30 and bent >= 10


def test_the_oracle_object_is_reusable():
    b = _box_world((5, 5, 5), (2, 2, 2))
    o = TautString3D(b)
    a = taut_length_3d(o, (0, 2, 2), [(0, 2, 3), (4, 2, 3), (4, 2, 2)])
    assert a[0] == pytest.approx(taut_length_3d(b, (0, 2, 2), [(0, 2, 3), (4, 2, 3), (4, 2, 2)])[0])
