"""Protocol payloads of the bundled demo-2d scene and a real plan of it, for the console
tests (tests/test_ui_*.py). Built once per test session; nothing here has a clock."""

from __future__ import annotations

import functools

import pytest

from mission import protocol as P
from mission.scenes import load_scene
from mission.testing import scene_messages


@functools.cache
def demo():
    """``(scene, plan)`` of demo-2d, planned by the paper's algorithm as written (the
    oracle the fast planners are tested against: pure Python, so these tests do not
    depend on the compiled engine)."""
    from planner import plan_scene

    scene = load_scene("demo-2d")
    return scene, plan_scene(scene, "approx-reference")


@functools.cache
def demo_greedy():
    """The greedy comparison the service's worker sends with a plan of demo-2d."""
    from planner import Problem, greedy_plan

    return greedy_plan(Problem(demo()[0]))


def scene_payloads() -> list[tuple[str, dict]]:
    return payloads_of(demo()[0])


def payloads_of(scene) -> list[tuple[str, dict]]:
    """The map, POI and rewards messages of ``scene`` (those it has), as the service sends them."""
    m, poi, rewards = scene_messages(scene)
    out = [("map", m)]
    if poi is not None:
        out.append(("poi", poi))
    if rewards is not None:
        out.append(("rewards", rewards))
    return out


def plan_payload(plan_id: str = "p0001", state: str = "proposed", greedy: bool = True) -> dict:
    scene, plan = demo()
    msg = P.plan_to_payload(plan, plan_id=plan_id, scene_revision=P.scene_revision(scene), state=state,
                            greedy=demo_greedy() if greedy else None)
    msg["stats"] = {}  # timings differ run to run; the console does not show them
    return msg


def state_payload(state: str = "awaiting_approval", *, pending: str | None = "p0001", plan_id: str | None = None,
                  position=None, yaw: float = 0.0, progress=(0, 0), seq: int = 1, contacts=(),
                  measured_contacts: int = 0, measured_length: float = 0.0, modelled_length: float = 0.0) -> dict:
    """A state message; ``contacts`` are the modelled contact points (ENU), the measured
    count is ``measured_contacts``; tether lengths in metres."""
    scene, _ = demo()
    if position is None:
        position = [*scene.cell_to_world(scene.start), 0.0]
    return {
        "format": P.format_of("state"), "seq": seq, "time": 1_700_000_000.0, "state": state, "reason": "",
        "plan_id": plan_id, "pending_plan_id": pending, "scene_revision": P.scene_revision(scene),
        "planning": False, "progress": list(progress),
        "vehicle": {"position": [float(c) for c in position], "velocity": [0.0, 0.0, 0.0], "yaw": yaw,
                    "mode": "hold", "armed": False, "in_air": False, "battery": 0.87, "tether_length": measured_length,
                    "tether_contacts": measured_contacts, "tether_at_limit": False, "link_alive": True,
                    "tether_contacts_modelled": [[float(v) for v in p] for p in contacts],
                    "tether_length_modelled": modelled_length},
        "rejected": {"map": {}, "poi": {}, "pose": {}, "rewards": {}, "command": {}},
        "home": {"enu": [*scene.cell_to_world(scene.start), 0.0], "cell": list(scene.start), "source": "map",
                 "problem": None, "conflict": None, "claims": [
                     {"source": "map", "enu": [*scene.cell_to_world(scene.start), 0.0], "vertical": True}]},
    }


def event_payload(seq: int, kind: str, **data) -> dict:
    return {"format": "vantage.event/1", "seq": seq, "time": 1_700_000_000.0 + seq, "kind": kind, "data": data}


def demo_app(size_hint=None, **kwargs):
    """A console fed the demo scene, a proposed plan, a state and a few events, with a
    frozen clock (ages 0) and no wall clock (no plan age)."""
    from ui.app import ConsoleApp
    from ui.model import ConsoleModel

    model = ConsoleModel(clock=lambda: 100.0, console_id="test-console")
    for topic, msg in scene_payloads():
        model.apply(topic, P.encode(msg))
    model.apply("plan", P.encode(plan_payload()))
    model.apply("state", P.encode(state_payload()))
    model.apply("events", P.encode(event_payload(1, "service_started", prefix="vantage/sim/")))
    model.apply("events", P.encode(event_payload(2, "rejected", topic="pose", reason="garbage", field="$")))
    model.apply("events", P.encode(event_payload(3, "plan", id="p0001", utility=0.4844)))
    model.set_alive(True)
    model.log = type(model.log)([line for line in model.log if line.kind != "service"], maxlen=model.log.maxlen)
    return ConsoleApp(model, tick=0, wall_clock=None, **kwargs)


@pytest.mark.slow
def test_payloads_are_what_the_service_sends():
    """The fixtures pass the service's own schemas, so the console tests speak the protocol."""
    for topic, msg in scene_payloads():
        P.decode_input(topic, P.encode(msg))
    P.validate(plan_payload(), P.SCHEMAS["plan"])
    P.validate(state_payload(), P.SCHEMAS["state"])
    P.validate(event_payload(1, "plan", id="p0001"), P.SCHEMAS["event"])
