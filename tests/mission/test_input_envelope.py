"""The input envelope (docs/reliability.md, "Input envelope"): every input message is checked
at the border against stated physical bounds and strict JSON, refused by name (reason, field,
value); every number the service computes is finite before it is journaled or published;
every command query gets a reply and a journal entry.

Unit tests on the protocol and scene functions; service tests over real Zenoh sessions on
127.0.0.1 (a :class:`ServiceThread` and a :class:`MissionClient`); one process test with
real ``vantage sim`` and ``vantage serve`` processes and a raw Zenoh session."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mission import protocol as P
from mission.scenes import load_scene
from mission.testing import MissionClient, ServiceThread, free_tcp_port, service_config, zenoh_session
from planner import SceneError, scene_from_dict, scene_to_dict
from planner import scene as S

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def demo():
    return load_scene("demo-2d")


def _map(scene, **changes) -> dict:
    fields, _, _ = P.scene_to_payload(scene)
    fields.update(changes)
    return P.map_to_payload(fields)


def _refused(fn, *args, **kw) -> P.ProtocolError:
    with pytest.raises(P.ProtocolError) as e:
        fn(*args, **kw)
    return e.value


def _map_refusal(scene, **changes) -> P.ProtocolError:
    return _refused(lambda: P.map_from_payload(P.decode_input("map", P.encode(_map(scene, **changes)))))


# -- unit: the physical envelope ------------------------------------------------------------


@pytest.mark.parametrize("value, text", [(1e-300, "1e-300"), (1e308, "1e+308"), (5e-4, "0.0005"), (101.0, "101.0")])
def test_resolution_outside_its_physical_range_is_refused(demo, value, text):
    e = _map_refusal(demo, resolution=value)
    assert (e.reason, e.field) == ("invalid", "$.resolution")
    assert text in e.message and "0.001" in e.message and "100" in e.message


def test_resolution_at_the_bounds_is_accepted(demo):
    for res in (S.MIN_RESOLUTION, 1.0):
        P.map_from_payload(P.decode_input("map", P.encode(_map(demo, resolution=res))))


def test_origin_far_away_is_refused_but_utm_coordinates_are_accepted(demo):
    e = _map_refusal(demo, origin=[1.7e308, 0.0])
    assert (e.reason, e.field) == ("invalid", "$.origin[0]") and "1.7e+308" in e.message
    e = _map_refusal(demo, origin=[0.0, -2e7])
    assert e.field == "$.origin[1]" and "-20000000.0" in e.message
    # UTM-style: a map 400 km east and 5,000 km north of the frame's origin is fine
    fields = P.map_from_payload(P.decode_input("map", P.encode(_map(demo, origin=[400_000.0, 5_000_000.0]))))
    assert fields["origin"] == [400_000.0, 5_000_000.0]


def test_map_extent_is_bounded(demo):
    wide = {"format": "vantage.scene/1", "resolution": 100.0, "occupancy": ["." * 1001], "start": [0, 0]}
    with pytest.raises(SceneError) as e:
        scene_from_dict(wide)
    assert e.value.field == "resolution" and "100100" in e.value.message and "100000" in e.value.message
    scene_from_dict(dict(wide, occupancy=["." * 1000]))  # 100 km exactly is in


@pytest.mark.parametrize("altitude, text", [(150.0, "150.0 m is above the tether's max_length of 6.0"),
                                            (0.0, "must be > 0"), (-1.5, "-1.5")])
def test_altitude_must_be_positive_and_within_the_tether(demo, altitude, text):
    e = _map_refusal(demo, altitude=altitude)
    assert (e.reason, e.field) == ("invalid", "$.altitude") and text in e.message


def test_altitude_without_tether_is_capped_and_3d_altitude_within_the_map():
    free = {"format": "vantage.scene/1", "resolution": 0.5, "occupancy": ["...", "..."], "start": [0, 0]}
    assert scene_from_dict(dict(free, altitude=120.0)).altitude == 120.0
    with pytest.raises(SceneError) as e:
        scene_from_dict(dict(free, altitude=150.0))
    assert e.value.field == "altitude" and "150.0" in e.value.message and "120" in e.value.message
    cube = {"format": "vantage.scene/1", "resolution": 0.5, "occupancy": [[[0, 0], [0, 0]], [[0, 0], [0, 0]]],
            "start": [0, 0, 0]}
    scene_from_dict(cube)  # the default altitude is not a 3-D scene's business
    with pytest.raises(SceneError) as e:
        scene_from_dict(dict(cube, altitude=2.0))
    assert e.value.field == "altitude" and "2.0" in e.value.message and "0.75" in e.value.message
    again = scene_from_dict(scene_to_dict(scene_from_dict(cube)))
    assert again.altitude == S.DEFAULT_ALTITUDE


@pytest.mark.parametrize("position, text", [([1000.0, 1000.0], "[1000.0, 1000.0]"), ([1e7, 0.0], "[10000000.0, 0.0]"),
                                            ([2.0, 2.0, 500.0], "500.0")])
def test_poi_far_from_the_map_is_refused(demo, position, text):
    fields = P.map_from_payload(P.decode_input("map", P.encode(_map(demo))))
    poi = P.poi_from_payload(P.decode_input("poi", P.encode({"format": "vantage.poi/1", "position": position})))
    with pytest.raises(SceneError) as e:
        P.scene_from_payload(fields, start=demo.start, poi=poi)
    assert e.value.field == "poi.position" and text in e.value.message and "outside the map" in e.value.message


def test_poi_near_the_map_is_accepted(demo):
    fields = P.map_from_payload(P.decode_input("map", P.encode(_map(demo))))
    # the demo map is 4 x 4 m: 10 m (the minimum margin) off its east edge is still in
    for position in ([2.0, 2.0], [13.5, 2.0], [-9.0, -1.0], [2.0, 2.0, 1.0]):
        P.scene_from_payload(fields, start=demo.start, poi=S.Poi(tuple(position)))


def test_positions_far_outside_any_map_are_refused_by_themselves():
    e = _refused(P.poi_from_payload, P.decode_input("poi", b'{"format":"vantage.poi/1","position":[1,3e7]}'))
    assert (e.reason, e.field) == ("invalid", "$.position[1]") and "30000000.0" in e.message
    e = _refused(P.pose_from_payload, P.decode_input("pose", b'{"format":"vantage.pose/1","position":[1e300,0,1]}'))
    assert e.field == "$.position[0]" and "1e+300" in e.message
    assert P.pose_from_payload(P.decode_input("pose", b'{"format":"vantage.pose/1","position":[4e5,5e6,1]}'))


@pytest.mark.parametrize("binary", [False, True])
@pytest.mark.parametrize("value", [1e308, 1e7, -1.0, math.inf])
def test_reward_magnitudes_are_capped(demo, value, binary):
    values = np.zeros(demo.shape)
    values[2, 3] = value
    if binary and value == 1e308:
        value = math.inf  # float32 on the wire: 1e308 is infinite there
    with np.errstate(over="ignore"):
        msg = P.rewards_to_payload(values, binary=binary)
    e = _refused(P.rewards_from_payload, P.decode_input("rewards", json.dumps(msg).encode()))  # not P.encode: strict
    assert (e.reason, e.field) == ("invalid", "$.values") and "[2, 3]" in e.message and repr(float(value)) in e.message
    assert "1e+06" in e.message
    ok = np.full(demo.shape, S.MAX_REWARD)
    assert P.rewards_from_payload(P.decode_input("rewards", P.encode(P.rewards_to_payload(ok)))).max() == S.MAX_REWARD


def test_scene_file_rewards_are_capped_too(demo):
    data = scene_to_dict(demo)
    data["rewards"] = np.full(demo.shape, 1e308).tolist()
    with pytest.raises(SceneError) as e:
        scene_from_dict(data)
    assert e.value.field == "rewards" and "1e+308" in e.value.message


def test_the_reward_cap_keeps_every_plan_finite():
    """The reason for the cap, checked: the largest map full of the largest reward, with
    gamma 1 (no discount) and the smallest risk, still has a finite utility."""
    from planner.config import RiskConfig

    total = S.DEFAULT_MAX_CELLS * S.MAX_REWARD
    smallest_risk = 1e-6 * RiskConfig().risk_floor
    assert math.isfinite(total / smallest_risk) and total / smallest_risk < 1e30


def test_docs_quote_the_envelope():
    text = (ROOT / "docs" / "reliability.md").read_text().split("## Input envelope", 1)[1].split("\n## ", 1)[0]
    quoted = {"MIN_RESOLUTION": (S.MIN_RESOLUTION, "0.001"), "MAX_RESOLUTION": (S.MAX_RESOLUTION, "100 m"),
              "MAX_COORDINATE": (S.MAX_COORDINATE, "+-1e7 m"), "MAX_EXTENT": (S.MAX_EXTENT, "1e5 m"),
              "MAX_ALTITUDE": (S.MAX_ALTITUDE, "120 m"), "POI_MIN_MARGIN": (S.POI_MIN_MARGIN, "10 m"),
              "MAX_REWARD": (S.MAX_REWARD, "1e6"), "MAX_POSITION": (P.MAX_POSITION, "+-2e7 m"),
              "MAX_DEPTH": (P.MAX_DEPTH, "32"), "MAX_INTEGER_DIGITS": (P.MAX_INTEGER_DIGITS, "20"),
              "PREVIEW_CHARS": (P.PREVIEW_CHARS, "200 characters")}
    for name, (value, shown) in quoted.items():
        assert float(shown.split()[0].lstrip("+-")) == value, name
        assert shown in text, f"{name} = {value} is not quoted as {shown!r} in docs/reliability.md"
    assert "`" + "DEFAULT_MAX_BYTES" + "`" in text and all(f"{n:,} B" in text for n in (4_000_000, 16_384))


# -- unit: strict JSON ------------------------------------------------------------------------


def test_duplicate_keys_are_refused_naming_the_key():
    e = _refused(P.decode_input, "poi", b'{"format":"vantage.poi/1","position":[1,1],"position":[2,2]}')
    assert (e.reason, e.field) == ("duplicate_key", "$.position")
    assert "'position'" in e.message and "[1, 1]" in e.message and "[2, 2]" in e.message
    e = _refused(P.decode_input, "map", b'{"format":"vantage.map/1","resolution":1,"occupancy":["."],'
                                        b'"tether":{"max_length":5,"max_length":500}}')
    assert (e.reason, e.field) == ("duplicate_key", "$..max_length") and "500" in e.message


@pytest.mark.parametrize("depth", [40, 1000, 100_000])
def test_deep_nesting_is_refused_before_parsing(depth):
    raw = b'{"format":"vantage.command/1","plan_id":' + b"[" * depth + b"]" * depth + b"}"
    e = _refused(P.decode_input, "command", raw, 10**7)
    assert (e.reason, e.field) == ("too_deep", "$") and str(depth + 1) in e.message and "32" in e.message


def test_brackets_inside_strings_do_not_count_as_nesting():
    raw = P.encode({"format": "vantage.map/1", "resolution": 1.0, "name": "[" * 150 + '"{\\' * 12,
                    "occupancy": ["..", ".."]})
    assert P.decode_input("map", raw)["name"].startswith("[[[")


def test_huge_integers_are_refused_by_name():
    e = _refused(P.decode_input, "command", b'{"format":"vantage.command/1","plan_id":' + b"9" * 5000 + b"}")
    assert (e.reason, e.field) == ("huge_number", "$") and "5000 digits" in e.message and "20" in e.message
    e = _refused(P.decode_input, "poi", b'{"format":"vantage.poi/1","position":[1,-' + b"1" * 400 + b"]}")
    assert e.reason == "huge_number" and "400 digits" in e.message
    # what fits in 64 bits is an ordinary integer
    assert P.decode_input("poi", b'{"format":"vantage.poi/1","position":[1,2]}')["position"] == [1, 2]


def test_a_shape_that_overflows_64_bits_is_refused_not_wrapped():
    raw = P.encode({"format": "vantage.rewards/1", "shape": [2**62, 4], "values_b64": ""})
    e = _refused(lambda: P.rewards_from_payload(P.decode_input("rewards", raw)))
    assert e.field == "$.shape" and str(2**64) in e.message
    raw = P.encode({"format": "vantage.map/1", "resolution": 1.0, "shape": [2**62, 4], "occupancy_b64": ""})
    e = _refused(lambda: P.map_from_payload(P.decode_input("map", raw)))
    assert e.field == "$.shape" and str(2**64) in e.message


def test_plan_id_from_the_selector_is_checked_like_the_payload():
    e = _refused(P.command_from_payload, "approve", b"", "plan_id=" + "x" * 5000)
    assert e.field == "$.plan_id" and "5000 characters" in e.message
    assert P.command_from_payload("approve", b"", "plan_id=abc")["plan_id"] == "abc"


def test_first_non_finite_names_the_field_and_encode_is_strict():
    msg = {"a": [1.0, {"b": 2.0, "c": [0.0, math.inf]}], "d": np.array([1.0, math.nan])}
    assert P.first_non_finite(msg) == ("$.a[1].c[1]", math.inf)
    path, value = P.first_non_finite({"d": np.array([[1.0], [math.nan]])})
    assert path == "$.d[1, 0]" and math.isnan(value)
    assert P.first_non_finite({"ok": [1, 2.5, "x", None, True]}) is None
    e = _refused(P.check_finite, {"reward": math.inf})
    assert (e.reason, e.field) == ("non_finite", "$.reward") and "inf" in e.message
    with pytest.raises(ValueError):
        P.encode({"reward": math.inf})


def test_plan_payload_leaves_out_non_finite_stats(demo):
    from planner import plan_scene

    plan = plan_scene(demo, "approx")
    plan.stats.update(upper_bound=math.inf, gap=math.nan, note="x")
    msg = P.plan_to_payload(plan, plan_id="p", scene_revision="r")
    assert msg["gap"] is None and "upper_bound" not in msg["stats"] and msg["stats"]["note"] == "x"
    P.validate(json.loads(P.encode(msg)), P.SCHEMAS["plan"])


# -- service: over real Zenoh ------------------------------------------------------------------


@contextlib.contextmanager
def _service(tmp_path, name="env"):
    from vehicle.testing import free_udp_port

    # no vehicle on this URL: the service keeps trying, which these tests do not need
    cfg = service_config(str(tmp_path / f"{name}.sqlite"), f"udpout://127.0.0.1:{free_udp_port()}", worker="thread",
                         vehicle_id=name)
    # the tests hold the first proposal as the one awaiting approval; the anytime improvement
    # replaces demo's within seconds once the kernels are cached (tests/mission/test_anytime.py
    # covers it)
    cfg.planner.improve_seconds = 0.0
    with ServiceThread(cfg) as svc, MissionClient(cfg.prefix, cfg.zenoh.listen) as c:
        c.wait_service(20)
        yield svc, c


def _current_scene(c) -> dict:
    for reply in c.session.get(c.prefix + "scene", timeout=5):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise TimeoutError("no answer from the scene queryable")


def _query(c, name: str, payload: bytes, timeout: float = 15.0) -> dict:
    for reply in c.session.get(c.prefix + "cmd/" + name, payload=payload, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    raise TimeoutError(f"no reply to {name} within {timeout} s")


def _publish_demo(c, demo) -> dict:
    fields, poi, _ = P.scene_to_payload(demo)
    c.publish("poi", P.poi_to_payload(poi))
    c.publish("map", P.map_to_payload(fields))
    return c.wait_plan("proposed", timeout=60)


def _rejection(c, topic: str, since: int) -> dict:
    return c.wait_event("rejected", timeout=10, since=since, predicate=lambda e: e["data"]["topic"] == topic)["data"]


@pytest.fixture(scope="module")
def served(tmp_path_factory, demo):
    """One service with the demo scene in force and its first plan proposed."""
    with _service(tmp_path_factory.mktemp("served")) as (svc, c):
        first = _publish_demo(c, demo)
        yield svc, c, first


@pytest.mark.slow
@pytest.mark.parametrize("topic, make, field, text", [
    ("rewards", lambda d: P.rewards_to_payload(np.full(d.shape, 1e308)), "$.values", "1e+308"),
    ("map", lambda d: _map(d, origin=[1.7e308, 0.0]), "$.origin[0]", "1.7e+308"),
    ("map", lambda d: _map(d, resolution=1e-300), "$.resolution", "1e-300"),
    ("map", lambda d: _map(d, altitude=150.0), "$.altitude", "150.0"),
    ("poi", lambda d: {"format": "vantage.poi/1", "position": [1000.0, 1000.0]}, "$.poi.position", "1000.0"),
    ("poi", lambda d: b'{"format":"vantage.poi/1","position":[1,1],"position":[2.5,1.75]}', "$.position", "[2.5"),
    ("poi", lambda d: b'{"format":"vantage.poi/1","position":[1,' + b"7" * 5000 + b"]}", "$", "5000 digits"),
], ids=["rewards-1e308", "origin-1.7e308", "resolution-1e-300", "altitude-150-on-6m-tether", "poi-1000-1000",
        "duplicate-key", "5000-digits"])
def test_service_refuses_and_keeps_the_scene_in_force(served, demo, topic, make, field, text):
    svc, c, first = served
    before = _current_scene(c)
    mark = len(c.events)
    c.publish(topic, make(demo))
    data = _rejection(c, topic, mark)
    assert data["field"] == field and text in data["message"], data
    # the scene in force, its revision and the pending plan are as they were
    state = c.wait("state", lambda s: s["periodic"], timeout=5, since=len(c.states))
    assert _current_scene(c)["revision"] == before["revision"]
    assert state["scene_revision"] == first["scene_revision"] and state["pending_plan_id"] == first["id"]
    assert state["rejected"][topic][data["reason"]] >= 1
    assert not [e for e in c.events[mark:] if e["kind"] in ("scene", "planning", "planning_failed")]


@pytest.mark.slow
@pytest.mark.parametrize("raw, reason", [
    (b'{"format":"vantage.command/1","plan_id":' + b"[" * 1000 + b"]" * 1000 + b"}", "too_deep"),
    (b'{"format":"vantage.command/1","plan_id":' + b"9" * 5000 + b"}", "huge_number"),
    (b'{"format":"vantage.command/1","plan_id":"a","plan_id":"b"}', "duplicate_key"),
    (bytes(range(256)) * 8, "garbage"),
    (b'{"format":"vantage.command/1","plan_id":{"x":[1,2,3]}}', "invalid"),
    (b'{"format":"vantage.command/1","plan_id":"' + b"x" * 20_000 + b'"}', "oversized"),
], ids=["nested-1000", "5000-digits", "duplicate-key", "binary", "wrong-type", "20-kB"])
def test_every_malformed_command_gets_a_reply_a_journal_entry_and_a_count(served, raw, reason):
    svc, c, first = served
    mark = len(c.events)
    counted = svc.call(lambda s: s.rejected["command"].get(reason, 0))
    reply = _query(c, "approve", raw)
    P.validate(reply, P.SCHEMAS["reply"])
    assert reply["ok"] is False and reply["command"] == "approve" and reason in reply["reason"], reply
    data = _rejection(c, "command", mark)
    assert data["reason"] == reason and data["command"] == "approve" and data["bytes"] == len(raw)
    assert len(data["preview"]) <= P.PREVIEW_CHARS  # a preview, not the payload
    c.wait_event("reply", timeout=5, since=mark, predicate=lambda e: e["data"]["command"] == "approve")
    assert svc.call(lambda s: s.rejected["command"].get(reason, 0)) == counted + 1
    # and the service goes on: the plan is still there to approve or reject
    assert svc.call(lambda s: s.pending_plan_id) == first["id"]


@pytest.mark.slow
def test_a_far_new_map_drops_the_old_poi_instead_of_being_refused_for_it(tmp_path, demo):
    """Moving to a map 400 km away: the POI in force (near the old map) must not wedge the
    scene (the new map refused for the old POI, the new POI refused against the old map)."""
    with _service(tmp_path, "far") as (svc, c):
        _publish_demo(c, demo)
        far_origin = [400_000.0 + v for v in demo.origin_array.tolist()]
        mark = len(c.events)
        c.publish("map", _map(demo, origin=far_origin))
        dropped = c.wait_event("poi_dropped", timeout=15, since=mark)["data"]
        assert "poi" in dropped["reason"] and dropped["poi"] == P.poi_to_payload(demo.poi)
        scene = c.wait_event("scene", timeout=15, since=mark)["data"]
        assert "map" in scene["changed"] and scene["poi"] is None
        # a POI for the new map is accepted now and planned
        mark, plans = len(c.events), len(c.plans)
        c.publish("poi", {"format": "vantage.poi/1",
                          "position": [far_origin[0] + 1.0, far_origin[1] + 1.0]})
        assert c.wait_event("scene", timeout=15, since=mark)["data"]["poi"] is not None
        c.wait_plan("proposed", timeout=60, since=plans)


@pytest.mark.slow
def test_a_non_finite_plan_is_planning_failed_never_published(tmp_path, demo):
    from planner.base import Plan

    with _service(tmp_path) as (svc, c):
        first = _publish_demo(c, demo)
        mark_events, mark_plans = len(c.events), len(c.plans)

        def finish_with_infinity(s):
            plan = Plan(cells=[tuple(demo.start)], points=np.array([demo.cell_to_world(demo.start)]),
                        reward=math.inf, risk=1.0, utility=math.inf, breakdown=[], algorithm="approx")
            s.machine.move("planning", "test: a planner returned an infinite reward")
            s._on_plan(plan, "rev-of-a-new-map", 0.1)

        svc.call(finish_with_infinity)
        failed = c.wait_event("planning_failed", timeout=10, since=mark_events)["data"]
        assert "reward" in failed["reason"] and "inf" in failed["reason"]
        # the plan pending on the old scene is no longer approvable: it was superseded
        gone = c.wait("plan", lambda p: p["id"] == first["id"] and p["state"] == "superseded", 10, since=mark_plans)
        assert "could not be planned" in gone["reason"]
        c.wait_state("idle", timeout=10)
        assert not [p for p in c.plans[mark_plans:] if p["id"] != first["id"]]
        reply = c.command("approve", first["id"])
        assert not reply["ok"] and "stale" in reply["reason"]


@pytest.mark.slow
def test_planning_that_raises_is_planning_failed_and_the_old_plan_goes_stale(tmp_path, demo):
    with _service(tmp_path) as (svc, c):
        first = _publish_demo(c, demo)
        mark_events, mark_plans = len(c.events), len(c.plans)
        # a fault inside planning (here: a planner that does not exist), then a new POI
        svc.call(lambda s: setattr(s.config.planner, "algorithm", "no-such-planner"))
        c.publish("poi", {"format": "vantage.poi/1", "position": [1.0, 3.5]})
        failed = c.wait_event("planning_failed", timeout=20, since=mark_events)["data"]
        assert "no-such-planner" in failed["reason"] and failed["scene_revision"] != first["scene_revision"]
        gone = c.wait("plan", lambda p: p["id"] == first["id"] and p["state"] == "superseded", 10, since=mark_plans)
        assert "could not be planned" in gone["reason"]
        state = c.wait("state", lambda s: s["state"] == "idle" and not s["planning"], 10)
        assert state["pending_plan_id"] is None
        reply = c.command("approve", first["id"])
        assert not reply["ok"] and "stale" in reply["reason"]
        # repaired, the next scene plans again
        svc.call(lambda s: setattr(s.config.planner, "algorithm", "approx"))
        c.publish("poi", {"format": "vantage.poi/1", "position": [1.25, 3.5]})
        c.wait("plan", lambda p: p["state"] == "proposed" and p["id"] != first["id"], 60, since=mark_plans)


@pytest.mark.slow
def test_a_journaled_map_outside_the_envelope_fails_planning_with_its_reason(tmp_path, demo):
    """A map an older version accepted (origin 1.7e308) in force: planning it fails with a
    named reason and the mission leaves `planning`; before, OverflowError killed the task."""
    with _service(tmp_path) as (svc, c):
        first = _publish_demo(c, demo)
        mark_events, mark_plans = len(c.events), len(c.plans)

        def old_map(s):
            s.map_fields = dict(s.map_fields, origin=[1.7e308, 0.0])
            s.map_hash = "from-an-older-journal"  # the service parses a map once per hash
            s.request_plan("test: a map from an older journal")

        svc.call(old_map)
        failed = c.wait_event("planning_failed", timeout=20, since=mark_events)["data"]
        assert "origin[0]" in failed["reason"] and "1.7e+308" in failed["reason"]
        c.wait("plan", lambda p: p["id"] == first["id"] and p["state"] == "superseded", 10, since=mark_plans)
        c.wait("state", lambda s: s["state"] == "idle" and not s["planning"], 10)


# -- process: vantage sim + vantage serve, a raw Zenoh session -----------------------------------


def _strict_json(line: str):
    def refuse(constant):
        raise ValueError(f"not strict JSON: {constant}")

    return json.loads(line, parse_constant=refuse)


def _stop(proc, timeout=60):
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


@pytest.mark.slow
def test_1e308_rewards_leave_a_service_that_restarts_and_a_strict_journal(tmp_path, demo):
    from vehicle.testing import sim_pair_urls

    journal = tmp_path / "j.sqlite"
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    vehicle_url, ground_url = sim_pair_urls(vehicle_listens=True)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    sim_cmd = [sys.executable, "-m", "vantage", "sim", "demo-2d", "--url", vehicle_url, "--speedup", "4"]
    serve_cmd = [sys.executable, "-m", "vantage", "serve", "--vehicle-url", ground_url, "--listen", endpoint,
                 "--journal", str(journal), "--set", "planner.worker=thread", "--set", "vehicle.id=envp"]
    procs = []

    def serve():
        p = subprocess.Popen(serve_cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        procs.append(p)
        return p

    try:
        procs.append(subprocess.Popen(sim_cmd, cwd=ROOT, env=env, stdin=subprocess.PIPE,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        first = serve()
        with MissionClient("vantage/envp/", [endpoint]) as c:
            c.wait_service(30)
            _publish_demo(c, demo)
            mark = len(c.events)
            # what the adversary did: one raw put of 1e308 rewards from a bare session
            raw = zenoh_session(connect=[endpoint])
            try:
                raw.put("vantage/envp/rewards", P.encode(P.rewards_to_payload(np.full(demo.shape, 1e308))))
                raw.put("vantage/envp/map", P.encode(_map(demo, origin=[1.7e308, 0.0])))
            finally:
                raw.close()
            assert _rejection(c, "rewards", mark)["field"] == "$.values"
            assert _rejection(c, "map", mark)["field"] == "$.origin[0]"
            assert _stop(first) == 0
            mark_states, mark_plans = len(c.states), len(c.plans)
            second = serve()
            # it starts again on that journal and publishes (its `resume` entry is checked
            # in the export below: the console reconnects after the service is up, so it
            # may not hear the first events)
            c.wait("state", lambda s: s["state"] in ("idle", "awaiting_approval"), 60, since=mark_states)
            assert second.poll() is None, second.stderr.read()
            reply = c.command("replan", timeout=15)
            assert reply["command"] == "replan"
            c.wait("plan", lambda p: p["state"] == "proposed", 60, since=mark_plans)
        assert _stop(second) == 0
        export = subprocess.run([sys.executable, "-m", "vantage", "journal", "export", str(journal), "--blobs"],
                                cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        assert export.returncode == 0, export.stderr
        lines = export.stdout.splitlines()
        entries = [_strict_json(line) for line in lines]
        assert len(entries) > 10
        kinds = [e.get("kind") for e in entries]
        assert "resume" in kinds and "rejected" in kinds
        assert not any("Infinity" in line or "NaN" in line for line in lines)
    finally:
        for p in procs:
            if p.stdin is not None:
                with contextlib.suppress(OSError, ValueError):
                    p.stdin.write(b"quit\n")
                    p.stdin.flush()
            _stop(p)
