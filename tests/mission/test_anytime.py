"""The anytime service: approx's plan is proposed at once, then `exact` improves it while it
awaits approval (docs/mission.md, "Improving a proposal while it awaits approval"). Real
service, real Zenoh on 127.0.0.1, the simulated vehicle over loopback MAVLink."""

from __future__ import annotations

import pytest

from mission.scenes import load_scene
from planner import plan_scene, scene_from_dict

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]

#: A 6x6 4-connected scene at gamma 1.0 (bench.scenes.grid_scene seed 18, start random) on
#: which approx is not optimal (utility 0.6859 against 0.7444) and exact proves the
#: optimum in about 30 ms.
SUBOPTIMAL = {
    "format": "vantage.scene/1", "resolution": 1.0, "origin": [0.0, 0.0],
    "occupancy": ["...#..", "......", "...#..", ".....#", "......", "......"],
    "start": [4, 5], "connectivity": 4, "gamma": 1.0, "altitude": 1.5,
    "rewards": [[0.12, 0.171, 0.728, 0.126, 0.017, 0.0], [0.395, 0.703, 0.7, 0.214, 0.225, 0.052],
                [0.023, 0.135, 0.752, 0.0, 0.348, 0.345], [0.241, 0.0, 0.941, 0.932, 0.0, 0.652],
                [0.574, 0.0, 0.0, 0.532, 0.753, 0.0], [0.618, 0.487, 0.0, 0.754, 0.71, 0.155]],
}


def test_the_proposal_is_replaced_by_the_proven_optimum_and_the_old_id_is_stale(mission_stack_factory):
    scene = scene_from_dict(SUBOPTIMAL)
    approx, exact = plan_scene(scene, "approx"), plan_scene(scene, "exact")
    assert exact.stats["proven"] and exact.utility > approx.utility * 1.05  # the scene is what the test needs
    st = mission_stack_factory(scene, settings=["planner.improve_seconds=20"])
    c = st.client
    st.publish_scene()
    first = c.wait_plan("proposed", timeout=20)
    assert first["algorithm"] == "approx" and first["utility"] == pytest.approx(approx.utility, rel=1e-9)
    better = c.wait("plan", lambda p: p["state"] == "proposed" and p["id"] != first["id"], 20)
    assert better["algorithm"] == "exact" and better["gap"] == 0.0 and better["stats"]["proven"]
    assert better["utility"] == pytest.approx(exact.utility, rel=1e-9)
    assert [tuple(x) for x in better["path"]] == [tuple(x) for x in exact.cells]
    assert better["scene_revision"] == first["scene_revision"]
    assert "proven optimal" in better["reason"] and first["id"] in better["reason"]
    old = c.wait("plan", lambda p: p["id"] == first["id"] and p["state"] == "superseded", 5)
    gain = 100 * (exact.utility / approx.utility - 1)
    assert f"improved: utility +{gain:.1f}%, proven optimal" in old["reason"] and better["id"] in old["reason"]
    entry = c.wait_event("plan_improvement", timeout=5)["data"]
    assert entry["outcome"] == "replaced" and entry["plan_id"] == first["id"] and entry["proven"]
    state = c.wait("state", lambda s: s["pending_plan_id"] == better["id"], 5)
    assert state["state"] == "awaiting_approval"
    stale = c.command("approve", first["id"])
    assert not stale["ok"] and "stale" in stale["reason"] and better["id"] in stale["reason"]
    assert c.command("approve", better["id"])["ok"]
    c.wait("plan", lambda p: p["id"] == better["id"] and p["state"] == "flown", 60)
    assert not st.sim.state().collisions


