"""Flight safety and commands (issue 9): the route from the vehicle's measured position is
checked before any setpoint, implausible poses are refused, commands in any order either
take effect or say why, low battery returns and lands.

Real Zenoh sessions on 127.0.0.1 and real MAVLink to our simulator; the fake-pose run uses
real ``vantage sim`` and ``vantage serve`` processes. Every test stops what it starts."""

from __future__ import annotations

import contextlib
import json
import os
import queue
import random
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mission import protocol as P
from mission.scenes import load_scene
from mission.testing import MissionClient, MissionStack, free_tcp_port, zenoh_session
from planner.route import route_problem
from planner.scene import scene_from_dict, scene_to_dict
from vehicle.testing import free_udp_port

ROOT = Path(__file__).resolve().parents[2]
#: Real MAVLink, Zenoh or processes: `pytest -m "not slow"` leaves these out.
pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]

#: The adversary's pose: a free cell across the obstacles from the vehicle's path.
FAKE_POSE = (1.0, 3.25, 1.5)
#: What the service must never do: errors that mean a task died or the table was broken.
ERROR_KINDS = {"flight_error", "monitor_error"}

#: The anytime improvement off: these tests approve the first proposal, which the improvement
#: could replace meanwhile (approving the old one is then refused as stale)
NO_IMPROVEMENT = "planner.improve_seconds=0"


@pytest.fixture(scope="module")
def demo():
    return load_scene("demo-2d")


@pytest.fixture(scope="module")
def untethered(demo):
    data = scene_to_dict(demo)
    data.pop("tether")
    return scene_from_dict(data)


def _errors(events):
    return [e for e in events if e["kind"] in ERROR_KINDS]


# -- the route check (pure) ----------------------------------------------------------------


def test_route_problem_checks_the_first_leg_from_the_measured_position(demo):
    from planner import plan_scene

    plan = plan_scene(demo)
    home = demo.cell_to_world(demo.start)
    assert route_problem(demo, [home, *plan.points], altitude=1.5) == ""
    # the adversary's cell as the plan's start, the vehicle really on the plan's row
    fake_start = demo.world_to_cell(FAKE_POSE[:2])
    points = [demo.cell_to_world(fake_start), *plan.points]
    problem = route_problem(demo, [home, *points], altitude=1.5)
    assert problem.startswith("leg 1 ") and "blocked cell" in problem, problem
    assert "outside the map" in route_problem(demo, [(-3.0, 0.5), *plan.points])
    assert "altitude" in route_problem(demo, [home, *plan.points], altitude=150.0)
    short = scene_from_dict({**scene_to_dict(demo), "tether": {"max_length": 1.0}, "altitude": 0.5})
    assert "tether would reach" in route_problem(short, [home, *plan.points], altitude=0.5)


def test_vantage_fly_refuses_a_first_leg_through_an_obstacle(capsys, tmp_path, untethered):
    """`vantage fly` plans from the scene's start; a vehicle that really stands across the
    obstacles from it (its own telemetry says so) is never armed."""
    from vantage.cli import main
    from vehicle.testing import SimProcess, sim_pair_urls

    vehicle_url, ground_url = sim_pair_urls()
    where = f"{FAKE_POSE[0]},{FAKE_POSE[1]},0"
    scene_file = tmp_path / "demo-untethered.json"
    scene_file.write_text(json.dumps(scene_to_dict(untethered)))
    with SimProcess(untethered, vehicle_url, ["--speedup", "4", "--start", where]) as proc:
        code = main(["fly", str(scene_file), "--url", ground_url, "--hold", "0", "--home", where, "--timeout", "20"])
        status = proc.status()
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(err) == 1, err  # refused: the mission did not succeed (docs/deployment.md)
    assert "route check" in err[0] and "leg 1 " in err[0] and "blocked cell" in err[0], err
    assert not status["armed"] and not status["in_air"] and status["collisions"] == []


# -- the adversary's run, as processes -----------------------------------------------------


