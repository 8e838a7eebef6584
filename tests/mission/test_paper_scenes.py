"""The paper's figures as bundled scenes hold the paper's claims (docs/paper.md).

Each claim is checked against quantities recomputed here (the simple paths by networkx,
turns and lengths from the cells, the risk difference from the documented formulas), not
only against what the planners report.
"""

from __future__ import annotations

import dataclasses
import json

import networkx as nx
import numpy as np
import pytest

from mission.data import make_paper_scenes
from mission.scenes import bundled_scenes, load_scene
from planner import Problem, get_planner, greedy_plan
from planner.risk import RiskModel


def _turns(path) -> int:
    moves = [tuple(np.subtract(b, a)) for a, b in zip(path[:-1], path[1:])]
    return sum(1 for m, n in zip(moves[:-1], moves[1:]) if m != n)


def _free_graph(scene) -> nx.Graph:
    """The 4-connected graph of the free cells of a 2-D scene."""
    g = nx.Graph()
    nx_, ny = scene.shape
    for x in range(nx_):
        for y in range(ny):
            if scene.blocked[x, y]:
                continue
            g.add_node((x, y))
            for nb in ((x + 1, y), (x, y + 1)):
                if nb[0] < nx_ and nb[1] < ny and not scene.blocked[nb]:
                    g.add_edge((x, y), nb)
    return g


def _goal(scene):
    return tuple(int(c) for c in np.unravel_index(np.argmax(scene.viewpoint_quality), scene.shape))


def test_the_paper_scenes_are_listed():
    scenes = bundled_scenes()
    for name in ("paper-corridors", "paper-approx-gap", "paper-narrow-pass"):
        assert name in scenes and scenes[name], name


# -- (a) Fig. 1: the twisty corridor ------------------------------------------------------


@pytest.fixture(scope="module")
def corridors():
    scene = load_scene("paper-corridors")
    paths = sorted(nx.all_simple_paths(_free_graph(scene), scene.start, _goal(scene)), key=_turns)
    return scene, paths


def test_corridors_are_two_paths_of_equal_length_and_different_tortuosity(corridors):
    scene, paths = corridors
    assert scene.connectivity == 4
    assert len(paths) == 2, paths  # the only ways from the start to the viewpoint
    straight, twisty = paths
    assert len(straight) == len(twisty) == 15  # 14 moves each
    assert (_turns(straight), _turns(twisty)) == (2, 6)
    # the sketch the generator (and docs/paper.md's picture) uses names the same two paths
    sketch = make_paper_scenes.corridor_paths()
    assert [tuple(c) for c in sketch["B"]] == [tuple(c) for c in straight]
    assert [tuple(c) for c in sketch["A"]] == [tuple(c) for c in twisty]


