"""The branch-and-bound planner: exact, anytime, interruptible, with an admissible bound."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner import Problem, get_planner
from planner.bnb import _Bounder
from tests.helpers import random_scene

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 100_000),
       case=st.sampled_from([((4, 4), 4, None), ((3, 4), 8, None), ((3, 3), 8, 1.8), ((2, 2, 2), 26, None),
                             ((2, 2, 3), 6, None), ((2, 3, 2), 18, 1.5), ((5, 4), 4, 3.0)]),
       gamma=st.sampled_from([0.0, 0.5, 0.9, 1.0]),
       combination=st.sampled_from(["weighted", "probabilistic", "fuzzy"]))
def test_branch_and_bound_equals_bruteforce(seed, case, gamma, combination):
    shape, conn, tether = case
    scene = random_scene(seed, shape, conn, tether=tether, gamma=gamma, combination=combination)
    problem = Problem(scene)
    brute = get_planner("bruteforce").solve(problem)
    for seed_with in ("approx", None):
        exact = get_planner("exact", seed=seed_with).solve(problem)
        assert exact.utility == pytest.approx(brute.utility, rel=1e-9)
        assert exact.stats["proven"] and exact.stats["gap"] == 0.0
        # the root bound is admissible
        assert exact.stats["root_bound"] >= brute.utility * (1 - 1e-9)
        assert exact.stats["nodes"] <= brute.stats["paths"] + 1


@pytest.mark.slow
def test_node_limit_returns_incumbent_with_an_honest_gap():
    scene = random_scene(0, (8, 8), 4, gamma=1.0, obstacles=0.1)
    problem = Problem(scene)
    full = get_planner("exact").solve(problem)
    assert full.stats["proven"]
    cut = get_planner("exact", node_limit=50).solve(problem)
    assert cut.stats["stopped"] == "node_limit" and not cut.stats["proven"]
    assert cut.utility <= full.utility * (1 + 1e-12)
    # the proven upper bound really bounds the optimum
    assert cut.stats["upper_bound"] >= full.utility * (1 - 1e-9)
    assert 0 <= cut.stats["gap"] < 1
    assert cut.stats["gap"] == pytest.approx((cut.stats["upper_bound"] - cut.utility) / cut.stats["upper_bound"])


def test_progress_is_reported():
    seen = []
    scene = random_scene(0, (8, 8), 4, gamma=1.0, obstacles=0.1)
    get_planner("exact", progress=seen.append, progress_every=0.0, node_limit=2000).solve(Problem(scene))
    assert seen and {"nodes", "pruned", "utility", "upper_bound", "gap", "elapsed"} <= set(seen[-1])
    assert all(p["upper_bound"] >= p["utility"] for p in seen)


@pytest.mark.slow
def test_cli_exact_json_stats_and_limits():
    proc = subprocess.run([sys.executable, "-m", "vantage", "plan", "demo-2d", "-a", "exact", "--node-limit", "200",
                           "--json"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    stats = json.loads(proc.stdout)["stats"]
    assert isinstance(stats["proven"], bool) and stats["proven"] is False
    for key in ("nodes", "pruned", "gap"):
        assert key in stats


@pytest.mark.slow
def test_ctrl_c_stops_an_exact_run_with_the_incumbent(tmp_path):
    # a search of minutes (demo-2d is now proven in seconds): 48x48 8-connected, the Python engine
    from planner.scene import scene_to_dict

    scene = tmp_path / "big.json"
    scene.write_text(json.dumps(scene_to_dict(random_scene(1, (48, 48), 8, obstacles=0.1, gamma=0.95))))
    proc = subprocess.Popen([sys.executable, "-m", "vantage", "plan", str(scene), "-a", "exact", "--engine", "python",
                             "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        time.sleep(4.0)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    result = json.loads(out)
    assert result["stats"]["stopped"] == "interrupted" and result["stats"]["proven"] is False
    assert result["utility"] > 0


# -- the paired bound (issue 14): admissible at every node, never looser than the basic one ----

CASES = [((4, 4), 4, None), ((3, 4), 8, None), ((3, 3), 8, 1.8), ((2, 2, 2), 26, None), ((2, 2, 3), 6, None),
         ((2, 3, 2), 18, 1.5), ((5, 4), 4, 3.0), ((3, 3), 8, None)]


def _best_completion(problem, lab, reward, on_path):
    """The best utility of the path ending in ``lab`` and of every simple extension of it,
    by exhaustive search with the model's own evaluator (the bruteforce oracle, from a node)."""
    model, nb, rewards, gamma = problem.risk_model, problem.neighbours, problem.rewards, problem.gamma
    best = reward / model.risk(lab)
    for d in range(nb.shape[1]):
        w = int(nb[lab.vertex, d])
        if w < 0 or on_path[w]:
            continue
        child = model.extend(lab, w, d)
        if child is None:
            continue
        on_path[w] = True
        best = max(best, _best_completion(problem, child, gamma * reward + float(rewards[w]), on_path))
        on_path[w] = False
    return best


def _random_node(problem, rng, max_depth):
    """A random partial path from the start (a random walk of legal, feasible moves)."""
    model, nb, rewards, gamma = problem.risk_model, problem.neighbours, problem.rewards, problem.gamma
    lab = model.start(problem.start)
    reward = float(rewards[problem.start])
    on_path = np.zeros(len(rewards), dtype=bool)
    on_path[problem.start] = True
    for _ in range(int(rng.integers(0, max_depth + 1))):
        moves = [(int(nb[lab.vertex, d]), d) for d in range(nb.shape[1])
                 if nb[lab.vertex, d] >= 0 and not on_path[nb[lab.vertex, d]]]
        rng.shuffle(moves)
        for w, d in moves:
            child = model.extend(lab, w, d)
            if child is not None:
                lab, reward = child, gamma * reward + float(rewards[w])
                on_path[w] = True
                break
        else:
            break
    return lab, reward, on_path


