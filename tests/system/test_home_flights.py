"""The vehicle's home, end to end: the simulated vehicle (real MAVLink on loopback), the
service and a client (real Zenoh). A home is never guessed: a map without a start plans
from where the vehicle's GPS puts it, or waits and says why; two sources that disagree
stop planning, naming both."""

from __future__ import annotations

import dataclasses

import pytest

from mission.scenes import load_scene
from mission.testing import scene_messages

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]


def _publish(stack, scene, *, start="keep"):
    """Publish ``scene`` with its map's ``start`` kept, dropped (None) or replaced."""
    m, poi, rewards = scene_messages(scene)
    if start is None:
        m.pop("start")
    elif start != "keep":
        m["start"] = list(start)
    stack.client.publish("poi", poi)
    stack.client.publish("map", m)


def _home(state):
    return state.get("home") or {}


def test_a_map_without_a_start_plans_from_where_the_vehicles_gps_puts_it(mission_stack_factory):
    """The crash this guards against: the vehicle at cell (3, 2), a map without a start
    planned from the first free cell (0, 0), and the vehicle, believing it was there,
    flew its path shifted into an obstacle."""
    demo = load_scene("demo-2d")
    assert tuple(demo.start) == (3, 2) and not demo.blocked[0, 0]
    st = mission_stack_factory(demo, speed=1.5, hold_seconds=0.3)
    c = st.client
    _publish(st, demo, start=None)
    plan = c.wait_plan("proposed", timeout=60)
    assert plan["path"][0] == [3, 2]
    assert plan["home_source"] == "gps" and plan["start_source"] in ("telemetry", "gps")
    state = c.wait("state", lambda s: _home(s).get("source") == "gps", timeout=10)
    assert _home(state)["cell"] == [3, 2]
    assert c.command("approve", plan["id"])["ok"]
    c.wait_state("done", timeout=90)
    assert not st.sim.state().collisions


def test_without_a_start_or_a_geo_reference_the_service_waits_for_a_home_and_says_why(mission_stack_factory):
    demo = dataclasses.replace(load_scene("demo-2d"), geo=None)
    st = mission_stack_factory(demo)
    c = st.client
    _publish(st, demo, start=None)
    state = c.wait("state", lambda s: "waiting for a home" in (s.get("reason") or ""), timeout=20)
    assert state["state"] == "idle" and _home(state)["enu"] is None
    assert "the map has no start" in state["reason"] and "no geo reference" in state["reason"]
    replan = c.command("replan")
    assert not replan["ok"] and replan["reason"].startswith("no home: waiting for a home")
    assert not c.plans
    # a map that says where the vehicle is: planned from there
    _publish(st, demo)
    plan = c.wait_plan("proposed", timeout=60)
    assert plan["path"][0] == list(demo.start) and plan["home_source"] == "map"


def test_a_map_start_the_vehicles_gps_contradicts_stops_planning_naming_both(mission_stack_factory):
    demo = load_scene("demo-2d")
    st = mission_stack_factory(demo)
    c = st.client
    _publish(st, demo, start=(0, 0))
    state = c.wait("state", lambda s: "disagree" in (_home(s).get("problem") or ""), timeout=30)
    problem = _home(state)["problem"]
    assert "the map's start (0.00, 0.00, 0.00)" in problem and "the vehicle's GPS position (0.75, 0.50)" in problem
    assert state["state"] == "idle" and "disagree" in state["reason"]
    # a plan proposed from the map's start alone, before the vehicle's GPS was heard, is
    # superseded, and approving it is refused
    latest = {p["id"]: p for p in c.plans}
    assert not [p for p in latest.values() if p["state"] == "proposed"]
    for plan in latest.values():
        assert plan["state"] == "superseded" and "home changed" in plan["reason"]
        refused = c.command("approve", plan["id"])
        assert not refused["ok"] and "stale" in refused["reason"]
    mark = len(c.plans)
    _publish(st, demo)  # the map corrected
    plan = c.wait("plan", lambda p: p["state"] == "proposed" and p["path"][0] == [3, 2], timeout=60, since=mark)
    assert plan["home_source"] == "map"


def test_an_auto_approved_plan_from_a_home_the_vehicle_contradicts_never_takes_off(mission_stack_factory):
    demo = load_scene("demo-2d")
    st = mission_stack_factory(demo, approval="auto")
    c = st.client
    _publish(st, demo, start=(0, 0))
    state = c.wait("state", lambda s: "disagree" in (_home(s).get("problem") or ""), timeout=30)
    assert state["state"] in ("idle", "holding")
    for plan in {p["id"]: p for p in c.plans}.values():
        assert plan["state"] in ("rejected", "superseded"), plan
    taken_off = [e for e in c.events if e["kind"] == "takeoff"]
    assert not taken_off and not st.sim.state().armed and not st.sim.state().collisions
