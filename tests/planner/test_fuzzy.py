"""The fuzzy combination (docs/risk-model.md, "fuzzy"): membership functions, the rule
base against a textbook Sugeno system, monotonicity (in floating point, and along random
paths), the breakdown's Shapley split, the compiled kernel's copies bitwise, every planner
on fuzzy scenes, through the command line too."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mission.scenes import load_scene
from planner import Problem, RiskModel, fuzzy, get_planner, greedy_plan
from planner.approx import backtrack
from planner.config import RiskConfig
from planner.errors import InfeasiblePath
from tests.helpers import oracle_risk, oracle_sugeno, random_scene, random_walk

ROOT = Path(__file__).resolve().parents[2]
FAST = settings(max_examples=200, deadline=None)
SLOW = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])

nonneg = st.floats(0.0, 50.0, allow_nan=False)
unit = st.floats(0.0, 1.0, allow_nan=False)


@st.composite
def fuzzy_configs(draw):
    """A valid RiskConfig with random fuzzy rule parameters (a convex output scale)."""
    mid = draw(st.floats(0.1, 10.0))
    high = mid + draw(st.floats(0.1, 10.0))
    steps = sorted(draw(st.lists(st.floats(0.0, 5.0), min_size=4, max_size=4)))
    out = np.cumsum(steps)
    cfg = RiskConfig(combination="fuzzy", risk_floor=draw(st.floats(0.01, 1.0)), fuzzy_state_mid=mid,
                     fuzzy_state_high=high, fuzzy_path_mid=draw(st.floats(0.05, 0.95)),
                     fuzzy_low=float(out[0]), fuzzy_medium=float(out[1]), fuzzy_high=float(out[2]),
                     fuzzy_very_high=float(out[3])).resolved(0.5)
    assert cfg.validate() == []
    return cfg


def test_membership_functions_are_shoulders():
    m = fuzzy.membership
    assert m(0.0, 1.0, 8.0) == 0.0 and m(1.0, 1.0, 8.0) == 0.0  # up to lo: not risky at all
    assert m(4.5, 1.0, 8.0) == 0.5
    assert m(8.0, 1.0, 8.0) == 1.0 and m(30.0, 1.0, 8.0) == 1.0  # from hi: fully
    xs = np.linspace(-1, 10, 200)
    ys = [m(x, 1.0, 8.0) for x in xs]
    assert all(b >= a for a, b in zip(ys, ys[1:]))
    assert np.array_equal(fuzzy.membership_array(xs, 1.0, 8.0), ys)


def test_default_rule_table_is_the_documented_one():
    p = RiskConfig().resolved(0.25)
    z = fuzzy.rule_table(p)
    f = p.risk_floor
    assert z == [[f, f + 2.5, f + 5.0], [f + 2.5, f + 5.0, f + 8.0], [f + 5.0, f + 8.0, f + 12.0]]
    text = (ROOT / "docs" / "risk-model.md").read_text()
    for row in ("| S low | none | low | medium |", "| S medium | low | medium | high |",
                "| S high | medium | high | very high |"):
        assert row in text


@FAST
@given(cfg=fuzzy_configs(), i=st.integers(0, 2), j=st.integers(0, 2))
def test_the_rules_fire_alone_at_their_peaks(cfg, i, j):
    # at the peaks of S's term i and P's term j only rule (i, j) fires: the output is its consequent
    s = (0.0, cfg.fuzzy_state_mid, cfg.fuzzy_state_high)[i]
    p = (0.0, cfg.fuzzy_path_mid, 1.0)[j]
    assert fuzzy.combine(s, p, fuzzy.pack(cfg)) == pytest.approx(fuzzy.rule_table(cfg)[i][j], rel=1e-12, abs=1e-12)


@FAST
@given(cfg=fuzzy_configs(), s=nonneg, p=unit)
def test_combine_is_the_textbook_sugeno_system(cfg, s, p):
    fz = fuzzy.pack(cfg)
    assert fuzzy.combine(s, p, fz) == pytest.approx(oracle_sugeno(cfg, s, p), rel=1e-12, abs=1e-12)
    assert float(fuzzy.combine_array(s, p, fz)) == fuzzy.combine(s, p, fz)
    own_state, own_path, both = fuzzy.terms(s, p, fz)
    assert min(own_state, own_path, both) >= 0
    assert cfg.risk_floor + own_state + own_path + both == pytest.approx(fuzzy.combine(s, p, fz), rel=1e-12)


@FAST
@given(cfg=fuzzy_configs(), s=nonneg, ds=nonneg, p=unit, dp=unit, ulps=st.integers(0, 3))
def test_combine_never_decreases_in_either_input_in_floating_point(cfg, s, ds, p, dp, ulps):
    fz = fuzzy.pack(cfg)
    s2 = s + ds
    p2 = min(1.0, p + dp)
    for _ in range(ulps):  # neighbours a few ulps up: rounding must not break the order either
        s2, p2 = np.nextafter(s2, np.inf), min(1.0, np.nextafter(p2, np.inf))
    assert fuzzy.combine(s, p, fz) <= fuzzy.combine(s2, p, fz)
    assert fuzzy.combine(s, p, fz) <= fuzzy.combine(s, p2, fz)
    assert fuzzy.combine(s, p, fz) <= fuzzy.combine(s2, p2, fz)


@FAST
@given(cfg=fuzzy_configs(), s=st.floats(0.0, 1e3), p=unit, x=st.floats(-5.0, 50.0), lo=st.floats(0.0, 10.0),
       width=st.floats(1e-3, 20.0))
@pytest.mark.slow
def test_compiled_copies_are_bitwise_the_python_functions(cfg, s, p, x, lo, width):
    from planner import fast_kernels

    fz = fuzzy.pack(cfg)
    assert fast_kernels._fuzzy_combine(s, p, np.array(fz)) == fuzzy.combine(s, p, fz)
    assert fast_kernels._membership(x, lo, lo + width) == fuzzy.membership(x, lo, lo + width)


@SLOW
@given(seed=st.integers(0, 10_000), case=st.sampled_from([((6, 6), 8, None), ((5, 5), 4, 3.0), ((7, 5), 8, 4.0),
                                                          ((3, 4, 3), 26, None), ((3, 3, 3), 6, 2.5)]),
       walk=st.integers(0, 2**32 - 1))
def test_fuzzy_risk_never_decreases_along_random_paths(seed, case, walk):
    """The stated property: along a path the risk of every prefix is at most the next's,
    because S and every element's level only grow and the risk is monotone in each."""
    shape, conn, tether = case
    scene = random_scene(seed, shape, conn, tether=tether, combination="fuzzy", obstacles=0.2)
    model = RiskModel(scene)
    path = random_walk(scene, np.random.default_rng(walk), max_len=20)
    try:
        risks = model.cumulative_risk(path)
    except InfeasiblePath:  # the tether over its limit: keep the feasible prefix
        ok = 1
        while ok < len(path):
            try:
                model.evaluate(path[: ok + 1])
            except InfeasiblePath:
                break
            ok += 1
        path = path[:ok]
        risks = model.cumulative_risk(path)
    assert all(a <= b for a, b in zip(risks, risks[1:])), risks
    # every element's level along the way, and S, never decrease
    grid = scene.grid
    label = model.start(grid.index(path[0]))
    prev = (label.state_acc, model.path_levels(label))
    for a, b in zip(path[:-1], path[1:]):
        label = model.extend(label, grid.index(b), grid.move_index(np.subtract(b, a)))
        now = (label.state_acc, model.path_levels(label))
        assert now[0] >= prev[0] and all(y >= x for x, y in zip(prev[1], now[1]))
        prev = now
    assert risks[-1] == model.evaluate(path).risk


