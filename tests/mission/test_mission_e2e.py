"""The mission service end to end: real Zenoh sessions on 127.0.0.1 (scouting off, fresh
ports) and real MAVLink to the simulated vehicle. Every test stops what it starts."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mission import protocol as P
from mission.scenes import load_scene
from mission.testing import MissionClient, free_tcp_port
from planner.scene import encode_occupancy

ROOT = Path(__file__).resolve().parents[2]
#: Real MAVLink, Zenoh or processes: `pytest -m "not slow"` leaves these out.
pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]


@pytest.fixture(scope="module")
def demo():
    return load_scene("demo-2d")


def _blocked_map(scene, cells):
    fields, _, _ = P.scene_to_payload(scene)
    blocked = np.array(scene.blocked)
    for c in cells:
        blocked[tuple(c)] = True
    fields["occupancy"] = encode_occupancy(blocked)
    return P.map_to_payload(fields)


def test_demo_headless_auto_flies_to_the_end():
    proc = subprocess.run([sys.executable, "-m", "vantage", "demo", "--headless", "--approve", "auto"],
                          capture_output=True, text=True, timeout=110, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "collisions: none" in proc.stdout and "utility" in proc.stdout and "final state done" in proc.stdout


def test_blocking_the_path_mid_flight_holds_at_once_and_replans(tmp_path, demo, mission_stack_factory):
    st = mission_stack_factory(demo, speed=0.5)
    c = st.client
    st.publish_scene()
    first = c.wait_plan("proposed", timeout=20)
    assert c.command("approve", first["id"])["ok"]
    c.wait_event("progress", timeout=30, predicate=lambda e: e["data"]["index"] >= 3)
    mark, mark_events = len(c.plans), len(c.events)
    remaining = [tuple(x) for x in first["path"][5:7]]
    c.publish("map", _blocked_map(demo, remaining))
    _held_at_once(c, mark_events)
    _wait_hold(st.sim, "the blocked path")
    new = c.wait_plan("proposed", timeout=10, since=mark)
    assert not set(map(tuple, new["path"])) & set(remaining)
    c.wait_state("awaiting_approval", timeout=5)
    # the old plan is stale now
    stale = c.command("approve", first["id"])
    assert not stale["ok"] and "stale" in stale["reason"]
    assert c.command("approve", new["id"])["ok"]
    c.wait_state("executing", timeout=5)
    assert not st.sim.state().collisions  # it never entered the cells blocked ahead of it


def test_poi_replans_pose_does_not_reject_and_stale_approve(tmp_path, demo, mission_stack_factory):
    st = mission_stack_factory(demo)
    c = st.client
    st.publish_scene()
    first = c.wait_plan("proposed", timeout=20)
    c.wait_state("awaiting_approval", timeout=5)
    # pose alone: no new plan
    mark = len(c.plans)
    c.publish("pose", P.pose_to_payload((0.75, 0.5, 0.0)))
    time.sleep(1.0)
    assert not [p for p in c.plans[mark:] if p["state"] == "proposed"]
    # a moved POI: a new plan, the old one superseded
    c.publish("poi", {"format": "vantage.poi/1", "position": [1.0, 3.5]})
    second = c.wait_plan("proposed", timeout=10, since=mark)
    assert second["id"] != first["id"] and second["scene_revision"] != first["scene_revision"]
    c.wait("plan", lambda p: p["id"] == first["id"] and p["state"] == "superseded", 5)
    stale = c.command("approve", first["id"])
    assert not stale["ok"] and "stale" in stale["reason"] and second["id"] in stale["reason"]
    assert "unknown" in c.command("approve", "nosuchplan")["reason"]
    # reject: idle on the ground, and the rejected plan cannot be approved afterwards
    assert c.command("reject", second["id"])["ok"]
    c.wait_state("idle", timeout=5)
    again = c.command("approve", second["id"])
    assert not again["ok"] and "rejected" in again["reason"]
    assert not c.command("hold")["ok"]


BAD = {
    "garbage": b"\x00\xff\xfe not json",
    "truncated": b'{"format": "vantage.TOPIC/1", "position": [1.0, ',
    "wrong_version": b'{"format": "vantage.TOPIC/7", "position": [1.0, 2.0]}',
}


def test_bad_messages_on_every_topic_are_counted_and_change_nothing(tmp_path, demo, mission_stack_factory):
    limits = {"map": 50_000, "poi": 2_000, "pose": 2_000, "rewards": 50_000}
    st = mission_stack_factory(demo, max_bytes=limits)
    c = st.client
    st.publish_scene()
    first = c.wait_plan("proposed", timeout=20)
    for topic in P.INPUT_TOPICS:
        for raw in BAD.values():
            c.publish(topic, raw.replace(b"TOPIC", topic.encode()))
        c.publish(topic, b'{"format": "vantage.%s/1", "pad": "%s"}' % (topic.encode(), b"x" * limits[topic]))
    expected = {t: {"garbage": 1, "truncated": 1, "wrong_version": 1, "oversized": 1} for t in P.INPUT_TOPICS}
    state = c.wait("state", lambda s: {t: s["rejected"][t] for t in P.INPUT_TOPICS} == expected, 10)
    assert state["scene_revision"] == first["scene_revision"]
    assert state["pending_plan_id"] == first["id"]
    reasons = {(e["data"]["topic"], e["data"]["reason"]) for e in c.events if e["kind"] == "rejected"}
    assert len(reasons) == 16
    # a valid update afterwards is still taken
    c.publish("poi", {"format": "vantage.poi/1", "position": [1.0, 3.5]})
    second = c.wait("plan", lambda p: p["state"] == "proposed" and p["id"] != first["id"], 10)
    assert second["scene_revision"] != first["scene_revision"]


def test_kill_9_mid_flight_then_restart_resumes_from_the_journal(tmp_path, demo):
    from vehicle.testing import running_sim

    journal = tmp_path / "j.sqlite"
    port = free_tcp_port()
    config = tmp_path / "vantage.toml"
    with running_sim(demo, speedup=4.0) as (sim, ground):
        config.write_text(
            f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n[vehicle]\nid = "k9"\nurl = "{ground}"\nspeed = 0.5\n'
            f'[planner]\nworker = "thread"\n[mission]\nhold_seconds = 0.5\n[journal]\npath = "{journal}"\n')
        cmd = [sys.executable, "-m", "vantage", "serve", "--config", str(config)]
        procs = []
        try:
            procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            with MissionClient("vantage/k9/", [f"tcp/127.0.0.1:{port}"]) as c:
                c.wait_service(20)
                fields, poi, _ = P.scene_to_payload(demo)
                c.publish("poi", P.poi_to_payload(poi))
                c.publish("map", P.map_to_payload(fields))
                plan = c.wait_plan("proposed", timeout=20)
                assert c.command("approve", plan["id"])["ok"]
                c.wait_event("progress", timeout=30, predicate=lambda e: e["data"]["index"] >= 3)
                os.kill(procs[0].pid, signal.SIGKILL)
                procs[0].wait(5)
                seen = {e["seq"] for e in c.events}
                assert sim.state().in_air
                procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
                # the console reconnects on its own; the state topic is steady, so it sees this
                mark = len(c.states)
                waiting = c.wait("state", lambda s: s["state"] == "awaiting_approval" and s["pending_plan_id"], 40,
                                 since=mark)  # always ask after a restart
                assert sim.state().in_air and sim.state().mode == "hold"
                assert c.command("approve", waiting["pending_plan_id"])["ok"]
                c.wait_state("done", timeout=60)
            from mission.journal import Journal

            with Journal(journal) as j:
                entries = j.entries()
            seqs = [e["seq"] for e in entries]
            kinds = [e["kind"] for e in entries]
            assert seqs == list(range(1, len(seqs) + 1))
            assert "resume" in kinds
            # resumed in the air: hold, replan, ask; never "on the ground" (the telemetry right
            # after connecting says disarmed and landed until the first heartbeat)
            resumed = kinds.index("resume")
            moves = [e["data"]["to"] for e in entries[resumed:] if e["kind"] == "state"]
            assert moves[:3] == ["holding", "planning", "awaiting_approval"], moves
            connected = next(e["data"] for e in entries[resumed:] if e["kind"] == "vehicle_connected")
            assert connected["in_air"] and connected["armed"] and connected["mode"] != "unknown"
            assert seen <= set(seqs), "an entry published before the kill is missing from the journal"
            assert not sim.state().collisions
        finally:
            for p in procs:
                if p.poll() is None:
                    p.terminate()
                    try:
                        p.wait(10)
                    except subprocess.TimeoutExpired:
                        p.kill()
                        p.wait()


def _with(scene, **changes):
    """``scene`` with some scene-format fields replaced (a new POI, a shorter tether...)."""
    from planner.scene import scene_from_dict, scene_to_dict

    data = scene_to_dict(scene)
    data.update(changes)
    return scene_from_dict(data)


def _tether_lengths(scene, cells):
    """The taut tether's length at each cell of a route, recomputed with the tether model
    from the anchor (not read from the service)."""
    from planner.tether import TetherModel

    t = scene.tether
    tm = TetherModel(np.array(scene.blocked), scene.resolution, tuple(t.anchor), float(t.max_length))
    cells = [tuple(c) for c in cells]
    stack = tm.initial(tm.index(tuple(t.anchor)))
    out, previous = [], tuple(t.anchor)
    for c in cells:
        if c != previous:
            stack = tm.step(stack, tm.index(previous), tm.index(c))
        out.append(tm.length(stack, tm.index(c)))
        previous = c
    return out


def _wait_hold(sim, what, timeout=30.0):
    """Wait for the vehicle's own word that it holds (a hang guard, not a stopwatch)."""
    deadline = time.monotonic() + timeout
    while sim.state().mode != "hold":
        if time.monotonic() > deadline:
            raise TimeoutError(f"the vehicle did not hold after {what}")
        time.sleep(0.01)