def _node_bounds(problem, lab, reward, on_path):
    out = {}
    for kind in ("basic", "paired"):
        bounder = _Bounder(problem, paired=kind == "paired")
        steps = bounder.reachable(lab.vertex, on_path)
        out[kind] = (bounder, steps, bounder.bound(lab, reward, steps, on_path))
    return out


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 100_000), case=st.sampled_from(CASES), gamma=st.sampled_from([0.0, 0.5, 0.9, 1.0]),
       combination=st.sampled_from(["weighted", "probabilistic", "fuzzy"]))
def test_paired_bound_is_admissible_at_random_nodes(seed, case, gamma, combination):
    shape, conn, tether = case
    problem = Problem(random_scene(seed, shape, conn, tether=tether, gamma=gamma, combination=combination))
    lab, reward, on_path = _random_node(problem, np.random.default_rng(seed), max_depth=3)
    truth = _best_completion(problem, lab, reward, on_path.copy())
    bounds = _node_bounds(problem, lab, reward, on_path)
    bounder, steps, paired = bounds["paired"]
    assert paired >= truth * (1 - 1e-9)  # admissible: no completion beats it
    assert paired <= bounds["basic"][2] * (1 + 1e-9)  # and never looser than the basic bound
    # the Dinkelbach test never rejects a target that some completion beats
    assert bounder.may_beat(lab, reward, steps, truth * (1 - 1e-6))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 100_000), case=st.sampled_from(CASES), gamma=st.sampled_from([0.0, 0.5, 0.9, 1.0]),
       combination=st.sampled_from(["weighted", "probabilistic", "fuzzy"]))
@pytest.mark.slow
def test_paired_exact_equals_bruteforce(seed, case, gamma, combination):
    shape, conn, tether = case
    problem = Problem(random_scene(seed, shape, conn, tether=tether, gamma=gamma, combination=combination))
    brute = get_planner("bruteforce").solve(problem)
    exact = get_planner("exact", seed=None, bound="paired").solve(problem)
    assert exact.utility == pytest.approx(brute.utility, rel=1e-9)
    assert exact.stats["proven"] and exact.stats["gap"] == 0.0
    assert exact.stats["root_bound"] >= brute.utility * (1 - 1e-9)
    basic = get_planner("exact", seed=None, bound="basic").solve(problem)
    assert exact.stats["root_bound"] <= basic.stats["root_bound"] * (1 + 1e-9)


def test_paired_bound_is_tighter_where_it_matters():
    """Not only admissible but exercised: on random nodes of small scenes the paired bound
    is strictly below the basic one at most of them, and the search expands fewer nodes."""
    rng = np.random.default_rng(7)
    tighter = total = 0
    for seed in range(12):
        shape, conn, tether = CASES[seed % len(CASES)]
        problem = Problem(random_scene(seed, shape, conn, tether=tether, gamma=[0.5, 0.9, 1.0][seed % 3],
                                       combination=["weighted", "probabilistic"][seed % 2]))
        for _ in range(3):
            lab, reward, on_path = _random_node(problem, rng, max_depth=2)
            b = _node_bounds(problem, lab, reward, on_path)
            total += 1
            tighter += b["paired"][2] < b["basic"][2] * (1 - 1e-6)
    assert tighter >= total // 2, (tighter, total)
    problem = Problem(random_scene(3, (5, 5), 8, gamma=1.0))
    nodes = {kind: get_planner("exact", seed=None, bound=kind).solve(problem).stats["nodes"]
             for kind in ("basic", "paired")}
    assert nodes["paired"] < nodes["basic"], nodes


def test_unknown_bound_is_refused():
    from planner.errors import PlanningError

    with pytest.raises(PlanningError, match="bound"):
        get_planner("exact", bound="tight").solve(Problem(random_scene(0, (3, 3), 4)))


# -- aspiration (restarts against raised targets) and the tether's reach ---------------------

@pytest.mark.slow
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 100_000), case=st.sampled_from(CASES), gamma=st.sampled_from([0.0, 0.5, 0.9, 1.0]),
       combination=st.sampled_from(["weighted", "probabilistic", "fuzzy"]), after=st.sampled_from([0, 1, 5]))
def test_aspiration_keeps_exact_equal_to_bruteforce(seed, case, gamma, combination, after):
    """With the restarts forced early (after 0-5 nodes instead of 1000), every floor's search
    either proves its path or proves nothing better than its floor: still the optimum."""
    import planner.bnb as bnb

    shape, conn, tether = case
    problem = Problem(random_scene(seed, shape, conn, tether=tether, gamma=gamma, combination=combination))
    brute = get_planner("bruteforce").solve(problem)
    saved = bnb.ASPIRE_AFTER
    bnb.ASPIRE_AFTER = after
    try:
        exact = get_planner("exact", seed="approx").solve(problem)
    finally:
        bnb.ASPIRE_AFTER = saved
    assert exact.utility == pytest.approx(brute.utility, rel=1e-9)
    assert exact.stats["proven"] and exact.stats["gap"] == 0.0
