"""The branch-and-bound planner: exact, anytime, interruptible, with an admissible bound."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner import Problem, get_planner
from tests.helpers import random_scene

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 100_000),
       case=st.sampled_from([((4, 4), 4, None), ((3, 4), 8, None), ((3, 3), 8, 1.8), ((2, 2, 2), 26, None),
                             ((2, 2, 3), 6, None), ((2, 3, 2), 18, 1.5), ((5, 4), 4, 3.0)]),
       gamma=st.sampled_from([0.0, 0.5, 0.9, 1.0]),
       combination=st.sampled_from(["weighted", "probabilistic"]))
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


def test_cli_exact_json_stats_and_limits():
    proc = subprocess.run([sys.executable, "-m", "vantage", "plan", "demo-2d", "-a", "exact", "--node-limit", "200",
                           "--json"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    stats = json.loads(proc.stdout)["stats"]
    assert isinstance(stats["proven"], bool) and stats["proven"] is False
    for key in ("nodes", "pruned", "gap"):
        assert key in stats


@pytest.mark.slow
def test_ctrl_c_stops_an_exact_run_with_the_incumbent():
    proc = subprocess.Popen([sys.executable, "-m", "vantage", "plan", "demo-2d", "-a", "exact", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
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