def _held_at_once(client, since):
    """The hold came with the change that caused it: the journal's ``safety_hold`` follows
    the entry of the change (a ``scene`` or an accepted pose's deviation) with no waypoint
    reached in between, whatever the machine's load. Returns the hold entry."""
    hold = client.wait_event("safety_hold", timeout=30, since=since)
    trigger = [e for e in client.events[since:] if e["seq"] < hold["seq"] and e["kind"] == "scene"]
    after = trigger[-1]["seq"] if trigger else client.events[since]["seq"] - 1
    between = [e["kind"] for e in client.events[since:] if after < e["seq"] < hold["seq"]]
    assert "progress" not in between, between
    return hold


def test_leaving_the_plan_holds_and_replans_from_where_the_vehicle_is_then_land(tmp_path, demo, mission_stack_factory):
    import threading

    st = mission_stack_factory(demo, speed=0.5,
                      settings=["vehicle.deviation_limit=0.3"])
    c = st.client
    st.publish_scene()
    first = c.wait_plan("proposed", timeout=20)
    assert c.command("approve", first["id"])["ok"]
    c.wait_event("progress", timeout=30, predicate=lambda e: e["data"]["index"] >= 2)
    # external localisation puts the vehicle 0.5 m off its plan (which runs along y = 0.5)
    x = st.sim.state().position_enu[0]
    off = (x, 0.0, float(demo.altitude))
    mark_plans, mark_events = len(c.plans), len(c.events)
    stop = threading.Event()

    def localise():
        while not stop.is_set():
            c.publish("pose", P.pose_to_payload(off))
            stop.wait(0.1)

    feeder = threading.Thread(target=localise, daemon=True)
    feeder.start()
    try:
        _wait_hold(st.sim, "the pose leaving the plan")
        hold = c.wait_event("safety_hold", timeout=5, since=mark_events)
        assert "left its plan" in hold["data"]["reason"]
        new = c.wait_plan("proposed", timeout=10, since=mark_plans)
        assert tuple(new["path"][0]) == demo.world_to_cell(off[:2])  # planned from where the vehicle is
        c.wait_state("awaiting_approval", timeout=5)
    finally:
        stop.set()
        feeder.join()
    # land where it is: landing, done, on the ground away from home
    mark = len(c.states)
    assert c.command("land")["ok"]
    c.wait_state("landing", timeout=5, since=mark)
    c.wait_state("done", timeout=20, since=mark)
    s = st.sim.state()
    assert not s.in_air and not s.collisions
    assert np.hypot(s.position_enu[0] - st.sim.home_enu[0], s.position_enu[1] - st.sim.home_enu[1]) > 0.2
    rejected = [p for p in c.plans if p["id"] == new["id"] and p["state"] == "rejected"]
    assert rejected, "the plan awaiting approval is dropped by land"
    assert not c.command("return")["ok"]  # on the ground
    # a plan made on the ground starts where the vehicle landed (localisation agrees
    # again), not at the map's start
    c.publish("pose", P.pose_to_payload(s.position_enu))
    time.sleep(0.2)
    assert c.command("replan")["ok"]
    again = c.wait_plan("proposed", timeout=10, since=len(c.plans))
    assert tuple(again["path"][0]) == demo.world_to_cell(s.position_enu[:2]) != tuple(demo.start)


