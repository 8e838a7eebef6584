"""The mission protocol, journal, state machine and config, without a network."""

from __future__ import annotations

import dataclasses
import json
import re
import time
from pathlib import Path

import numpy as np
import pytest

from mission import protocol as P
from mission.config import ConfigError, apply_overrides, config_from_dict, documented_fields, load_config
from mission.journal import Journal
from mission.machine import TRANSITIONS, IllegalTransition, MissionMachine, mermaid
from mission.scenes import load_scene
from planner import plan_scene
from planner.scene import occupancy_to_rows

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def demo():
    return load_scene("demo-2d")


def test_scene_round_trip(demo):
    fields, poi, rewards = P.scene_to_payload(demo)
    msg = P.decode_input("map", P.encode(P.map_to_payload(fields)))
    back = P.scene_from_payload(P.map_from_payload(msg), start=demo.start,
                                poi=P.poi_from_payload(P.decode_input("poi", P.encode(P.poi_to_payload(poi)))))
    assert P.scene_revision(back) == P.scene_revision(dataclasses.replace(demo, description=""))
    assert np.array_equal(back.blocked, demo.blocked)


def test_binary_map_and_rewards_round_trip(demo):
    fields, _, _ = P.scene_to_payload(demo)
    msg = P.decode_input("map", P.encode(P.map_to_payload(fields, binary=True)))
    assert "occupancy_b64" in msg
    assert P.map_from_payload(msg)["occupancy"] == fields["occupancy"]
    values = np.random.default_rng(0).random(demo.shape).astype(np.float32).astype(float)
    for binary in (False, True):
        got = P.rewards_from_payload(P.decode_input("rewards", P.encode(P.rewards_to_payload(values, binary=binary))))
        assert np.array_equal(got, values)


def test_pose_and_plan_round_trip(demo):
    msg = P.decode_input("pose", P.encode(P.pose_to_payload((1.0, 2.0, 1.5), yaw=0.3)))
    assert P.pose_from_payload(msg) == (1.0, 2.0, 1.5)
    plan = plan_scene(demo, "approx")
    payload = P.plan_to_payload(plan, plan_id="abc", scene_revision="r1")
    P.validate(json.loads(P.encode(payload)), P.SCHEMAS["plan"])
    back, plan_id, rev, state = P.plan_from_payload(payload)
    assert (plan_id, rev, state) == ("abc", "r1", "proposed")
    assert back.cells == plan.cells and back.utility == pytest.approx(plan.utility)


@pytest.mark.parametrize("topic", P.INPUT_TOPICS)
@pytest.mark.parametrize("raw, reason", [
    (b"\x00\xff garbage", "garbage"),
    (b"hello world", "garbage"),
    (b'{"format": "vantage.map/1", "resol', "truncated"),
    (b"[1, 2]", "garbage"),
    (b'{"format": "vantage.TOPIC/2"}', "wrong_version"),
    (b'{"format": "something/1"}', "wrong_format"),
    (b'{"format": "vantage.TOPIC/1", "bogus": 1}', "invalid"),
])
def test_bad_input_is_refused_with_a_reason(topic, raw, reason):
    with pytest.raises(P.ProtocolError) as e:
        P.decode_input(topic, raw.replace(b"TOPIC", topic.encode()))
    assert e.value.reason == reason


def test_oversized_and_field_names():
    with pytest.raises(P.ProtocolError) as e:
        P.decode_input("poi", b" " * 20000)
    assert e.value.reason == "oversized"
    with pytest.raises(P.ProtocolError) as e:
        P.decode_input("poi", b'{"format": "vantage.poi/1", "position": [1, "x"]}')
    assert e.value.field == "$.position[1]" and '"x"' in e.value.message
    msg = {"format": "vantage.map/1", "resolution": 1.0, "occupancy": ["..", ".x"]}
    with pytest.raises(P.ProtocolError) as e:
        P.map_from_payload(P.decode_input("map", P.encode(msg)))
    assert e.value.field.startswith("$.occupancy") and "'x'" in e.value.message


def test_docs_quote_every_schema():
    text = (ROOT / "docs" / "protocol.md").read_text()
    blocks = re.findall(r"```json schema=(\w+)\n(.*?)```", text, re.S)
    documented = {name: json.loads(body) for name, body in blocks}
    assert documented == P.SCHEMAS


def test_journal_appends_and_stores_blobs_once(tmp_path):
    with Journal(tmp_path / "j.sqlite") as j:
        h1 = j.put_blob("map", {"occupancy": ["..."]})
        h2 = j.put_blob("map", {"occupancy": ["..."]})
        assert h1 == h2 and j.blob_count() == 1
        for k in range(5):
            j.append("state", {"k": k})
    with Journal(tmp_path / "j.sqlite") as j:
        entries = j.entries()
        assert [e["seq"] for e in entries] == [1, 2, 3, 4, 5]
        assert j.last("state")["data"] == {"k": 4}
        assert j.blob(h1) == {"occupancy": ["..."]}