class _Proc:
    """A subprocess whose output lines are collected by a thread; killed on stop."""

    def __init__(self, args, **kw):
        self.proc = subprocess.Popen([sys.executable, "-m", "vantage", *args], cwd=ROOT, text=True,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     bufsize=1, **kw)
        self.output: list[str] = []
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.output.append(line.rstrip("\n"))
            self.lines.put(line.rstrip("\n"))

    def wait_for(self, text: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            with contextlib.suppress(queue.Empty):
                line = self.lines.get(timeout=left)
                if text in line:
                    return line
        raise TimeoutError(f"no line with {text!r} in {timeout} s; output: {self.output[-20:]}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for stream in (self.proc.stdin, self.proc.stdout):
            with contextlib.suppress(Exception):
                stream.close()


def test_a_fake_pose_mid_flight_is_refused_and_flies_nothing_into_an_obstacle(tmp_path, untethered):
    """The adversary's run: `vantage sim` + `vantage serve` processes, auto approval, the
    demo map without a tether published from a raw Zenoh session, and one pose from an
    unrelated session while the vehicle flies. Before: a safety hold, a replan from the
    fake cell, and the simulator reported "Collision: entered blocked cell [7,5]"."""
    scene_file = tmp_path / "demo-untethered.json"
    scene_file.write_text(json.dumps(scene_to_dict(untethered)))
    udp, port = free_udp_port(), free_tcp_port()
    config = tmp_path / "vantage.toml"
    config.write_text(
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n[vehicle]\nid = "adv"\nurl = "udpout://127.0.0.1:{udp}"\n'
        f'speed = 1.0\n[planner]\nworker = "thread"\n[mission]\napproval = "auto"\nhold_seconds = 1.0\n'
        f'[journal]\npath = "{tmp_path / "j.sqlite"}"\n')
    procs = []
    try:
        sim = _Proc(["sim", str(scene_file), "--url", f"udpin://127.0.0.1:{udp}", "--speedup", "4"])
        procs.append(sim)
        sim.wait_for("simulated vehicle", 20)
        procs.append(_Proc(["serve", "--config", str(config)]))
        with MissionClient("vantage/adv/", [f"tcp/127.0.0.1:{port}"]) as c:
            c.wait_service(30)
            raw = zenoh_session(connect=[f"tcp/127.0.0.1:{port}"])
            try:
                fields, poi, _ = P.scene_to_payload(untethered)
                time.sleep(0.5)  # the raw session's routes (it is a second peer of the service)
                raw.put("vantage/adv/poi", P.encode(P.poi_to_payload(poi)))
                raw.put("vantage/adv/map", P.encode(P.map_to_payload(fields)))
                c.wait_event("progress", timeout=60, predicate=lambda e: e["data"]["index"] >= 2)
                mark = len(c.events)
                intruder = zenoh_session(connect=[f"tcp/127.0.0.1:{port}"])  # an unrelated session
                try:
                    time.sleep(0.5)
                    intruder.put("vantage/adv/pose", P.encode(P.pose_to_payload(FAKE_POSE)))
                    refused = c.wait_event("rejected", timeout=10, since=mark,
                                           predicate=lambda e: e["data"]["topic"] == "pose")
                finally:
                    intruder.close()
                final = c.wait("state", lambda s: s["state"] in ("done", "failed"), 90, since=0)
            finally:
                raw.close()
            sim.proc.stdin.write("status\n")
            sim.proc.stdin.flush()
            status = json.loads(sim.wait_for('"collisions"', 10))
            events = list(c.events)
    finally:
        for p in reversed(procs):
            p.stop()
    assert not status["collisions"], status["collisions"]
    assert not [line for line in sim.output if "Collision" in line], sim.output[-20:]
    assert refused["data"]["reason"] == "implausible" and " m from the vehicle's own position" in \
        refused["data"]["message"], refused
    later = events[events.index(refused):] if refused in events else events
    assert not [e for e in later if e["kind"] == "safety_hold"]
    assert final["state"] == "done", final
    assert not _errors(events)


# -- service level -----------------------------------------------------------------------------


def _feed_pose(client, position, stop: threading.Event) -> threading.Thread:
    def run():
        while not stop.is_set():
            client.publish("pose", P.pose_to_payload(position))
            stop.wait(0.1)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_a_far_pose_on_the_ground_is_a_home_that_contradicts_the_map_and_nothing_flies(tmp_path, untethered):
    # A permissive pose tolerance lets a far pose through (the plausibility check is off in
    # effect); on the ground a pose also says where the home is, and that home contradicts
    # the map's start: nothing is planned from it, a plan made before is refused unflown.
    demo = untethered
    with MissionStack(demo, journal=str(tmp_path / "j.sqlite"),
                      settings=["vehicle.pose_tolerance=100", "vehicle.max_speed=1000", NO_IMPROVEMENT]) as st:
        c = st.client
        stop = threading.Event()
        feeder = _feed_pose(c, (FAKE_POSE[0], FAKE_POSE[1], 0.0), stop)
        try:
            st.publish_scene()
            state = c.wait("state", lambda m: "the external pose (1.00, 3.25)" in ((m.get("home") or {}).get("problem")
                                                                                  or ""), timeout=30)
            assert "the map's start" in state["home"]["problem"] and "disagree" in state["reason"]
            for plan in {p["id"]: p for p in c.plans}.values():
                assert plan["state"] == "superseded" or plan["state"] == "rejected", plan
                assert not c.command("approve", plan["id"])["ok"]
        finally:
            stop.set()
            feeder.join()
        s = st.sim.state()
        assert not s.armed and not s.in_air and not s.collisions
        assert "takeoff" not in [e["kind"] for e in c.events]


def test_a_route_whose_first_leg_crosses_a_blocked_cell_is_refused_and_never_flown(tmp_path, untethered):
    # In the air the home stays put and a far pose (let through by a permissive tolerance)
    # only moves the next plan's start; the route check from the vehicle's measured
    # position, before any setpoint, must refuse the first leg through a blocked cell.
    demo = untethered
    with MissionStack(demo, journal=str(tmp_path / "j.sqlite"),
                      settings=["vehicle.pose_tolerance=100", "vehicle.max_speed=1000", NO_IMPROVEMENT]) as st:
        c = st.client
        st.publish_scene()
        first = c.wait_plan("proposed", timeout=30)
        assert c.command("approve", first["id"])["ok"]
        c.wait("state", lambda m: m["state"] == "holding" and m.get("reason") == "at the viewpoint", timeout=60)
        stop = threading.Event()
        mark_plans = len(c.plans)
        feeder = _feed_pose(c, FAKE_POSE, stop)
        try:
            assert c.command("replan")["ok"]
            plan = c.wait("plan", lambda p: p["state"] == "proposed"
                          and tuple(p["path"][0]) == demo.world_to_cell(FAKE_POSE[:2]), timeout=30, since=mark_plans)
            assert plan["start_source"] == "pose"  # planned from the pose
            mark = len(c.events)
            reply = c.command("approve", plan["id"])
        finally:
            stop.set()
            feeder.join()
        refused = c.wait_event("plan_refused", timeout=15, since=mark)
        assert refused["data"]["plan_id"] == plan["id"]
        assert "leg 1 " in refused["data"]["reason"] and "blocked cell" in refused["data"]["reason"], refused
        c.wait("plan", lambda p: p["id"] == plan["id"] and p["state"] == "rejected", 10)
        assert reply["ok"], reply
        assert not [e for e in c.events[mark:] if e["kind"] == "progress"]
        assert not st.sim.state().collisions
        assert not _errors(c.events)


def _fly_to_viewpoint(st, *, approve=True):
    c = st.client
    st.publish_scene()
    plan = c.wait_plan("proposed", timeout=30)
    if approve:
        assert c.command("approve", plan["id"])["ok"]
    return plan


def test_land_then_return_ends_landed_and_done(tmp_path, demo):
    with MissionStack(demo, journal=str(tmp_path / "j.sqlite"), speed=0.5, settings=[NO_IMPROVEMENT]) as st:
        c = st.client
        _fly_to_viewpoint(st)
        c.wait_event("progress", timeout=60, predicate=lambda e: e["data"]["index"] >= 2)
        mark = len(c.states)
        assert c.command("land")["ok"]
        time.sleep(0.5)
        back = c.command("return")
        assert not back["ok"] and back["reason"] == "already landing", back
        c.wait_state("done", timeout=40, since=mark)
        s = st.sim.state()
        assert not s.in_air and not s.collisions
        assert not _errors(c.events)
        # after the mission, commands still get answers and a new plan can be made
        assert not c.command("hold")["ok"]
        assert c.command("replan")["ok"]
        c.wait_state("awaiting_approval", timeout=30, since=mark)


def test_with_no_map_in_force_land_still_lands_and_return_is_refused_with_its_reason(tmp_path, demo):
    """A restart that could not read the journaled scene back leaves an airborne vehicle
    with no map: `land` must still land it; `return` cannot check its way back, so it is
    refused with the reason and the vehicle holds."""
    with MissionStack(demo, journal=str(tmp_path / "j.sqlite"), speed=0.5, settings=[NO_IMPROVEMENT]) as st:
        c = st.client
        _fly_to_viewpoint(st)
        c.wait("state", lambda s: s["state"] == "holding" and s["reason"] == "at the viewpoint", 60)

        def forget_the_map(s):
            s.map_fields = None

        st.service.call(forget_the_map)
        mark = len(c.events)
        assert c.command("return")["ok"]
        refused = c.wait_event("plan_refused", timeout=20, since=mark)["data"]
        assert "no map in force" in refused["reason"], refused
        c.wait_state("holding", timeout=20, since=len(c.states) - 1)
        assert st.sim.state().in_air
        states = len(c.states)
        assert c.command("land")["ok"]
        c.wait_state("done", timeout=40, since=states)
        s = st.sim.state()
        assert not s.in_air and not s.collisions
        assert not [e for e in c.events[mark:] if e["kind"] == "flight_error"]


def test_commands_are_refused_while_the_link_is_down_and_the_next_plan_waits(tmp_path, demo):
    with MissionStack(demo, approval="auto", journal=str(tmp_path / "j.sqlite")) as st:
        c = st.client
        st.publish_scene()
        c.wait("state", lambda s: s["state"] == "holding" and s["reason"] == "at the viewpoint", 60)
        mark = len(c.events)
        st.sim.inject("link-drop=10")  # long enough for the steps below after the 1.9 s timeout
        down = c.wait_event("link_down", timeout=10, since=mark)
        # the stack's vehicle.link_timeout (1.9 s) is the one in force: the link declared
        # the loss only after more silence than that
        assert float(re.search(r"no telemetry for ([0-9.]+) s", down["data"]["text"]).group(1)) >= 1.9, down
        for name in ("hold", "land", "return", "abort"):
            reply = c.command(name)
            assert not reply["ok"] and reply["reason"] == "no vehicle link", (name, reply)
        # a replan while the link is down: planned, not flown, waiting for the operator
        plans = len(c.plans)
        assert c.command("replan")["ok"]
        plan = c.wait_plan("proposed", timeout=30, since=plans)
        c.wait("state", lambda s: s["state"] == "awaiting_approval" and s["pending_plan_id"] == plan["id"], 10)
        assert not c.command("approve", plan["id"])["ok"]
        c.wait_event("link_up", timeout=20, since=mark)
        # the link is back: a replan waits for the operator, whatever the policy
        plans = len(c.plans)
        assert c.command("replan")["ok"]
        again = c.wait_plan("proposed", timeout=30, since=plans)
        c.wait("state", lambda s: s["state"] == "awaiting_approval" and s["pending_plan_id"] == again["id"], 10)
        time.sleep(1.0)
        assert c.states[-1]["state"] == "awaiting_approval"
        assert c.command("approve", again["id"])["ok"]
        mark = len(c.states)
        assert c.command("land")["ok"]
        c.wait_state("done", timeout=40, since=mark)
        assert not st.sim.state().in_air and not st.sim.state().collisions
        assert not _errors(c.events)


def test_low_battery_returns_along_the_flown_path_and_lands(tmp_path, demo):
    with MissionStack(demo, approval="auto", journal=str(tmp_path / "j.sqlite")) as st:
        c = st.client
        st.publish_scene()
        c.wait("state", lambda s: s["state"] == "holding" and s["reason"] == "at the viewpoint", 60)
        mark = len(c.states)
        st.sim.inject("low-battery=20")  # above the simulator's own critical level: it only warns
        low = c.wait_event("low_battery", timeout=10)
        assert low["data"]["battery"] < 0.25 and low["data"]["threshold"] == 0.25
        c.wait_state("returning", timeout=10, since=mark)
        c.wait_state("done", timeout=60, since=mark)
        s = st.sim.state()
        assert not s.in_air and not s.collisions
        assert np.hypot(s.position_enu[0] - st.sim.home_enu[0], s.position_enu[1] - st.sim.home_enu[1]) < 0.3
        # no new take-off on a low battery
        plans = len(c.plans)
        assert c.command("replan")["ok"]
        plan = c.wait_plan("proposed", timeout=30, since=plans)
        c.wait_state("awaiting_approval", timeout=10, since=mark)
        reply = c.command("approve", plan["id"])
        assert not reply["ok"] and "battery" in reply["reason"], reply
        assert not _errors(c.events)


# -- the random command storm ----------------------------------------------------------------

STORM = ("land", "return", "abort", "hold", "replan", "approve", "approve-stale", "reject")


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_random_command_storm_always_ends_sane(tmp_path, demo, seed):
    rng = random.Random(seed)
    with MissionStack(demo, journal=str(tmp_path / "j.sqlite"), speedup=6.0,
                      settings=[NO_IMPROVEMENT]) as st:
        c = st.client
        _fly_to_viewpoint(st)
        c.wait_event("progress", timeout=60, predicate=lambda e: e["data"]["index"] >= 1)
        sent = []
        for _ in range(25):
            what = rng.choice(STORM)
            state = c.states[-1] if c.states else {}
            pending = state.get("pending_plan_id")
            stale = next((p["id"] for p in reversed(c.plans) if p["id"] != pending), None)
            if what == "approve":
                reply = c.command("approve", pending or stale or "none")
            elif what == "approve-stale":
                reply = c.command("approve", stale or "none")
            elif what == "reject":
                reply = c.command("reject", pending or stale or "none")
            else:
                reply = c.command(what)
            sent.append((what, reply))
            assert reply["ok"] or reply.get("reason"), (what, reply)
            time.sleep(rng.uniform(0.0, 0.6))
        # the last word: land (or say why not), then the vehicle is down and the mission sane
        c.wait("state", lambda s: not s["planning"], 30, since=len(c.states))
        final = c.command("land")
        assert final["ok"] or final["reason"] in ("already landing", "the vehicle is not in the air"), final
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            s = st.sim.state()
            last = c.states[-1]
            if not s.in_air and last["state"] in ("done", "idle", "awaiting_approval", "failed") \
                    and not last["planning"]:
                break
            time.sleep(0.2)
        s = st.sim.state()
        last = c.states[-1]
        assert not s.in_air, (sent, last)
        assert last["state"] in ("done", "idle", "awaiting_approval"), (sent, last["state"], last["reason"])
        if final["ok"]:
            assert last["state"] in ("done", "awaiting_approval"), (sent, last["state"], last["reason"])
        # PX4 (and our simulator) disarms COM_DISARM_LAND seconds after any landing
        deadline = time.monotonic() + 20
        while st.sim.state().armed and time.monotonic() < deadline:
            time.sleep(0.2)
        s = st.sim.state()
        assert not s.armed, ([w for w, _ in sent], s.mode, last["state"], last["reason"])
        assert not st.sim.state().collisions
        assert not _errors(c.events), _errors(c.events)
        # every reply said ok or why; every state change followed the table
        from mission.machine import TRANSITIONS

        moves = [(e["data"]["from"], e["data"]["to"]) for e in c.events if e["kind"] == "state"]
        assert all(b in TRANSITIONS[a] or a == b for a, b in moves[1:]), moves
        # all ports and threads are closed by the stack
    assert os.path.exists(str(tmp_path / "j.sqlite"))