def test_tether_over_its_limit_after_a_scene_change_holds_at_once(tmp_path, demo, mission_stack_factory):
    st = mission_stack_factory(demo, speed=0.5)
    c = st.client
    st.publish_scene()
    first = c.wait_plan("proposed", timeout=20)
    lengths = _tether_lengths(demo, first["path"])
    assert lengths[-1] > 1.9, lengths  # the demo's path needs some tether
    assert c.command("approve", first["id"])["ok"]
    c.wait_event("progress", timeout=30, predicate=lambda e: e["data"]["index"] >= 3)
    # the tether is now 0.5-1 m out; 1.6 m is still enough here but not for the rest of the path
    limit = 1.6
    shorter = _with(demo, tether={"anchor": list(demo.tether.anchor), "max_length": limit})
    fields, _, _ = P.scene_to_payload(shorter)
    mark_plans, mark_events = len(c.plans), len(c.events)
    c.publish("map", P.map_to_payload(fields))
    hold = _held_at_once(c, mark_events)
    _wait_hold(st.sim, "the shorter tether")
    assert "tether" in hold["data"]["reason"] and f"{limit:g} m" in hold["data"]["reason"]
    new = c.wait_plan("proposed", timeout=10, since=mark_plans)
    # the new plan fits the new tether (recomputed here, from the anchor)
    assert max(_tether_lengths(shorter, new["path"])) <= limit + 1e-9
    c.wait_state("awaiting_approval", timeout=5)
    assert st.sim.state().tether_length <= limit + 0.05
    assert not st.sim.state().collisions


