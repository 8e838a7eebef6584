"""One tether, three views (issue 15): on a flown demo path that wraps the tether around an
obstacle, the simulated vehicle's tether (measured: TETH_LEN / TETH_CP over MAVLink and the
simulator's own state), the service's modelled tether (``tether_length_modelled``,
``tether_contacts_modelled`` in the state message) and the planner's tether length
(:meth:`planner.risk.RiskModel.evaluate`) agree.

Real Zenoh sessions on 127.0.0.1 and real MAVLink over loopback UDP to our simulator; the
stack is stopped by the fixture."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from mission.scenes import load_scene
from planner import Problem
from planner.scene import scene_from_dict, scene_to_dict
from planner.tether import TetherModel

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]


def _wrapping_demo():
    """demo-2d with the point of interest behind the obstacles: the plan's tether wraps."""
    return scene_from_dict(dict(scene_to_dict(load_scene("demo-2d")), poi={"position": [1.0, 3.5]}))


def test_sim_service_and_planner_agree_on_a_flown_path(mission_stack_factory):
    scene = _wrapping_demo()
    st = mission_stack_factory(scene, hold_seconds=60.0)
    c = st.client
    st.publish_scene()
    plan = c.wait_plan("proposed", timeout=30)
    cells = [tuple(x) for x in plan["path"]]
    evaluation = Problem(scene).risk_model.evaluate(cells)
    planar, contacts = evaluation.tether_length[-1], evaluation.contacts[-1]
    assert contacts >= 1, "this path must wrap the tether around an obstacle"
    assert c.command("approve", plan["id"])["ok"]
    c.wait_event("progress", timeout=60, predicate=lambda e: e["data"]["index"] >= len(cells))
    goal = scene.cell_to_world(cells[-1])
    deadline = time.monotonic() + 30
    while True:  # settled over the viewpoint
        s = st.sim.state()
        if np.hypot(*(np.asarray(s.position_enu[:2]) - goal)) < 0.03 and np.linalg.norm(s.velocity_enu) < 0.05:
            break
        assert time.monotonic() < deadline, f"the vehicle did not settle at {goal}: {s.position_enu}"
        time.sleep(0.05)
    height = float(s.position_enu[2] - st.sim.home_enu[2])
    # the planner's length is in the plane; the simulator's tether also climbs to the vehicle
    expected = math.hypot(planar, height)
    assert s.tether_contacts == contacts
    assert s.tether_length == pytest.approx(expected, abs=0.05)
    # the service's model, from a state message sent after the vehicle settled
    mark = len(c.states)
    deadline = time.monotonic() + 10
    while True:
        fresh = [m for m in c.states[mark:] if (m.get("vehicle") or {}).get("tether_length_modelled") is not None]
        if fresh:
            v = fresh[-1]["vehicle"]
            break
        assert time.monotonic() < deadline, "no state message with the modelled tether"
        time.sleep(0.05)
    assert v["tether_contacts"] == contacts  # measured, over MAVLink
    assert v["tether_length"] == pytest.approx(expected, abs=0.1)
    assert len(v["tether_contacts_modelled"]) == contacts
    assert v["tether_length_modelled"] == pytest.approx(expected, abs=0.05)
    # the same contact points: the obstacle corners of the planner's replay, map ENU
    replay = TetherModel.for_scene(scene).replay(cells)
    assert np.allclose(v["tether_contacts_modelled"], scene.cell_to_world(replay.contact_points))
    assert not st.sim.state().collisions
