"""The altitude state element (docs/risk-model.md, "Altitude"): its clearances and levels,
its range checks, that it is off by default (bundled plans bitwise unchanged) and that,
turned on, it keeps a plan away from the floor."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from mission.scenes import bundled_scenes, load_scene
from planner import Problem, get_planner, greedy_plan, scene_from_dict
from planner.errors import SceneError
from planner.risk import STATE_ELEMENTS, Altitude, RiskModel, vertical_clearance


def _scene(blocked, **extra):
    data = {"format": "vantage.scene/1", "resolution": extra.pop("resolution", 0.5),
            "occupancy": np.asarray(blocked, dtype=int).tolist(), "start": extra.pop("start", [0, 0, 0])}
    data.update(extra)
    return scene_from_dict(data)


def _clearance_by_hand(blocked, resolution):
    """Walk each column cell by cell: metres from the centre to the nearest blocked face
    below and above (the grid's outside blocked)."""
    nx, ny, nz = blocked.shape
    out = np.zeros(blocked.shape)
    for i, j, k in itertools.product(range(nx), range(ny), range(nz)):
        down = k - 1
        while down >= 0 and not blocked[i, j, down]:
            down -= 1
        up = k + 1
        while up < nz and not blocked[i, j, up]:
            up += 1
        out[i, j, k] = min(k - (down + 0.5), (up - 0.5) - k) * resolution
    return out


def test_altitude_is_registered():
    assert STATE_ELEMENTS["altitude"] is Altitude and Altitude.weight == "w_alt"


def test_vertical_clearance_of_a_column():
    blocked = np.zeros((1, 1, 8), bool)
    blocked[0, 0, 3] = True  # a shelf: floor of the cells above it, ceiling of those below
    got = vertical_clearance(_scene(blocked))[0, 0]
    # cells 0..2 under the shelf: 0.5, 1.5 below / 2.5, 1.5, 0.5 above; cells 4..7 over it
    expected = np.array([0.5, 1.5, 0.5, np.nan, 0.5, 1.5, 1.5, 0.5]) * 0.5
    free = ~blocked[0, 0]
    assert got[free] == pytest.approx(expected[free])


def test_vertical_clearance_matches_a_walk_on_random_grids():
    rng = np.random.default_rng(7)
    for _ in range(5):
        blocked = rng.random((4, 3, 7)) < 0.3
        blocked[0, 0, 0] = False
        got = vertical_clearance(_scene(blocked, resolution=0.25))
        want = _clearance_by_hand(blocked, 0.25)
        assert got[~blocked] == pytest.approx(want[~blocked], abs=1e-12)


def test_altitude_levels_follow_the_formula():
    blocked = np.zeros((1, 1, 8), bool)
    # resolution 0.5: clearances 0.25, 0.75, 1.25, 1.75 m up to the middle
    scene = _scene(blocked, risk={"w_alt": 1.0})
    p = scene.risk_params
    assert (p.alt_min, p.alt_safe) == (0.25, 1.5)  # 0.5 and 3 x resolution
    level = Altitude().compute(scene, p)[0, 0]
    assert level[:4] == pytest.approx([1.0, 0.6, 0.2, 0.0])
    assert level[4:] == pytest.approx([0.0, 0.2, 0.6, 1.0])  # the ceiling, symmetric
    explicit = _scene(blocked, risk={"w_alt": 1.0, "alt_min": 0.5, "alt_safe": 1.0})
    assert Altitude().compute(explicit, explicit.risk_params)[0, 0, :4] == pytest.approx([1.0, 0.5, 0.0, 0.0])


def test_altitude_in_2d_is_the_flight_altitude():
    data = {"format": "vantage.scene/1", "resolution": 0.5, "occupancy": ["...", "..."], "start": [0, 0],
            "altitude": 0.5, "risk": {"w_alt": 1.0, "alt_min": 0.25, "alt_safe": 1.0}}
    scene = scene_from_dict(data)
    assert np.all(vertical_clearance(scene) == 0.5)
    assert np.all(Altitude().compute(scene, scene.risk_params) == pytest.approx(2 / 3))
    # it enters the state mean with its weight
    rm = RiskModel(scene)
    prox = RiskModel(dataclasses.replace(scene, risk=dataclasses.replace(scene.risk, w_alt=0.0)))
    w = scene.risk_params
    expected = (w.w_prox * rm.state_levels["proximity"] + w.w_vis * rm.state_levels["visibility"]
                + w.w_alt * 2 / 3) / (w.w_prox + w.w_vis + w.w_alt)
    assert rm.state_risk == pytest.approx(expected)
    assert "altitude" not in prox.state_levels


@pytest.mark.parametrize("risk, field", [
    ({"alt_min": 1.0, "alt_safe": 1.0}, "risk.alt_safe"),
    ({"alt_min": 2.0, "alt_safe": 1.0}, "risk.alt_safe"),
    ({"alt_safe": 500.0}, "risk.alt_safe"),
    ({"w_alt": -1.0}, "risk.w_alt"),
    ({"alt_min": float("nan")}, "risk.alt_min"),
    ({"w_prox": 0.0, "w_vis": 0.0, "w_alt": 0.0}, "risk.w_prox"),
])
def test_altitude_settings_are_range_checked(risk, field):
    data = {"format": "vantage.scene/1", "resolution": 0.5, "occupancy": ["...", "..."], "start": [0, 0],
            "risk": risk}
    with pytest.raises(SceneError) as e:
        scene_from_dict(data)
    assert e.value.field == field


def test_altitude_alone_is_a_usable_state_risk():
    data = {"format": "vantage.scene/1", "resolution": 0.5, "occupancy": ["...", "..."], "start": [0, 0],
            "risk": {"w_prox": 0.0, "w_vis": 0.0, "w_alt": 1.0}}
    assert scene_from_dict(data).risk_params.w_alt == 1.0


@pytest.mark.parametrize("name", sorted(bundled_scenes()))
def test_the_default_leaves_every_bundled_state_risk_bitwise_unchanged(name):
    scene = load_scene(name)
    assert scene.risk_params.w_alt == 0.0
    default = RiskModel(scene)
    without = RiskModel(scene, state_elements=("proximity", "visibility"))
    assert "altitude" not in default.state_levels
    assert np.array_equal(default.state_risk_flat, without.state_risk_flat)


@pytest.mark.parametrize("name", [n for n in sorted(bundled_scenes()) if load_scene(n).ndim == 2])
def test_the_default_leaves_bundled_2d_plans_unchanged(name):
    scene = load_scene(name)
    default = get_planner("approx").solve(Problem(scene))
    without = get_planner("approx").solve(Problem(scene, RiskModel(scene, state_elements=("proximity", "visibility"))))
    assert default.cells == without.cells
    assert (default.utility, default.risk) == (without.utility, without.risk)


@pytest.mark.slow
def test_demo_3d_plan_is_the_same_with_altitude_on():
    """Why it stays off in 3-D too: proximity already counts the floor and the ceiling."""
    scene = load_scene("demo-3d")
    base = get_planner("approx").solve(Problem(scene))
    h = vertical_clearance(scene)
    assert min(h[c] for c in base.cells) == pytest.approx(0.875)
    assert all(c[2] == 4 for c in base.cells)  # 1.0 m
    for w in (1.0, 2.0):
        on = dataclasses.replace(scene, risk=dataclasses.replace(scene.risk, w_alt=w))
        assert get_planner("approx").solve(Problem(on)).cells == base.cells
    # the greedy path climbs under the ceiling to pass over an obstacle; the plan does not
    greedy = greedy_plan(Problem(scene))
    assert min(h[c] for c in greedy.cells) == pytest.approx(0.125)


@pytest.fixture(scope="module")
def room():
    """An empty 5x5x12 room of 0.25 m cells, viewpoint quality rising towards the floor."""
    nz = 12
    rewards = np.zeros((5, 5, nz))
    for k in range(nz):
        rewards[:, :, k] = 1.0 - k / nz
    return {"format": "vantage.scene/1", "resolution": 0.25, "occupancy": np.zeros((5, 5, nz), int).tolist(),
            "start": [2, 2, 6], "connectivity": 6, "rewards": rewards.tolist()}


@pytest.mark.parametrize("algorithm", ["approx", "exact"])
def test_altitude_on_keeps_the_plan_off_the_floor(room, algorithm):
    off = scene_from_dict(room)
    on = scene_from_dict({**room, "risk": {"w_alt": 1.0, "alt_min": 0.25, "alt_safe": 1.0}})
    h = vertical_clearance(off)
    plan_off = get_planner(algorithm).solve(Problem(off))
    plan_on = get_planner(algorithm).solve(Problem(on))
    assert min(h[c] for c in plan_off.cells) == pytest.approx(0.625)
    assert min(h[c] for c in plan_on.cells) == pytest.approx(1.125)
    assert min(h[c] for c in plan_on.cells) >= on.risk_params.alt_safe  # no altitude risk taken


def _with_altitude(scene, **risk):
    return dataclasses.replace(scene, risk=dataclasses.replace(scene.risk, w_alt=1.0, **risk))


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("combination", ["weighted", "probabilistic"])
def test_risk_with_altitude_matches_the_oracle(seed, combination):
    from tests.helpers import oracle_risk, random_scene, random_walk

    shape = (3, 3, 4) if seed % 2 else (4, 4)
    scene = _with_altitude(random_scene(seed, shape=shape, connectivity=6 if len(shape) == 3 else 8,
                                        combination=combination), alt_safe=1.0)
    rm = RiskModel(scene)
    rng = np.random.default_rng(seed)
    for _ in range(5):
        path = random_walk(scene, rng)
        assert rm.evaluate(path).risk == pytest.approx(oracle_risk(scene, path), rel=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_exact_equals_bruteforce_with_altitude_on(seed):
    from tests.helpers import random_scene

    scene = _with_altitude(random_scene(seed, shape=(2, 3, 3), connectivity=6))
    problem = Problem(scene)
    exact, brute = get_planner("exact").solve(problem), get_planner("bruteforce").solve(problem)
    assert exact.stats["proven"]
    assert exact.utility == pytest.approx(brute.utility, rel=1e-9)