def test_auto_below_risk_asks_above_approves_below_and_return_abort(tmp_path, demo, mission_stack_factory):
    from planner import plan_scene

    far = _with(demo, poi={"position": [1.0, 3.5]})
    risky, safe = plan_scene(far, "approx").risk, plan_scene(demo, "approx").risk
    assert risky > safe + 1.0, (risky, safe)
    threshold = (risky + safe) / 2
    st = mission_stack_factory(demo, approval=f"auto-below-risk={threshold:g}",
                      speed=1.0)
    c = st.client
    # above the threshold: it asks
    st.publish_scene(far)
    high = c.wait_plan("proposed", timeout=20)
    assert high["risk"] > threshold
    c.wait_state("awaiting_approval", timeout=5)
    time.sleep(0.3)
    assert not [p for p in c.plans if p["id"] == high["id"] and p["state"] == "approved"]
    # below: approved by the policy and flown
    c.publish("poi", P.poi_to_payload(demo.poi))
    low = c.wait("plan", lambda p: p["state"] == "approved" and p["id"] != high["id"], 10)
    assert low["risk"] <= threshold and "policy" in low["reason"]
    c.wait("plan", lambda p: p["id"] == high["id"] and p["state"] == "superseded", 5)
    # return mid-flight: back along the flown path, land at home
    c.wait_event("progress", timeout=30, predicate=lambda e: e["data"]["index"] >= 3)
    mark = len(c.states)
    assert c.command("return")["ok"]
    c.wait_state("returning", timeout=5, since=mark)
    # the plan interrupted mid-way is no longer approved on the wire
    ended = c.wait("plan", lambda p: p["id"] == low["id"] and p["state"] == "aborted", 5)
    assert ended["reason"] == "interrupted by the return command"
    c.wait_state("done", timeout=30, since=mark)
    s = st.sim.state()
    assert not s.in_air and not s.collisions
    assert np.hypot(s.position_enu[0] - st.sim.home_enu[0], s.position_enu[1] - st.sim.home_enu[1]) < 0.2
    # again (replan on the ground, auto-approved): abort mid-flight is a return too
    mark_plans = len(c.plans)
    assert c.command("replan")["ok"]
    second = c.wait("plan", lambda p: p["state"] == "approved", 10, since=mark_plans)
    c.wait_event("progress", timeout=30, predicate=lambda e: e["data"]["index"] >= 3, since=len(c.events))
    mark = len(c.states)
    assert c.command("abort")["ok"]
    c.wait_state("returning", timeout=5, since=mark)
    c.wait("plan", lambda p: p["id"] == second["id"] and p["state"] == "aborted", 5)
    c.wait_state("done", timeout=30, since=mark)
    s = st.sim.state()
    assert not s.in_air and not s.collisions
    assert np.hypot(s.position_enu[0] - st.sim.home_enu[0], s.position_enu[1] - st.sim.home_enu[1]) < 0.2
    # on the ground, a plan awaiting approval: abort drops it (rejected) and goes idle
    c.publish("poi", P.poi_to_payload(far.poi))
    assert c.command("replan")["ok"]
    waiting = c.wait_plan("proposed", timeout=10, since=len(c.plans))
    c.wait_state("awaiting_approval", timeout=5)
    assert c.command("abort")["ok"]
    c.wait_state("idle", timeout=5, since=len(c.states))
    c.wait("plan", lambda p: p["id"] == waiting["id"] and p["state"] == "rejected", 5)
    assert not c.command("approve", waiting["id"])["ok"]


def test_an_approved_plan_through_a_blocked_cell_is_never_sent(tmp_path, demo, mission_stack_factory):
    # The normal paths (stale approvals refused, safety holds) never let this happen; the
    # guard in the flight start must hold even so. Block a cell of the proposed plan in
    # the scene in force behind the service's back, then approve the plan.
    st = mission_stack_factory(demo)
    c = st.client
    st.publish_scene()
    plan = c.wait_plan("proposed", timeout=20)
    cell = tuple(plan["path"][len(plan["path"]) // 2])
    blocked = demo.blocked.copy()
    blocked[cell] = True
    fields, _, _ = P.scene_to_payload(dataclasses.replace(demo, blocked=blocked))

    def swap(service):
        service.map_fields = fields

    st.service.call(swap)
    reply = c.command("approve", plan["id"])
    assert reply["ok"], reply
    refused = c.wait_event("plan_refused", timeout=10)
    assert refused["data"]["plan_id"] == plan["id"] and str(list(cell)) in refused["data"]["reason"]
    c.wait("plan", lambda p: p["id"] == plan["id"] and p["state"] == "rejected", 10)
    assert not st.sim.state().armed and not st.sim.state().in_air