def test_the_less_tortuous_corridor_has_the_lower_risk(corridors):
    scene, (straight, twisty) = corridors
    rm = RiskModel(scene)
    b, a = rm.evaluate(straight), rm.evaluate(twisty)
    rows_b = {r["element"]: r for r in b.breakdown}
    rows_a = {r["element"]: r for r in a.breakdown}
    # the same states (every corridor cell is one cell from a wall) and the same length...
    assert rows_b["state"]["contribution"] == pytest.approx(rows_a["state"]["contribution"], abs=1e-12)
    assert rows_b["length"]["value"] == pytest.approx(rows_a["length"]["value"])
    # ...so the whole difference is the four extra turns, by the documented formula
    p = scene.risk_params
    share = p.w_turn / (p.w_turn + p.w_len)
    assert a.risk - b.risk == pytest.approx(p.w_path * share * (6 - 2) / p.turns_ref, rel=1e-12)
    assert b.risk < a.risk
    # a model of state risk only cannot tell the two apart (the paper's point)
    states_only = dataclasses.replace(scene, risk=dataclasses.replace(scene.risk, w_path=0.0))
    rm0 = RiskModel(states_only)
    assert rm0.evaluate(straight).risk == pytest.approx(rm0.evaluate(twisty).risk, abs=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("algorithm", ["approx", "approx-reference", "exact", "bruteforce"])
def test_the_planners_choose_the_less_tortuous_corridor(corridors, algorithm):
    scene, (straight, _) = corridors
    plan = get_planner(algorithm).solve(Problem(scene))
    assert [tuple(c) for c in plan.cells] == [tuple(c) for c in straight]


# -- (b) Fig. 2: where the approximate algorithm is approximate ------------------------------


@pytest.fixture(scope="module")
def gap():
    scene = load_scene("paper-approx-gap")
    problem = Problem(scene)
    # the Python engines (the compiled ones give the same plans, tests/planner)
    plans = {name: get_planner(name, **({"engine": "python"} if name in ("approx", "exact") else {})).solve(problem)
             for name in ("approx", "approx-reference", "exact", "bruteforce")}
    plans["approx-all-labels"] = get_planner("approx", all_labels=True, engine="python").solve(problem)
    return scene, plans


def test_approx_gap_is_small(gap):
    scene, _ = gap
    assert scene.shape == (4, 4) and scene.connectivity == 4
    assert int(scene.blocked.sum()) <= 2


def test_exact_beats_approx_on_the_gap_grid(gap):
    scene, plans = gap
    exact, approx = plans["exact"], plans["approx"]
    assert exact.stats["proven"]
    assert exact.cells == plans["bruteforce"].cells and exact.utility == pytest.approx(plans["bruteforce"].utility)
    # the literal Alg. 2+3 and every-label scoring miss it too: the algorithm, not our code
    for name in ("approx-reference", "approx-all-labels"):
        assert plans[name].cells == approx.cells, name
    assert exact.utility > approx.utility * 1.05


def test_approx_dropped_the_optimum_at_the_label_it_kept(gap):
    """Why: both paths reach the goal along the same move, i.e. the same (cell, direction)
    label; Alg. 2 keeps the lower-risk path there, Alg. 3 only sees that one, and the
    riskier path that collected more reward on the way is gone."""
    scene, plans = gap
    exact, approx = plans["exact"], plans["approx"]
    assert exact.cells[-1] == approx.cells[-1]
    last_move = [tuple(np.subtract(p.cells[-1], p.cells[-2])) for p in (exact, approx)]
    assert last_move[0] == last_move[1]
    assert len(set(exact.cells)) == len(exact.cells) > len(approx.cells)
    assert approx.risk < exact.risk and approx.reward < exact.reward
    # recomputed: the reward the detour collects is the rewarding cell it passes
    q = scene.viewpoint_quality
    on_way = [c for c in exact.cells[:-1] if q[c] > 0]
    assert on_way and not [c for c in approx.cells[:-1] if q[c] > 0]


# -- (c) Fig. 5, Sec. V: the narrow pass ------------------------------------------------------


def _narrow(scene, cell) -> bool:
    """A cell of a pass one cell wide: blocked (or outside) on both sides along an axis."""
    def blocked(c):
        return not all(0 <= v < n for v, n in zip(c, scene.shape)) or bool(scene.blocked[c])
    x, y = cell
    return (blocked((x - 1, y)) and blocked((x + 1, y))) or (blocked((x, y - 1)) and blocked((x, y + 1)))


@pytest.fixture(scope="module")
def narrow_pass():
    scene = load_scene("paper-narrow-pass")
    problem = Problem(scene)
    return scene, get_planner("approx").solve(problem), greedy_plan(problem)


def test_narrow_pass_is_the_demonstration_map():
    from importlib import resources

    folder = resources.files("mission") / "data" / "scenes"
    demo = json.loads((folder / "demo-2d.json").read_text())
    paper = json.loads((folder / "paper-narrow-pass.json").read_text())
    for key in ("name", "description"):
        demo.pop(key), paper.pop(key)
    assert paper == demo


def test_the_plan_avoids_the_pass_the_greedy_path_takes(narrow_pass):
    scene, plan, greedy = narrow_pass
    assert greedy.cells[-1] == _goal(scene)  # greedy: the best single viewpoint
    pass_cells = [c for c in greedy.cells if _narrow(scene, c)]
    assert pass_cells, "the greedy path goes through a pass one cell wide"
    assert not [c for c in plan.cells if _narrow(scene, c)]
    assert plan.cells[-1] != greedy.cells[-1]
    assert plan.risk < greedy.risk and plan.utility > greedy.utility
    assert max(greedy.evaluation.contacts) > max(plan.evaluation.contacts) == 0


# -- the generator ------------------------------------------------------------------------------


def _bundled(name):
    from importlib import resources

    return json.loads((resources.files("mission") / "data" / "scenes" / f"{name}.json").read_text())


def _gap_seed() -> int:
    import re

    return int(re.search(r"seed (\d+)", _bundled("paper-approx-gap")["description"]).group(1))


def test_bundled_scenes_are_what_the_generator_makes():
    assert _bundled("paper-corridors") == json.loads(json.dumps(make_paper_scenes.corridor_scene()))
    assert _bundled("paper-narrow-pass") == make_paper_scenes.narrow_pass_scene(_bundled("demo-2d"))
    # the seed still qualifies and still makes the bundled grid (the whole search, 3000
    # seeds, takes ~20 s: python -m mission.data.make_paper_scenes)
    seed = _gap_seed()
    assert _bundled("paper-approx-gap") == make_paper_scenes.approx_gap_scene(range(seed, seed + 1))


@pytest.mark.slow
def test_vantage_scenes_lists_each_paper_scene_on_one_line():
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "vantage", "scenes"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    lines = {line.split()[0]: line for line in proc.stdout.splitlines()}
    for name, description in bundled_scenes().items():
        assert lines[name].split(None, 1)[1] == description
    assert {"paper-corridors", "paper-approx-gap", "paper-narrow-pass"} <= set(lines)
