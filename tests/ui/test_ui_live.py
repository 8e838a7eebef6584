"""The console against a real mission service and simulated vehicle over Zenoh on
loopback (mission.testing.MissionStack): approve and fly, hold, reject, a stale approval
refused, and the banner when the service goes away."""

from __future__ import annotations

import asyncio
import functools
import time

import pytest

from mission import protocol as P
from mission.scenes import load_scene
from mission.testing import MissionStack
from ui.app import ConsoleApp
from ui.client import ZenohSource
from ui.model import ConsoleModel

#: Real MAVLink, Zenoh or processes: `pytest -m "not slow"` leaves these out.
pytestmark = [pytest.mark.timeout(90), pytest.mark.slow]


def sync(test):
    @functools.wraps(test)
    def run(*args, **kwargs):
        asyncio.run(asyncio.wait_for(test(*args, **kwargs), 80))

    return run


async def until(pilot, condition, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await pilot.pause(0.05)


def console(stack):
    source = ZenohSource(stack.config.prefix, stack.config.zenoh.listen, console_id="ui-test",
                         lease_ms=stack.config.zenoh.lease_ms)
    model = ConsoleModel(clock=time.monotonic, console_id="ui-test")
    return ConsoleApp(model, sender=source.command, source=source, tick=0.2)


@sync
async def test_approve_fly_hold_then_service_gone(tmp_path):
    # the improvement off: it would replace the proposal with the proven optimum as it is approved
    with MissionStack(load_scene("demo-2d"), journal=str(tmp_path / "j.sqlite"),
                      settings=["planner.improve_seconds=0"]) as st:
        app = console(st)
        async with app.run_test(size=(80, 24)) as pilot:
            await until(pilot, lambda: app.model.service_alive, 10, "the service's liveliness")
            st.publish_scene()
            await until(pilot, lambda: app.model.plan is not None and app.model.plan["state"] == "proposed",
                        30, "a proposed plan")
            # the map the test client published reaches the console through the service
            # (peers do not route between two other peers): the scene in force, republished
            await until(pilot, lambda: app.model.scene is not None, 5, "the scene in force")
            assert app.model.scene.blocked.tolist() == st.scene.blocked.tolist()
            assert app.model.scene.poi.position == st.scene.poi.position
            plan_id = app.model.plan["id"]
            assert app.model.plan.get("greedy"), "the service sends the greedy comparison"
            await pilot.press("a", "y")
            await until(pilot, lambda: (app.model.state or {}).get("plan_id") == plan_id, 10, "the approval")
            assert st.client.wait_event("plan_state", predicate=lambda e: e["data"]["state"] == "approved")[
                "data"]["reason"] == "approved by ui-test (not authenticated)"
            # flown: the vehicle reaches the last waypoint and the map shows it on the approved path
            await until(pilot, lambda: (app.model.state or {}).get("progress", [0, 1])[0]
                        == len(app.model.approved_plan["path"]), 40, "the last waypoint")
            rows = app.query_one("#map").text_rows()
            assert any("*" in r for r in rows)
            # the tether: measured by the vehicle, modelled by the service, and they agree
            v = app.model.vehicle
            assert len(v["tether_contacts_modelled"]) == v["tether_contacts"]
            assert v["tether_length_modelled"] == pytest.approx(v["tether_length"], abs=0.3)
            await pilot.press("h", "y")
            await until(pilot, lambda: any("hold accepted" in line.text for line in app.model.log), 10,
                        "the hold reply")
            await until(pilot, lambda: st.sim.state().mode == "hold", 5, "the vehicle holding")
            # the service goes away: the banner says so within the lease
            t0 = time.monotonic()
            st.service.stop()
            await until(pilot, lambda: app.model.banner() and "SERVICE GONE" in app.model.banner(),
                        st.config.zenoh.lease_ms / 1000 + 1, "the service-gone banner")
            assert time.monotonic() - t0 < st.config.zenoh.lease_ms / 1000 + 1


@sync
async def test_reject_and_stale_approval_refused(tmp_path):
    scene = load_scene("demo-2d")
    with MissionStack(scene, journal=str(tmp_path / "j.sqlite"), settings=["planner.improve_seconds=0"]) as st:
        # the console attaches late: the scene and the plan were published before it existed
        st.publish_scene()
        waiting = st.client.wait_plan("proposed", timeout=30)
        st.client.wait_state("awaiting_approval", timeout=5)
        app = console(st)
        async with app.run_test(size=(80, 24)) as pilot:
            await until(pilot, lambda: app.model.plan is not None and app.model.scene is not None, 10,
                        "the scene and the pending plan, asked for on connect")
            first = app.model.plan["id"]
            assert first == waiting["id"] and app.model.plan["state"] == "proposed"
            assert app.model.scene.blocked.tolist() == scene.blocked.tolist()
            rows = app.query_one("#map").text_rows()
            assert any("o" in r for r in rows) and any("#" in r for r in rows)
            await pilot.press("r", "y")
            await until(pilot, lambda: app.model.plans[first]["state"] == "rejected", 10, "the rejection")
            await pilot.press("p")  # replan: a new plan awaits approval
            await until(pilot, lambda: app.model.plan["id"] != first and app.model.plan["state"] == "proposed",
                        30, "a second plan")
            # an approval that was in flight for the old plan is refused and shown
            app.send_command("approve", first)
            await until(pilot, lambda: any("REFUSED" in line.text for line in app.model.log), 10, "the refusal")
            line = next(line for line in app.model.log if "REFUSED" in line.text)
            assert line.level == "warn" and "stale plan" in line.text and first in line.text


@sync
async def test_a_secured_console_shows_who_it_is_and_hears_only_the_service(tmp_path):
    """As an observer over mutual TLS: the health bar names the authenticated identity, an
    approval is refused by the service (observers may not), and a feeder's fake `state` and
    `alive/service` never reach the console."""
    from mission.config import load_config
    from mission.pki import init_security

    site = tmp_path / "site"
    init_security(site, {"tablet": ["observer"], "feed": ["feeder", "observer"]})
    with MissionStack(load_scene("demo-2d"), journal=str(tmp_path / "j.sqlite"), security=str(site),
                      identity="feed", settings=["planner.improve_seconds=0"]) as st:
        sec = load_config(site / "tablet" / "vantage.toml").security
        source = ZenohSource(st.config.prefix, st.config.zenoh.listen, console_id="ignored", security=sec)
        assert source.console_id == "tablet" and source.connected_as == "tablet (authenticated)"
        model = ConsoleModel(clock=time.monotonic, console_id=source.console_id, connected_as=source.connected_as)
        app = ConsoleApp(model, sender=source.command, source=source, tick=0.2)
        async with app.run_test(size=(120, 30)) as pilot:
            await until(pilot, lambda: app.model.service_alive, 10, "the service's liveliness")
            await until(pilot, lambda: "as tablet (authenticated)" in str(app.query_one("#health").render()), 5,
                        "the identity in the health bar")
            st.publish_scene()
            await until(pilot, lambda: app.model.plan is not None and app.model.plan["state"] == "proposed",
                        30, "a proposed plan")
            await pilot.press("a", "y")
            await until(pilot, lambda: any("REFUSED" in line.text for line in app.model.log), 10, "the refusal")
            line = next(line for line in app.model.log if "REFUSED" in line.text)
            assert "tablet is observer; approve needs the operator role" in line.text
            fake = {"format": P.format_of("state"), "seq": 10**6, "time": 0.0, "state": "done", "plan_id": None,
                    "pending_plan_id": None, "scene_revision": "x", "vehicle": None, "rejected": {}}
            st.client.publish("state", fake)
            token = st.client.session.liveliness().declare_token(st.config.prefix + "alive/service")
            list(st.client.session.get(st.config.prefix + "scene", timeout=5))  # routed by now
            seq = app.model.state["seq"]
            await until(pilot, lambda: app.model.state["seq"] >= seq + 2, 10, "two more real states")
            assert app.model.state["state"] == "awaiting_approval" and app.model.state["security"] == "mtls"
            assert not any("10000" in str(line.text) for line in app.model.log)
            st.service.stop()  # the real token goes: the fake one must not keep the service "up"
            await until(pilot, lambda: app.model.service_alive is False, st.config.zenoh.lease_ms / 1000 + 2,
                        "the service gone")
            token.undeclare()


@sync
async def test_the_plan_card_shows_the_improving_search_and_its_gap_shrinking(tmp_path):
    """demo-2d, where exact needs long to prove the optimum: while the proposal awaits
    approval the card shows the exact search under it, its gap never growing; approving
    stops it and the line goes."""
    from planner.scene import scene_from_dict, scene_to_dict
    from ui.panels import improving_line

    # demo-2d itself is proven in about a second now; with gamma 0.97 the search takes minutes
    scene = scene_from_dict({**scene_to_dict(load_scene("demo-2d")), "gamma": 0.97})
    with MissionStack(scene, journal=str(tmp_path / "j.sqlite"), settings=["planner.improve_seconds=60"]) as st:
        app = console(st)
        async with app.run_test(size=(100, 40)) as pilot:
            await until(pilot, lambda: app.model.service_alive, 10, "the service's liveliness")
            st.publish_scene()
            await until(pilot, lambda: app.model.plan is not None and app.model.plan["state"] == "proposed",
                        30, "a proposed plan")
            reports = []

            def report():
                imp = (app.model.state or {}).get("improving")
                if imp and imp["gap"] is not None and (not reports or imp["nodes"] != reports[-1]["nodes"]):
                    reports.append(imp)
                return len(reports) >= 3

            await until(pilot, report, 30, "three reports of the improving search")
            first = reports[0]["plan_id"]
            gaps = [r["gap"] for r in reports]
            assert all(0.0 <= b <= a + 1e-12 for a, b in zip(gaps, gaps[1:])), gaps
            assert all(r["utility"] >= r["proposal_utility"] * (1 - 1e-12) for r in reports)
            card = str(app.query_one("#plan").render())
            line = improving_line(app.model.state, app.model.plans[first])
            if app.model.plan["id"] == first:  # (a fast proof may have replaced it by now)
                assert line and line.startswith("exact improving:") and line in card and "gap" in line
            await pilot.press("a", "y")
            await until(pilot, lambda: (app.model.state or {}).get("improving") is None, 15,
                        "the search stopped by the approval")
            assert "exact improving" not in str(app.query_one("#plan").render())


@sync
async def test_the_console_shows_the_proposal_replaced_by_the_proven_optimum(tmp_path):
    """A scene where approx is not optimal: the console sees approx's plan, then the
    replacement, its reason on the card, and the old plan superseded."""
    from planner import scene_from_dict
    from tests.mission.test_anytime import SUBOPTIMAL

    with MissionStack(scene_from_dict(SUBOPTIMAL), journal=str(tmp_path / "j.sqlite"),
                      settings=["planner.improve_seconds=20"]) as st:
        app = console(st)
        async with app.run_test(size=(100, 40)) as pilot:
            await until(pilot, lambda: app.model.service_alive, 10, "the service's liveliness")
            st.publish_scene()
            await until(pilot, lambda: app.model.plan is not None, 30, "a plan")
            first = next(p for p in app.model.plans.values() if p["algorithm"] == "approx")
            await until(pilot, lambda: app.model.plan["algorithm"] == "exact" and app.model.plan["state"] == "proposed",
                        30, "the improved proposal")
            better = app.model.plan
            assert better["utility"] > first["utility"] and better["gap"] == 0.0
            await until(pilot, lambda: app.model.plans[first["id"]]["state"] == "superseded", 5,
                        "the old one superseded")
            card = str(app.query_one("#plan").render())
            assert better["id"] in card and "proven optimal" in card and first["id"] in card
            assert "exact  gap 0.0%" in card


def test_demo_without_headless_runs_the_console_and_quitting_stops_the_demo(monkeypatch, capsys):
    """`vantage demo` (no --headless): the stack in the background, the console in the
    foreground over Zenoh; approve from the console, watch it fly, quit: the demo stops."""
    import threading

    from vantage.cli import main

    seen = {}

    async def operator(pilot):
        app = pilot.app
        await until(pilot, lambda: app.model.scene is not None and app.model.plan is not None
                    and app.model.plan["state"] == "proposed", 30, "the demo's scene and plan")
        # approve what the card shows; the exact planner may replace the proposal with the
        # proven optimum meanwhile (demo-2d: within seconds), and then the approval of the
        # superseded one is refused: the operator approves the new one
        approved = []
        deadline = time.monotonic() + 40
        while (app.model.state or {}).get("state") != "executing":
            plan = app.model.plan
            if plan is not None and plan["state"] == "proposed" and plan["id"] not in approved:
                approved.append(plan["id"])
                await pilot.press("a", "y")
            assert time.monotonic() < deadline, f"timed out waiting for the flight (approved {approved})"
            await pilot.pause(0.05)
        seen["plan"] = app.model.state["plan_id"]
        seen["approved"] = approved
        assert seen["plan"] in approved
        await until(pilot, lambda: (app.model.state or {}).get("progress", [0])[0] >= 2, 20, "a waypoint")
        seen["progress"] = app.model.state["progress"]
        await pilot.press("q")

    real_run = ConsoleApp.run

    def headless_run(self, **options):
        seen["app"] = self
        return real_run(self, headless=True, size=(80, 24), auto_pilot=operator)

    monkeypatch.setattr(ConsoleApp, "run", headless_run)
    assert main(["demo", "--speedup", "4"]) == 0
    # at most one approval per proposal shown (one superseded before the confirmation sends
    # nothing, one superseded after it is refused), the flown one last
    sent = seen["app"].sent
    assert seen["progress"][0] >= 2 and sent and sent[-1] == ("approve", seen["plan"])
    assert all(kind == "approve" and p in seen["approved"] for kind, p in sent) and len(set(sent)) == len(sent)
    out = capsys.readouterr().out
    assert "console closed, mission " in out and "collisions: none" in out
    # everything the demo started is gone
    assert not [t for t in threading.enumerate() if t.name == "mission-service" and t.is_alive()]