def test_breakdown_is_the_shapley_split_and_adds_up():
    scene = load_scene("demo-2d")
    scene = dataclasses.replace(scene, risk=dataclasses.replace(scene.risk, combination="fuzzy"))
    model = RiskModel(scene)
    plan = greedy_plan(Problem(scene, risk_model=model))  # through the pass: every element has a level
    ev = model.evaluate(plan.cells)
    rows = {r["element"]: r for r in ev.breakdown}
    assert sum(r["contribution"] for r in ev.breakdown) == pytest.approx(ev.risk, rel=1e-12)
    fz = model.fuzzy
    S = rows["state"]["value"]
    path_rows = [r for r in ev.breakdown if r["kind"] == "path"]
    weights = dict(zip([e.name for e in model.path_elements], model.path_weights))
    P = sum(weights[r["element"]] * r["risk"] for r in path_rows) / sum(weights.values())
    f = fuzzy.combine
    shapley_state = 0.5 * ((f(S, P, fz) - f(0.0, P, fz)) + (f(S, 0.0, fz) - f(0.0, 0.0, fz)))
    assert rows["state"]["contribution"] == pytest.approx(shapley_state, rel=1e-9)
    path_part = ev.risk - rows["floor"]["contribution"] - rows["state"]["contribution"]
    for r in path_rows:  # each path element's share of P
        share = weights[r["element"]] * r["risk"] / (P * sum(weights.values()))
        assert r["contribution"] == pytest.approx(path_part * share, rel=1e-9, abs=1e-12)
    assert rows["tether_contacts"]["contribution"] > 0 and rows["turns"]["contribution"] > 0
    # the membership functions are what the rows show as levels
    p = scene.risk_params
    assert rows["turns"]["risk"] == fuzzy.membership(rows["turns"]["value"], p.fuzzy_turns_lo, p.fuzzy_turns_hi)
    assert rows["tether_length"]["risk"] == fuzzy.membership(rows["tether_length"]["value"] / scene.tether.max_length,
                                                             p.fuzzy_tlen_lo, p.fuzzy_tlen_hi)


