"""The service stays live whatever the inputs: the worst inputs an adversary found, each
published to real ``vantage sim`` + ``vantage serve`` processes over a raw Zenoh session,
while commands are sent back to back: every one is answered, replies come while a heavy
input is still being checked (the checks run off the event loop), the service survives and
its memory stays bounded. Also: the POI line-of-sight sampler in bounded memory, and the
planning budget. Speed (the state rate, reply latency under these inputs) is measured by
``python tests/mission/test_service_load.py [NAME...]`` (docs/reliability.md, "The event
loop and planning budget"), not asserted here.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from mission import protocol as P
from mission.scenes import load_scene
from mission.testing import MissionClient, free_tcp_port
from planner.errors import SceneError
from vehicle.testing import free_udp_port

#: Real MAVLink, Zenoh or processes: `pytest -m "not slow"` leaves these out.
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]

#: Memory the service may grow by under one worst input, bytes.
RSS_GROWTH_MAX = 500e6


def _rss(pid: int) -> float:
    """Resident bytes of a process and its children (the planning worker), from /proc."""
    total = 0.0
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    total += float(line.split()[1]) * 1024
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                total += sum(_rss(int(c)) for c in f.read().split())
    except OSError:
        pass
    return total


@contextlib.contextmanager
def service_processes(tmp: Path, settings=(), rss_kill: float = 4e9):
    """``vantage sim demo-2d`` and ``vantage serve`` as processes on loopback; yields
    ``(client, serve_process)`` once the service is up and connected to the vehicle (the
    demo map published, so home is set). Both are stopped on exit."""
    udp, tcp = free_udp_port(), free_tcp_port()
    prefix = "vantage/load/"
    config = tmp / "vantage.toml"
    config.write_text(
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:{tcp}"]\n[vehicle]\nid = "load"\nurl = "udpout://127.0.0.1:{udp}"\n'
        f'[mission]\nmax_bytes = {{map = 8000000}}\n[journal]\npath = "{tmp / "j.sqlite"}"\n')
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    procs = []
    client = None
    try:
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "vantage", "sim", "demo-2d", "--url", f"udpin://127.0.0.1:{udp}",
             "--speedup", "4"], cwd=ROOT, env=env, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL))
        with open(tmp / "serve.err", "w") as err:  # the child keeps its own copy
            serve = subprocess.Popen(
                [sys.executable, "-m", "vantage", "serve", "--config", str(config),
                 *(a for s in settings for a in ("--set", s))],
                cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=err)
        procs.append(serve)
        serve.rss_kill = rss_kill
        client = MissionClient(prefix, [f"tcp/127.0.0.1:{tcp}"])
        client.wait_service(90)
        fields, poi, _ = P.scene_to_payload(load_scene("demo-2d"))
        client.publish("map", P.map_to_payload(fields))
        client.wait("state", lambda s: (s.get("vehicle") or {}).get("position") is not None, 60)
        yield client, serve
    finally:
        if client is not None:
            client.close()
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


def measure(client, serve, window: float = 6.0) -> dict:
    """Over ``window`` seconds: the periodic ``state`` rate, and the latency of a
    command that is always answered (``reject`` of a plan that does not exist: its
    refusal is a reply), sent back to back with a short pause; the service's RSS."""
    mark, emark = len(client.states), len(client.events)
    rss0 = rss_max = _rss(serve.pid)
    latencies = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < window:
        q = time.monotonic()
        try:
            reply = client.command("reject", "no-such-plan", timeout=5.0)
            assert reply["ok"] is False and "unknown plan" in reply["reason"], reply
            latencies.append(time.monotonic() - q)
        except TimeoutError:
            latencies.append(float("inf"))
        rss_max = max(rss_max, _rss(serve.pid))
        if rss_max > serve.rss_kill:  # do not let a runaway service take the machine
            serve.kill()
            break
        time.sleep(0.1)
    t1 = time.monotonic()
    events = [e["kind"] for e in client.events[emark:] if e["kind"] not in ("command", "reply")]
    # states received inside the window (the first one waited for sets the phase)
    times = [s["_received"] for s in client.states[mark:] if s.get("periodic") and t0 <= s["_received"] <= t1]
    hz = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else 0.0
    gaps = np.diff(times) if len(times) > 1 else np.array([t1 - t0])
    finite = sorted(latencies)
    return {"state_hz": hz, "state_max_gap_s": float(gaps.max()), "replies": len(latencies),
            "reply_median_s": statistics.median(finite) if finite else float("inf"),
            "reply_p95_s": finite[int(0.95 * (len(finite) - 1))] if finite else float("inf"),
            "reply_max_s": max(finite) if finite else float("inf"),
            "rss_growth_mb": (rss_max - rss0) / 1e6, "rss_max_mb": rss_max / 1e6,
            "events": sorted(set(events))}