def test_machine_journals_every_transition_and_refuses_illegal_ones():
    seen = []
    m = MissionMachine(lambda a, b, r: seen.append((a, b)))
    m.move("planning")
    m.move("awaiting_approval")
    m.move("executing")
    with pytest.raises(IllegalTransition):
        m.move("done")
    assert seen == [("idle", "planning"), ("planning", "awaiting_approval"), ("awaiting_approval", "executing")]
    doc = (ROOT / "docs" / "mission.md").read_text()
    assert mermaid() in doc
    assert set(TRANSITIONS) == set(P.MISSION_STATES)


def test_config_fields_documented_and_overrides(tmp_path):
    doc = (ROOT / "docs" / "deployment.md").read_text()
    for name, _, _ in documented_fields():
        assert f"`{name}`" in doc, f"{name} is not documented in docs/deployment.md"
    path = tmp_path / "c.toml"
    path.write_text('[mission]\napproval = "auto-below-risk=5"\n[zenoh]\nlisten = ["tcp/127.0.0.1:7600"]\n')
    cfg = load_config(path)
    assert cfg.mission.approval == "auto-below-risk=5" and cfg.zenoh.listen == ["tcp/127.0.0.1:7600"]
    apply_overrides(cfg, ["vehicle.speed=1.0", "zenoh.listen=tcp/127.0.0.1:7601"])
    assert cfg.vehicle.speed == 1.0 and cfg.zenoh.listen == ["tcp/127.0.0.1:7601"]
    assert cfg.zenoh.multicast_scouting is False
    with pytest.raises(ConfigError, match="mission.approval"):
        config_from_dict({"mission": {"approval": "sometimes"}})
    with pytest.raises(ConfigError, match="vehicle.bogus"):
        config_from_dict({"vehicle": {"bogus": 1}})


