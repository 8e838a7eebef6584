"""The compiled branch and bound (planner/bnb_kernels.py) is the Python reference's search:
the same plan, utility, bounds, node and prune counts and proof, on random 2-D and 3-D
scenes of every connectivity, with and without a tether, both combinations, gamma 0..1,
both bounds; exact against bruteforce with the compiled engine; the engine choice; the
anytime stops (node limit, time limit, the service's stop flag)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner import Problem, RiskModel, get_planner
from planner.errors import PlanningError
from planner.risk import PathElement
from tests.helpers import random_scene

# (shape, connectivity, tether max length in metres or None): small enough for the Python engine
CASES = [((4, 4), 4, None), ((4, 5), 8, None), ((4, 4), 4, 2.0), ((4, 4), 8, 2.5), ((3, 3), 8, 1.8),
         ((2, 2, 2), 26, None), ((2, 2, 3), 6, None), ((3, 3, 2), 6, 1.6), ((2, 3, 2), 18, 1.5),
         ((2, 3, 3), 26, 2.0), ((5, 4), 4, 3.0)]
SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _same_search(a, b):
    """Both engines ran the same search: the same plan and the same statistics, bitwise."""
    assert a.cells == b.cells
    assert a.utility == b.utility  # the same path, evaluated by the same evaluator
    assert abs(a.utility - b.utility) <= 1e-12
    for key in ("nodes", "pruned", "proven", "stopped", "root_bound", "upper_bound", "gap"):
        assert a.stats[key] == b.stats[key], (key, a.stats[key], b.stats[key])


def _both(problem, **options):
    python = get_planner("exact", engine="python", **options).solve(problem)
    compiled = get_planner("exact", engine="compiled", **options).solve(problem)
    assert python.stats["engine"] == "python" and compiled.stats["engine"] == "compiled"
    return python, compiled


@SETTINGS
@given(seed=st.integers(0, 100_000), case=st.sampled_from(CASES), gamma=st.sampled_from([0.0, 0.3, 0.9, 1.0]),
       combination=st.sampled_from(["weighted", "probabilistic"]), bound=st.sampled_from(["paired", "basic"]),
       seed_with=st.sampled_from(["approx", None]), obstacles=st.sampled_from([0.0, 0.15, 0.3]))
@pytest.mark.slow
def test_compiled_equals_python(seed, case, gamma, combination, bound, seed_with, obstacles):
    shape, conn, tether = case
    scene = random_scene(seed, shape, conn, obstacles=obstacles, tether=tether, gamma=gamma,
                         combination=combination)
    _same_search(*_both(Problem(scene), bound=bound, seed=seed_with))


@SETTINGS
@given(seed=st.integers(0, 100_000), case=st.sampled_from(CASES), gamma=st.sampled_from([0.3, 0.9, 1.0]),
       combination=st.sampled_from(["weighted", "probabilistic"]), after=st.sampled_from([0, 2, 10]))
@pytest.mark.slow
def test_compiled_equals_python_with_aspiration(seed, case, gamma, combination, after):
    """The restarts against raised floors (forced early) run the same searches in both engines."""
    import planner.bnb as bnb

    shape, conn, tether = case
    problem = Problem(random_scene(seed, shape, conn, tether=tether, gamma=gamma, combination=combination))
    saved = bnb.ASPIRE_AFTER
    bnb.ASPIRE_AFTER = after
    try:
        python, compiled = _both(problem)
    finally:
        bnb.ASPIRE_AFTER = saved
    _same_search(python, compiled)
    assert python.stats["floors"] == compiled.stats["floors"]


@pytest.mark.slow
@pytest.mark.parametrize("shape, conn, tether, gamma, combination", [
    ((8, 8), 4, None, 1.0, "weighted"), ((7, 7), 8, None, 0.9, "probabilistic"), ((7, 7), 8, 5.0, 0.9, "weighted"),
    ((4, 4, 3), 26, None, 0.9, "weighted"), ((4, 4, 3), 6, 3.0, 1.0, "probabilistic")])
@pytest.mark.parametrize("bound", ["paired", "basic"])
def test_compiled_equals_python_when_cut_by_nodes(shape, conn, tether, gamma, combination, bound):
    """Cut half-way by the node limit: the same incumbent, the same pending bound."""
    problem = Problem(random_scene(3, shape, conn, obstacles=0.1, tether=tether, gamma=gamma,
                                   combination=combination))
    python, compiled = _both(problem, bound=bound, node_limit=150)
    _same_search(python, compiled)
    if compiled.stats["stopped"] == "node_limit":
        assert compiled.stats["nodes"] == 150 and compiled.stats["upper_bound"] >= compiled.utility


@pytest.mark.slow
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 100_000),
       case=st.sampled_from([((4, 4), 4, None), ((3, 4), 8, None), ((3, 3), 8, 1.8), ((2, 2, 2), 26, None),
                             ((2, 2, 3), 6, None), ((2, 3, 2), 18, 1.5), ((5, 4), 4, 3.0)]),
       gamma=st.sampled_from([0.0, 0.5, 0.9, 1.0]), combination=st.sampled_from(["weighted", "probabilistic"]),
       bound=st.sampled_from(["paired", "basic"]))
def test_compiled_exact_equals_bruteforce(seed, case, gamma, combination, bound):
    shape, conn, tether = case
    problem = Problem(random_scene(seed, shape, conn, tether=tether, gamma=gamma, combination=combination))
    brute = get_planner("bruteforce").solve(problem)
    exact = get_planner("exact", engine="compiled", bound=bound, seed=None).solve(problem)
    assert exact.stats["engine"] == "compiled"
    assert exact.utility == pytest.approx(brute.utility, rel=1e-9)
    assert exact.stats["proven"] and exact.stats["gap"] == 0.0
    assert exact.stats["root_bound"] >= brute.utility * (1 - 1e-9)


class _Detour(PathElement):
    """A custom path element (cells off the straight line from the start): not compiled."""

    name = ""  # not registered

    def initial(self, start, stack, tether_length):
        return 0

    def step(self, state, ctx):
        return state + (1 if ctx.d % 2 else 0)

    def measure(self, state):
        return float(state)

    def risk(self, state):
        return min(1.0, state / 20)


@pytest.mark.slow
def test_engine_choice():
    scene = random_scene(5, (4, 4), 8, tether=3.0)
    problem = Problem(scene)
    assert get_planner("exact", engine="compiled").solve(problem).stats["engine"] == "compiled"
    assert get_planner("exact", engine="python").solve(problem).stats["engine"] == "python"
    assert "engine_reason" not in get_planner("exact", engine="python").solve(problem).stats
    # a custom path element is never guessed at: the Python reference runs, and says why
    model = RiskModel(scene)
    model.path_elements = [*model.path_elements, _Detour(model)]
    model.path_weights = [*model.path_weights, 1.0]
    model.path_weight_sum = sum(model.path_weights)
    custom = Problem(scene, model)
    for engine in ("auto", "compiled"):
        plan = get_planner("exact", engine=engine).solve(custom)
        assert plan.stats["engine"] == "python" and "built-in" in plan.stats["engine_reason"]
    # nor a combination the compiled search does not implement (another helper's, say)
    other = RiskModel(scene)
    other.combination = "another"
    assert not get_planner("exact").compiled_supported(Problem(scene, other))
    with pytest.raises(PlanningError, match="engine"):
        get_planner("exact", engine="fast").solve(problem)


@pytest.mark.slow
def test_auto_runs_python_only_for_a_small_search_before_the_kernels_are_built(monkeypatch):
    from planner import cachedir
    from planner.bnb import BranchAndBound

    small = Problem(random_scene(0, (4, 4), 4))
    big = Problem(random_scene(0, (30, 30), 8, obstacles=0.0))
    planner = get_planner("exact")
    monkeypatch.setattr(cachedir, "kernels_cached", lambda module="", function="": False)
    assert planner.python_first(small) and not planner.python_first(big)
    # an anytime search (the service's) does not spend its budget on the compiler
    assert get_planner("exact", time_limit=5.0).python_first(big)
    assert big.neighbours.shape[0] * 9 > BranchAndBound.AUTO_PYTHON_LABELS
    plan = planner.solve(small)
    assert plan.stats["engine"] == "python" and "vantage warmup" in plan.stats["engine_reason"]
    monkeypatch.setattr(cachedir, "kernels_cached", lambda module="", function="": True)
    assert not planner.python_first(small)
    assert planner.solve(small).stats["engine"] == "compiled"


@pytest.mark.slow
def test_time_limit_and_progress():
    seen = []
    problem = Problem(random_scene(1, (16, 16), 8, obstacles=0.1, gamma=1.0))
    plan = get_planner("exact", engine="compiled", time_limit=0.5, progress=seen.append,
                       progress_every=0.0).solve(problem)
    assert plan.stats["stopped"] in ("time_limit", None) and plan.stats["proven"] == (plan.stats["stopped"] is None)
    if plan.stats["stopped"] == "time_limit":
        assert not plan.stats["proven"] and plan.stats["upper_bound"] >= plan.utility
        assert plan.stats["gap"] == pytest.approx((plan.stats["upper_bound"] - plan.utility)
                                                  / plan.stats["upper_bound"])
    assert all(p["upper_bound"] >= p["utility"] and set(p) >= {"nodes", "gap", "elapsed"} for p in seen)


@pytest.mark.slow
def test_the_service_stop_flag_stops_a_compiled_search(tmp_path):
    """mission's StopFlag (a file a worker process sees) is looked at between slices."""
    from mission.service.planning import StopFlag

    stop = StopFlag(str(tmp_path))
    problem = Problem(random_scene(2, (24, 24), 8, obstacles=0.1, gamma=1.0, tether=12.0))
    seen = []

    def progress(report):  # the flag goes up from within the search, after its first reports
        seen.append(report)
        if len(seen) == 3:
            stop.set()

    try:
        plan = get_planner("exact", engine="compiled", stop=stop, progress=progress, progress_every=0.0).solve(problem)
    finally:
        stop.discard()
    assert len(seen) >= 3, "the search finished before the flag went up: pick a harder scene"
    assert plan.stats["stopped"] == "interrupted" and not plan.stats["proven"]
    assert plan.stats["upper_bound"] >= plan.utility > 0