def _demo_fields(**changes) -> dict:
    fields, _, _ = P.scene_to_payload(load_scene("demo-2d"))
    fields.update(changes)
    return fields


def _big_map(n: int = 1000, seed: int = 9) -> dict:
    """An n x n map with scattered blocks: 0/1 lists, 3 MB as JSON with spaces at 1000 x 1000."""
    rng = np.random.default_rng(seed)
    occ = np.zeros((n, n), dtype=int)
    for x, y in rng.integers(10, n - 10, size=(n // 4, 2)):
        occ[x:x + 4, y:y + 4] = 1
    occ[:3, :3] = 0
    return {"resolution": 0.25, "origin": [0.0, 0.0], "occupancy": occ.tolist(), "start": [1, 1],
            "connectivity": 8, "gamma": 0.9}


#: name -> the messages (topic, payload) that make the worst input.
WORST = {
    "tiny-resolution": lambda: [("map", P.map_to_payload(_demo_fields(resolution=1e-300)))],
    "origin-100km": lambda: [("map", P.map_to_payload(_demo_fields(origin=[1e5, 0.0])))],
    "origin-400km": lambda: [("map", P.map_to_payload(_demo_fields(origin=[4e5, 0.0])))],
    "map-1000x1000": lambda: [("poi", {"format": "vantage.poi/1", "position": [125.0, 125.0]}),
                              ("map", json.dumps(P.map_to_payload(_big_map())).encode())],
    "poi-1e7m": lambda: [("poi", {"format": "vantage.poi/1", "position": [1e7, 0.0]})],
}


def run_worst(name: str, tmp: Path, window: float = 6.0, settings=()) -> dict:
    with service_processes(tmp, settings) as (client, serve):
        baseline = measure(client, serve, 3.0)
        for topic, msg in WORST[name]():
            client.publish(topic, msg)
        result = measure(client, serve, window)
        result["baseline_state_hz"] = baseline["state_hz"]
        result["alive"] = serve.poll() is None
        return result


def _answered_until(client, serve, done, timeout: float = 120.0) -> dict:
    """Send a command that is always answered (``reject`` of a plan that does not exist)
    back to back until ``done()``; how many replies came, how many did not within the
    query's 10 s, and the service's largest RSS meanwhile."""
    replies = missed = 0
    rss_max = _rss(serve.pid)
    deadline = time.monotonic() + timeout
    while not done():
        if time.monotonic() > deadline:
            raise TimeoutError("the input's outcome never came")
        try:
            reply = client.command("reject", "no-such-plan", timeout=10.0)
            assert reply["ok"] is False and "unknown plan" in reply["reason"], reply
            replies += 1
        except TimeoutError:
            missed += 1
        rss_max = max(rss_max, _rss(serve.pid))
        if rss_max > serve.rss_kill:  # do not let a runaway service take the machine
            serve.kill()
            break
        time.sleep(0.05)
    return {"replies": replies, "missed": missed, "rss_max": rss_max}


def _outcome(client, since: int, topic: str):
    """The journal's word on a message of ``topic`` published after event ``since``: its
    ``scene`` entry (accepted) or its ``rejected`` entry."""
    for e in client.events[since:]:
        if e["kind"] == "rejected" and e["data"].get("topic") == topic:
            return e
        if e["kind"] == "scene" and topic in e["data"].get("changed", ()):
            return e
    return None


def test_the_worst_inputs_never_block_the_loop_and_leave_a_live_service(tmp_path):
    """One service, every worst input in turn: every command is answered, commands are
    answered while the 1000 x 1000 map is still being checked (journal order: replies
    between the map's arrival and its outcome), the service lives on with bounded memory."""
    with service_processes(tmp_path) as (client, serve):
        rss0 = _rss(serve.pid)
        for name, messages in WORST.items():
            mark = len(client.events)
            topics = []
            for topic, msg in messages():
                client.publish(topic, msg)
                topics.append(topic)
            r = _answered_until(client, serve, lambda m=mark, ts=tuple(topics): all(_outcome(client, m, t) for t in ts))
            assert serve.poll() is None, (name, r)
            assert r["missed"] == 0, (name, r)
            assert r["rss_max"] - rss0 < RSS_GROWTH_MAX, (name, r)
            if name == "map-1000x1000":  # about a second of checking, off the loop
                outcome = _outcome(client, mark, "map")
                during = [e for e in client.events[mark:] if e["kind"] == "reply" and e["seq"] < outcome["seq"]]
                assert len(during) >= 3, (name, r, len(during))
        assert client.command("reject", "no-such-plan", timeout=10.0)["ok"] is False


def test_a_planning_job_over_its_time_budget_is_stopped_with_a_named_failure(tmp_path):
    """A 600 x 600 map with a POI plans for ~30 s here: with a 2 s budget the job is
    stopped (the worker process replaced) and the outcome is ``planning_failed`` naming
    the budget; commands are answered meanwhile, and the next scene plans normally in the
    new worker."""
    with service_processes(tmp_path, ["planner.time_limit=2"]) as (client, serve):
        mark = len(client.events)
        # the map in force first: a POI is checked against it (docs/reliability.md), and
        # messages on two topics may be handled in either order
        client.publish("map", P.map_to_payload(_big_map(600)))
        client.wait_event("scene", timeout=60, since=mark, predicate=lambda e: "map" in e["data"]["changed"])
        client.publish("poi", {"format": "vantage.poi/1", "position": [75.0, 75.0]})
        planning = client.wait_event("planning", timeout=60, since=mark)
        r = _answered_until(client, serve, lambda: any(e["kind"] == "planning_failed" for e in client.events[mark:]))
        failed = client.wait_event("planning_failed", timeout=30, since=mark)
        assert "over the planning budget of 2 s" in failed["data"]["reason"], failed
        client.wait_event("planner_restarted", timeout=30, since=mark)
        # answered while the job ran: replies between its start and its failure
        during = [e for e in client.events[mark:]
                  if e["kind"] == "reply" and planning["seq"] < e["seq"] < failed["seq"]]
        assert r["missed"] == 0 and len(during) >= 3, (r, len(during))
        # the replaced worker plans the demo map again, within the budget
        fields, poi, _ = P.scene_to_payload(load_scene("demo-2d"))
        mark, events = len(client.plans), len(client.events)
        client.publish("map", P.map_to_payload(fields))
        client.wait_event("scene", timeout=60, since=events, predicate=lambda e: "map" in e["data"]["changed"])
        client.publish("poi", P.poi_to_payload(poi))
        plan = client.wait_plan("proposed", timeout=60, since=mark)
        assert plan["stats"]["budget_s"] == 2


# -- the line-of-sight sampler in bounded memory -----------------------------------------------


def _los_reference(blocked, target, samples_per_cell=4):
    """The sampler as it was: every ray sampled at all of ``linspace(0, 1, n)`` (numpy,
    stored), outside the grid blocked. The oracle for the compiled one."""
    target = np.asarray(target, dtype=float)
    target_cell = np.floor(target + 0.5).astype(int)
    cells = np.argwhere(~blocked)
    n = max(2, int(np.ceil(float(np.abs(cells - target).max(initial=0.0)) * samples_per_cell)) + 1)
    t = np.linspace(0.0, 1.0, n)
    out = np.zeros(blocked.shape, dtype=bool)
    shape = np.array(blocked.shape)
    for c in cells:
        ix = np.floor(c + (target - c) * t[:, None] + 0.5).astype(int)
        own = (ix == target_cell).all(axis=1)
        outside = ((ix < 0) | (ix >= shape)).any(axis=1)
        hit = outside | blocked[tuple(np.clip(ix, 0, shape - 1).T)]
        out[tuple(c)] = not (hit & ~own).any()
    return out


def test_line_of_sight_is_the_same_for_every_target_and_bounded_for_far_ones():
    from planner.reward import line_of_sight

    rng = np.random.default_rng(3)
    for trial in range(30):
        shape = (int(rng.integers(3, 25)), int(rng.integers(3, 25)))
        blocked = rng.random(shape) < rng.uniform(0.0, 0.4)
        scale = [1.0, 1.0, 2.0, 10.0, 300.0][trial % 5]  # inside, at the border, off the map
        target = (rng.uniform(-0.5, np.array(shape) - 0.5) - np.array(shape) / 2) * scale + np.array(shape) / 2
        assert np.array_equal(line_of_sight(blocked, target), _los_reference(blocked, target)), (shape, target)


def test_a_poi_1e7_m_away_is_rated_in_bounded_memory():
    """Issue 9 item 6: a POI 1e7 m away added 1.2 GB (3e7 m: 3.7 GB). Now the memory is
    that of the map, and the quality is what the sampler gives (nothing visible)."""
    import dataclasses
    import tracemalloc

    from planner.scene import Poi

    demo = load_scene("demo-2d")
    near = dataclasses.replace(demo, poi=Poi((1e3, 0.0)))  # the reference can still sample this one
    expected = np.where(_los_reference(near.blocked, np.array([1e3, 0.0]) / near.resolution), 1.0, 0.0)
    for distance in (1e7, 3e7):
        far = dataclasses.replace(demo, poi=Poi((distance, 0.0)))
        tracemalloc.start()
        try:
            quality = far.viewpoint_quality
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        assert peak < 100e6, f"{peak / 1e6:.0f} MB for a POI {distance:g} m away"
        assert np.array_equal(quality > 0, expected > 0)
        assert not quality.any()  # off the map, beyond the border: no line of sight


# -- the planning budget ---------------------------------------------------------------------------


def test_the_label_budget_refuses_a_big_search_before_it_starts():
    from mission.service import plan_job
    from planner.errors import PlanningBudgetExceeded

    data = dict(_big_map(60), format="vantage.scene/1", poi={"position": [7.0, 7.0]})
    with pytest.raises(PlanningBudgetExceeded, match=r"32400 labels .* over the planning budget of 1000 labels"):
        plan_job(data, "approx", 10**6, max_labels=1000)
    plan, _ = plan_job(data, "approx", 10**6, max_labels=32400, time_limit=60.0)
    assert plan.stats["budget_s"] == 60.0 and "cut" not in plan.stats


def test_the_time_budget_cuts_exact_to_its_best_plan_so_far():
    from mission.service import plan_job
    from planner import plan_scene

    scene = load_scene("demo-2d")
    from planner.scene import scene_to_dict

    plan, _ = plan_job(scene_to_dict(scene), "exact", 10**6, time_limit=0.5)
    assert plan.stats["stopped"] == "time_limit" and "over the planning budget of 0.5 s" in plan.stats["cut"]
    assert plan.utility >= plan_scene(scene, "approx").utility  # seeded with approx: never worse


def test_the_budget_config_is_range_checked():
    from mission.config import ConfigError, ServiceConfig, apply_overrides

    for bad in ("planner.time_limit=0", "planner.time_limit=-1", "planner.time_limit=1e9", "planner.max_labels=0"):
        with pytest.raises(ConfigError, match=bad.split("=")[0]):
            apply_overrides(ServiceConfig(), [bad])


# -- the tether track and the scene cache ---------------------------------------------------------


def test_the_tether_track_walks_only_the_grid_and_a_bounded_step_per_call():
    from mission.service import TetherTrack
    from planner.geometry import line_cells as _cells_between

    demo = load_scene("demo-2d")
    for a, b in (((3, 2), (15, 9)), ((3, 2), (-40, 30)), ((0, 0), (70, -3)), ((5, 5), (5, 90))):
        whole = [c for c in _cells_between(a, b) if all(0 <= v < n for v, n in zip(c, demo.shape))]
        assert _cells_between(a, b, demo.shape) == whole
    far = _cells_between((3, 2), (int(7.5e299), int(5e299)), demo.shape)  # the grid's cells, not 7.5e299
    assert len(far) <= 16 and far[0] == (3, 2)
    assert _cells_between((3, 2), (int(7.5e299), -int(5e299)), demo.shape, limit=3) == far[:0] + \
        _cells_between((3, 2), (int(7.5e299), -int(5e299)), demo.shape)[:3]
    track = TetherTrack(demo, [demo.start])
    assert not track.move((15, 15), limit=4)  # 12 cells away: four per call
    assert track.move((15, 15), limit=100) and track.cell == (15, 15)


def test_scenes_derived_from_the_cached_map_equal_those_parsed_again():
    from mission.service import _derive_scene
    from planner.scene import Poi

    demo = load_scene("demo-2d")
    fields, poi, _ = P.scene_to_payload(demo)
    no_anchor = dict(fields, tether={"max_length": 6.0})
    for f in (fields, no_anchor):
        base = P.scene_from_payload(f, start=f["start"], max_cells=10**9)
        for start, contacts, rewards in (((3, 2), None, None), ((0, 0), [], None), ((0, 15), None,
                                         np.arange(256.0).reshape(16, 16))):
            args = dict(start=start, poi=Poi((2.5, 1.75)), rewards=rewards, contacts=contacts)
            outcomes = []
            for build, first in ((P.scene_from_payload, ()), (_derive_scene, (base,))):
                try:
                    outcomes.append(P.scene_revision(build(*first, f, max_cells=10**6, **args)))
                except SceneError as e:  # the same refusal, or the same scene
                    outcomes.append(str(e))
            assert outcomes[0] == outcomes[1]


if __name__ == "__main__":
    for name in sys.argv[1:] or list(WORST):
        with tempfile.TemporaryDirectory() as d:
            print(name, json.dumps(run_worst(name, Path(d)), indent=None), flush=True)