@pytest.mark.parametrize("name", ["demo-2d", pytest.param("demo-3d", marks=pytest.mark.slow)])
def test_bundled_scenes_order_sensibly_with_fuzzy(name):
    """The defaults' check: with fuzzy the plan still beats the greedy choice, which takes
    on more risk (the narrow passage in demo-2d) for its reward; and fuzzy charges that
    greedy path relatively more than the weighted sum does (its risks come together)."""
    scene = load_scene(name)
    fz = dataclasses.replace(scene, risk=dataclasses.replace(scene.risk, combination="fuzzy"))
    problem = Problem(fz)
    plan = get_planner("approx").solve(problem)
    greedy = greedy_plan(problem)
    assert plan.utility > greedy.utility and greedy.risk > plan.risk
    weighted = RiskModel(scene)
    assert greedy.risk / plan.risk > weighted.evaluate(greedy.cells).risk / weighted.evaluate(plan.cells).risk


@pytest.mark.parametrize("seed", range(6))
def test_exact_equals_bruteforce_with_fuzzy(seed):
    shape, conn, tether = [((3, 4), 4, None), ((3, 3), 8, None), ((4, 3), 4, 2.0), ((2, 2, 2), 26, None),
                           ((3, 3), 8, 1.6), ((4, 4), 4, None)][seed]
    problem = Problem(random_scene(seed, shape, conn, tether=tether, combination="fuzzy"))
    brute = get_planner("bruteforce").solve(problem)
    exact = get_planner("exact").solve(problem)
    assert exact.stats["proven"] is True
    assert exact.utility == pytest.approx(brute.utility, rel=1e-9)
    assert oracle_risk(problem.scene, exact.cells) == pytest.approx(exact.risk, rel=1e-12)


def test_exact_refuses_a_combination_without_the_monotonicity_proof():
    from planner.errors import PlanningError

    scene = random_scene(1, (3, 3), 4)
    unproven = dataclasses.replace(scene, risk=dataclasses.replace(scene.risk, combination="neural"))
    with pytest.raises(PlanningError, match="'neural'"):
        get_planner("exact", seed=None).solve(Problem(unproven))