@pytest.mark.slow
def test_compiled_state_is_per_solve():
    """Two solves in a row (and a problem solved twice) give the same answer: nothing of one
    search is left in the next."""
    problem = Problem(random_scene(4, (6, 6), 8, obstacles=0.1, tether=4.0, gamma=0.9))
    a = get_planner("exact", engine="compiled").solve(problem)
    b = get_planner("exact", engine="compiled").solve(problem)
    assert a.cells == b.cells and a.stats["nodes"] == b.stats["nodes"]
    assert np.isfinite(a.stats["root_bound"])


def test_stale_kernels_are_dropped_when_a_file_they_inline_changes(tmp_path):
    """numba's cache keys bnb_kernels by its own file; cachedir.drop_stale removes its cached
    kernels when fast_kernels.py (inlined into them) changes, and only then."""
    from planner.cachedir import drop_stale

    dep = tmp_path / "fast_kernels.py"
    dep.write_text("x = 1\n")
    cache = tmp_path / "cache"
    cache.mkdir()
    kept = cache / "fast_kernels._search-1.py311.nbi"
    files = [cache / "bnb_kernels.resume-1.py311.nbi", cache / "bnb_kernels.resume-1.py311.1.nbc"]
    for f in [*files, kept]:
        f.write_bytes(b"")
    assert drop_stale(cache, "bnb_kernels", [dep])  # no stamp yet: what is there may be stale
    assert not any(f.exists() for f in files) and kept.exists()
    for f in files:
        f.write_bytes(b"")  # compiled again
    assert not drop_stale(cache, "bnb_kernels", [dep]) and all(f.exists() for f in files)
    dep.write_text("x = 2\n")  # the other file changed
    assert drop_stale(cache, "bnb_kernels", [dep]) and not any(f.exists() for f in files)


@pytest.mark.slow
def test_aspiration_proves_demo_2d_where_the_plain_search_does_not():
    """The issue's case: approx's plan is 4.4 % short of the optimum; with aspiration the
    optimum is found and proven in a few thousand nodes, the plain search has not found it
    after 20 000 (node limits, not times: the same on any machine)."""
    from mission.scenes import load_scene

    problem = Problem(load_scene("demo-2d"))
    plain = get_planner("exact", engine="compiled", aspiration=False, node_limit=20_000).solve(problem)
    aspired = get_planner("exact", engine="compiled", node_limit=20_000).solve(problem)
    assert aspired.stats["proven"] and aspired.stats["floors"] >= 1
    assert not plain.stats["proven"] and plain.utility < aspired.utility * (1 - 0.02)
    assert aspired.utility == pytest.approx(0.5058949947879634, rel=1e-12)