def test_one_zenoh_config_builder_keeps_scouting_off_and_opens_talking_sessions():
    import threading

    from mission.config import ZenohConfig, open_zenoh_session, zenoh_config_json
    from mission.stack import free_tcp_port

    cfg = json.loads(zenoh_config_json(ZenohConfig(mode="client", lease_ms=1500), listen=[], connect=["tcp/x:1"]))
    assert cfg == {"mode": "client", "listen": {"endpoints": []}, "connect": {"endpoints": ["tcp/x:1"]},
                   "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                   "transport": {"link": {"tx": {"lease": 1500}}}}
    with pytest.raises(ConfigError, match="zenoh.mode"):
        zenoh_config_json(ZenohConfig(mode="router"))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    a = open_zenoh_session(listen=[endpoint], connect=[])
    b = open_zenoh_session(ZenohConfig(lease_ms=1500), listen=[], connect=[endpoint])
    try:
        got = threading.Event()
        sub = a.declare_subscriber("vantage/test/ping", lambda sample: got.set())
        deadline = time.monotonic() + 20
        while not got.is_set() and time.monotonic() < deadline:
            b.put("vantage/test/ping", b"1")
            got.wait(0.2)
        assert got.is_set(), "the two sessions never talked"
        sub.undeclare()
    finally:
        b.close()
        a.close()


def test_worker_reuses_viewpoint_quality_only_for_the_same_map_and_poi():
    from mission import service as S
    from planner.scene import scene_to_dict

    data = scene_to_dict(load_scene("demo-2d"))
    S._QUALITY_CACHE.clear()
    first, _ = S.plan_job(data, "approx", 10**6, greedy=False)
    again, _ = S.plan_job(dict(data, start=list(first.cells[2])), "approx", 10**6, greedy=False)  # a replan on
    assert (first.stats["viewpoint_quality"], again.stats["viewpoint_quality"]) == ("computed", "cached")
    S._QUALITY_CACHE.clear()
    fresh, _ = S.plan_job(dict(data, start=list(first.cells[2])), "approx", 10**6, greedy=False)
    assert (again.cells, again.reward, again.risk) == (fresh.cells, fresh.reward, fresh.risk)
    # a new map or a moved POI is computed afresh
    occupancy = list(data["occupancy"])
    occupancy[0] = "#" + occupancy[0][1:]
    assert S.plan_job(dict(data, occupancy=occupancy), "approx", 10**6)[0].stats["viewpoint_quality"] == "computed"
    moved = dict(data, poi=dict(data["poi"], position=[1.0, 3.5]))
    assert S.plan_job(moved, "approx", 10**6)[0].stats["viewpoint_quality"] == "computed"


def test_worker_sends_the_greedy_comparison_with_the_plan():
    from mission import service as S
    from planner import Problem
    from planner.scene import scene_to_dict

    scene = load_scene("demo-2d")
    plan, greedy = S.plan_job(scene_to_dict(scene), "approx", 10**6)
    q = scene.viewpoint_quality
    assert greedy is not None and tuple(greedy.cells[-1]) == np.unravel_index(int(np.argmax(q)), q.shape)
    assert greedy.cells[0] == plan.cells[0] == tuple(scene.start)
    # its numbers, recomputed from its path on a fresh problem
    problem = Problem(scene)
    check = problem.plan_from_vertices([problem.grid.index(c) for c in greedy.cells], "check")
    assert (greedy.reward, greedy.risk) == pytest.approx((check.reward, check.risk))
    msg = P.plan_to_payload(plan, plan_id="p1", scene_revision="r1", greedy=greedy)
    P.validate(json.loads(P.encode(msg)), P.SCHEMAS["plan"])
    assert msg["greedy"]["path"] == [list(c) for c in greedy.cells]
    assert msg["greedy"]["utility"] == pytest.approx(greedy.reward / greedy.risk)
    assert {row["element"] for row in msg["greedy"]["risk_breakdown"]} == {row["element"] for row in
                                                                             msg["risk_breakdown"]}


def test_current_scene_and_plans_round_trip(demo):
    fields, poi, rewards = P.scene_to_payload(demo)
    msg = P.decode_input("current_scene", P.encode(P.current_scene_to_payload(fields, poi, None, seq=3, time=1.0)))
    back_fields, back_poi, back_rewards = P.current_scene_from_payload(msg)
    assert back_fields["occupancy"] == fields["occupancy"] and back_poi == poi and back_rewards is None
    assert msg["seq"] == 3 and len(msg["revision"]) == 16
    # a large grid and rewards go as base64, and come back the same
    big = np.zeros((120, 100), dtype=bool)
    big[5, 7] = True
    big_fields = dict(fields, occupancy=occupancy_to_rows(big))
    values = np.random.default_rng(1).random(big.shape).astype(np.float32).astype(float)
    msg = P.current_scene_to_payload(big_fields, None, values, seq=4)
    assert "occupancy_b64" in msg["map"] and "values_b64" in msg["rewards"]
    got_fields, _, got_rewards = P.current_scene_from_payload(P.decode_input("current_scene", P.encode(msg), 10**8))
    assert got_fields["occupancy"] == big_fields["occupancy"] and np.array_equal(got_rewards, values)
    # nothing accepted yet: nulls, no revision
    empty = P.decode_input("current_scene", P.encode(P.current_scene_to_payload(None, None, None, seq=0)))
    assert P.current_scene_from_payload(empty) == (None, None, None) and empty["revision"] is None
    # an inner message is checked against its own schema, naming the field
    bad = dict(P.current_scene_to_payload(fields, poi, None, seq=5), poi={"format": "vantage.poi/1", "position": [1]})
    with pytest.raises(P.ProtocolError) as e:
        P.current_scene_from_payload(P.decode_input("current_scene", P.encode(bad)))
    assert e.value.field == "$.poi.position"
    plan = plan_scene(demo, "approx")
    answer = P.plans_to_payload([P.plan_to_payload(plan, plan_id="a", scene_revision="r")])
    assert [m["id"] for m in P.plans_from_payload(P.decode_input("plans", P.encode(answer)))] == ["a"]


def test_tether_track_follows_the_planners_tether_model(demo):
    """The service's modelled contact points, stepped cell by cell (and across the skipped
    cells of a coarse track), agree with the risk model's tether along the same path."""
    from mission.service import TetherTrack
    from planner import Problem
    from planner.scene import scene_from_dict, scene_to_dict

    far = scene_from_dict(dict(scene_to_dict(demo), poi={"position": [1.0, 3.5]}))
    plan = plan_scene(far, "approx")
    evaluation = Problem(far).risk_model.evaluate(plan.cells)
    assert max(evaluation.contacts) >= 1, "this path must wrap the tether around an obstacle"
    for route in (plan.cells, plan.cells[::2] + [plan.cells[-1]]):
        track = TetherTrack(far, [plan.cells[0]])
        seen = []
        for cell in route[1:]:
            track.move(cell)
            seen.append(len(track.contact_points()))
        assert len(track.contact_points()) == evaluation.contacts[-1]
        assert track.length() == pytest.approx(evaluation.tether_length[-1])
        if route is plan.cells:
            assert seen == evaluation.contacts[1:]
    points = track.contact_points()
    assert all(len(p) == 2 for p in points)  # map ENU on a 2-D map
    # each one an obstacle corner: at half-integer cell coordinates, a blocked cell at it
    for p in points:
        rel = (np.asarray(p) - far.origin_array) / far.resolution
        assert np.allclose(rel * 2 % 2, 1.0)
        around = [(int(np.floor(rel[0])) + i, int(np.floor(rel[1])) + j) for i in (0, 1) for j in (0, 1)]
        assert any(far.grid.is_blocked(c) for c in around)
