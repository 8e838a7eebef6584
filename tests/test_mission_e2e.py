"""The mission service end to end: real Zenoh sessions on 127.0.0.1 (scouting off, fresh
ports) and real MAVLink to the simulated vehicle. Every test stops what it starts."""

from __future__ import annotations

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
from mission.testing import MissionClient, MissionStack, free_tcp_port

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def demo():
    return load_scene("demo-2d")


def _blocked_map(scene, cells):
    fields, _, _ = P.scene_to_payload(scene)
    blocked = np.array(scene.blocked)
    for c in cells:
        blocked[tuple(c)] = True
    fields["occupancy"] = ["".join("#" if b else "." for b in row) for row in blocked]
    return P.map_to_payload(fields)


def test_demo_headless_auto_flies_to_the_end():
    proc = subprocess.run([sys.executable, "-m", "mission.cli", "demo", "--headless", "--approve", "auto"],
                          capture_output=True, text=True, timeout=110, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "collisions: none" in proc.stdout and "utility" in proc.stdout and "final state done" in proc.stdout


def test_blocking_the_path_mid_flight_holds_at_once_and_replans(tmp_path, demo):
    with MissionStack(demo, journal=str(tmp_path / "j.sqlite"), speed=0.5) as st:
        c = st.client
        st.publish_scene()
        first = c.wait_plan("proposed", timeout=20)
        assert c.command("approve", first["id"])["ok"]
        c.wait_event("progress", timeout=30, predicate=lambda e: e["data"]["index"] >= 3)
        mark = len(c.plans)
        remaining = [tuple(x) for x in first["path"][5:7]]
        t0 = time.monotonic()
        c.publish("map", _blocked_map(demo, remaining))
        while st.sim.state().mode != "hold":
            assert time.monotonic() - t0 < 0.5, "the vehicle did not hold within 0.5 s"
            time.sleep(0.01)
        held = time.monotonic() - t0
        new = c.wait_plan("proposed", timeout=10, since=mark)
        assert not set(map(tuple, new["path"])) & set(remaining)
        c.wait_state("awaiting_approval", timeout=5)
        # the old plan is stale now
        stale = c.command("approve", first["id"])
        assert not stale["ok"] and "stale" in stale["reason"]
        assert c.command("approve", new["id"])["ok"]
        c.wait_state("executing", timeout=5)
        assert held < 0.5
        assert not st.sim.state().collisions


def test_poi_replans_pose_does_not_reject_and_stale_approve(tmp_path, demo):
    with MissionStack(demo, journal=str(tmp_path / "j.sqlite")) as st:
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


def test_bad_messages_on_every_topic_are_counted_and_change_nothing(tmp_path, demo):
    limits = {"map": 50_000, "poi": 2_000, "pose": 2_000, "rewards": 50_000}
    with MissionStack(demo, journal=str(tmp_path / "j.sqlite"), max_bytes=limits) as st:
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
        cmd = [sys.executable, "-m", "mission.cli", "serve", "--config", str(config)]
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