def test_an_approved_plan_is_never_swapped(mission_stack_factory):
    # demo-2d: exact stays unproven for far longer than this budget, so the improvement is
    # still running when the operator approves; in a worker process, the stop crosses over
    st = mission_stack_factory(load_scene("demo-2d"), worker="process", settings=["planner.improve_seconds=60"])
    c = st.client
    st.publish_scene()
    first = c.wait_plan("proposed", timeout=30)
    assert c.command("approve", first["id"])["ok"]
    entry = c.wait_event("plan_improvement", timeout=20)["data"]  # long before the 60 s budget
    assert entry["outcome"] == "dropped" and entry["plan_id"] == first["id"]
    assert f"plan {first['id']} approved" in entry["reason"] and entry["improve_s"] < 20
    c.wait_state("executing", timeout=10)
    assert [p["id"] for p in c.plans if p["state"] == "proposed"] == [first["id"]]
    assert c.wait("state", lambda s: s["plan_id"] == first["id"], 5)["pending_plan_id"] is None


def test_auto_approval_runs_no_improvement(mission_stack_factory):
    scene = scene_from_dict(SUBOPTIMAL)
    st = mission_stack_factory(scene, approval="auto", settings=["planner.improve_seconds=20"])
    c = st.client
    st.publish_scene()
    first = c.wait_plan("approved", timeout=20)
    c.wait("plan", lambda p: p["id"] == first["id"] and p["state"] == "flown", 60)
    assert [p["id"] for p in c.plans if p["state"] in ("proposed", "approved")] == [first["id"]] * 2
    assert not [e for e in c.events if e["kind"] == "plan_improvement"]


def _big_scene(blocked_extra=None):
    """100x100 8-connected with a POI: one node of exact's paired bound takes seconds here,
    so a stopped improvement does not notice its stop for a while."""
    import numpy as np

    from planner.scene import encode_occupancy

    rng = np.random.default_rng(1)
    blocked = rng.random((100, 100)) < 0.12
    blocked[:3, :3] = False
    if blocked_extra is not None:
        blocked[blocked_extra] = True
    return scene_from_dict({"format": "vantage.scene/1", "resolution": 0.25, "occupancy": encode_occupancy(blocked),
                            "start": [1, 1], "connectivity": 8, "poi": {"position": [12.0, 12.0]}})


@pytest.mark.timeout(300)
def test_a_new_map_does_not_wait_for_the_improvement(mission_stack_factory):
    """The improvement has a worker of its own: a new map is planned while the old search
    is still in a long node, and that search is dropped (its worker replaced when it does
    not stop within a second)."""
    scene = _big_scene()
    st = mission_stack_factory(scene, worker="process", settings=["planner.improve_seconds=600",
                                                                  "planner.improve_max_cells=20000"])
    c = st.client
    st.publish_scene()
    first = c.wait_plan("proposed", timeout=60)
    # the improvement has been running for a while: its worker warmed up, the search in
    # its seed or in a node (one takes seconds here)
    c.wait("state", lambda s: (s.get("improving") or {}).get("plan_id") == first["id"]
           and s["improving"]["elapsed_s"] >= 5, 120)
    mark = len(c.plans)
    st.publish_scene(_big_scene(blocked_extra=(50, 50)))
    second = c.wait("plan", lambda p: p["state"] == "proposed" and p["id"] != first["id"], 60, since=mark)
    assert second["algorithm"] == "approx" and second["scene_revision"] != first["scene_revision"]
    dropped = c.wait_event("plan_improvement", timeout=30)["data"]
    assert dropped["outcome"] == "dropped" and dropped["plan_id"] == first["id"]
    assert "a new planning request" in dropped["reason"]
    # the second proposal's own improvement starts in the (possibly replaced) improvement worker
    c.wait("state", lambda s: (s.get("improving") or {}).get("plan_id") == second["id"], 60)


def test_a_map_over_improve_max_cells_is_not_improved(mission_stack_factory):
    st = mission_stack_factory(_big_scene(), settings=["planner.improve_seconds=60"])
    c = st.client
    st.publish_scene()
    first = c.wait_plan("proposed", timeout=60)
    entry = c.wait_event("plan_improvement", timeout=10)["data"]
    assert entry["outcome"] == "skipped" and entry["plan_id"] == first["id"]
    assert "10000 cells, over planner.improve_max_cells (4096)" in entry["reason"]
    assert c.wait("state", lambda s: s["pending_plan_id"] == first["id"], 5)["improving"] is None