@pytest.mark.parametrize("seed", range(4))
def test_compiled_approx_is_the_python_engine_with_fuzzy(seed):
    from planner import fast

    shape, conn, tether = [((6, 6), 8, None), ((6, 5), 4, 4.0), ((3, 4, 3), 26, None), ((7, 6), 8, 5.0)][seed]
    problem = Problem(random_scene(seed, shape, conn, tether=tether, combination="fuzzy", obstacles=0.2))
    assert fast.fast_path_available(problem.risk_model)
    compiled = get_planner("approx").solve(problem)
    python = get_planner("approx-python").solve(problem)
    assert compiled.stats["engine"] == "compiled"
    assert compiled.cells == python.cells and compiled.risk == python.risk and compiled.utility == python.utility
    # every label's risk, bitwise the Python evaluator's of the label's path
    model = problem.risk_model
    _, parent, risks, _, _ = fast._run(problem, False)
    L = problem.neighbours.shape[1] + 1
    checked = 0
    for lid in np.flatnonzero(np.isfinite(risks))[::7]:
        path = [problem.grid.cell(v) for v in backtrack(parent, int(lid), L)]
        assert model.cumulative_risk(path)[-1] == risks[lid]
        checked += 1
    assert checked > 5


def _scene_file(tmp_path, risk=None) -> Path:
    data = {"format": "vantage.scene/1", "resolution": 0.5, "connectivity": 8, "start": [0, 0],
            "occupancy": ["....", ".#..", "..#.", "...."], "poi": {"position": [1.5, 1.0]},
            "tether": {"max_length": 4.0}}
    if risk is not None:
        data["risk"] = risk
    path = tmp_path / "small.json"
    path.write_text(json.dumps(data))
    return path


def _plan_cli(*argv) -> dict:
    proc = subprocess.run([sys.executable, "-m", "vantage", "plan", *argv, "--json"], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@pytest.mark.slow
def test_every_planner_plans_fuzzy_through_the_command_line(tmp_path):
    """The scene's own "risk": {"combination": "fuzzy"} and --set risk.combination=fuzzy on
    a weighted scene give the same plan; every planner answers, the exact ones agree, and
    each reported risk is the documented formula's (the independent oracle)."""
    from mission.scenes import load_scene as load

    (tmp_path / "fuzzy").mkdir()
    (tmp_path / "plain").mkdir()
    in_file = _scene_file(tmp_path / "fuzzy", risk={"combination": "fuzzy"})
    plain = _scene_file(tmp_path / "plain")
    scene = load(str(in_file))
    out = {}
    for algorithm in ("approx", "approx-python", "approx-reference", "exact", "bruteforce"):
        a = _plan_cli(str(in_file), "-a", algorithm)
        b = _plan_cli(str(plain), "-a", algorithm, "--set", "risk.combination=fuzzy")
        assert a["path"] == b["path"] and a["risk"] == b["risk"], algorithm
        assert a["risk"] == pytest.approx(oracle_risk(scene, [tuple(c) for c in a["path"]]), rel=1e-12)
        assert sum(r["contribution"] for r in a["risk_breakdown"]) == pytest.approx(a["risk"], rel=1e-12)
        out[algorithm] = a
    assert out["exact"]["utility"] == pytest.approx(out["bruteforce"]["utility"], rel=1e-9)
    assert out["approx"]["path"] == out["approx-python"]["path"] == out["approx-reference"]["path"]
    # and the bundled scene, with the plan card's text
    proc = subprocess.run([sys.executable, "-m", "vantage", "plan", "demo-2d", "--set", "risk.combination=fuzzy"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    assert "  tether_contacts" in proc.stdout and "risk " in proc.stdout


@pytest.mark.slow
@pytest.mark.parametrize("argv,names", [
    (["--set", "risk.fuzzy_state_high=1"], "risk.fuzzy_state_high"),
    (["--set", "risk.fuzzy_very_high=9"], "risk.fuzzy_very_high"),
    (["--set", "risk.combination=fuzzzy"], "'fuzzzy'"),
    (["--set", "combination=fuzzy"], "'combination=fuzzy'"),
])
def test_bad_fuzzy_settings_exit_2_with_one_line(argv, names):
    proc = subprocess.run([sys.executable, "-m", "vantage", "plan", "demo-2d", *argv], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and names in lines[0], proc.stderr
