"""The console offline: Textual's Pilot drives the app, fed protocol payloads of a real
plan of demo-2d; commands go to a recording sender instead of Zenoh."""

from __future__ import annotations

import asyncio
import functools

import numpy as np
import pytest

from mission import protocol as P
from tests.ui.test_ui_payloads import demo, demo_app, plan_payload, state_payload
from ui.app import ConfirmScreen, HelpScreen, Liveliness
from ui.map_view import MapView, heading_arrow


def sync(test):
    """Run an async test in a fresh event loop (no asyncio plugin needed). The limit only
    guards against a hang: a test's first plan may compile the planner's kernels (a fresh
    clone, a loaded machine: 20 s was too little once)."""
    @functools.wraps(test)
    def run(*args, **kwargs):
        asyncio.run(asyncio.wait_for(test(*args, **kwargs), 120))

    return run


class Recorder:
    """A sender that records commands and answers like the service would."""

    def __init__(self, reply=None):
        self.calls = []
        self.reply = reply or {}

    def __call__(self, command, plan_id):
        self.calls.append((command, plan_id))
        base = {"format": "vantage.reply/1", "command": command, "ok": True, "state": "executing",
                "plan_id": plan_id}
        return {**base, **self.reply}


def screen_text(app) -> str:
    return "\n".join(strip.text for strip in app.screen._compositor.render_strips())


@sync
async def test_map_draws_obstacles_path_vehicle_and_poi_where_they_are():
    scene, plan = demo()
    app = demo_app()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        rows = app.query_one(MapView).text_rows()
        nx, ny = scene.shape

        def at(cell):  # north up: row ny-1-j; east right: two columns per cell at this size
            i, j = cell[:2]
            return rows[ny - 1 - j][2 * i: 2 * i + 2]

        for i, j in np.argwhere(scene.blocked):
            assert at((i, j)) == "##", (i, j)
        for i, j in np.argwhere(~scene.blocked):
            assert "#" not in at((i, j)), (i, j)
        for cell in plan.cells[1:-1]:
            assert at(cell) == "oo", cell
        assert at(plan.cells[-1])[0] == "G"
        assert at(scene.start)[0] == heading_arrow(0.0) == "→"
        assert at(scene.world_to_cell(scene.poi.position))[0] == "P"
        # the vehicle moves: a state with the vehicle one cell north, heading north
        x, y = scene.cell_to_world((3, 3))
        app.feed("state", P.encode(state_payload(position=[x, y, 1.5], yaw=np.pi / 2, seq=2)))
        await pilot.pause()
        rows = app.query_one(MapView).text_rows()
        assert at((3, 3))[0] == "↑" and at(scene.start)[0] != "↑"
        # inside an obstacle (a bad pose) it is still drawn
        x, y = scene.cell_to_world((5, 4))
        assert scene.blocked[5, 4]
        app.feed("state", P.encode(state_payload(position=[x, y, 1.5], yaw=np.pi, seq=3)))
        await pilot.pause()
        rows = app.query_one(MapView).text_rows()
        assert at((5, 4)) == "←#"


@sync
async def test_approve_names_the_plan_and_sends_its_id():
    sender = Recorder()
    app = demo_app(sender=sender)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("a")
        await pilot.pause()
        assert isinstance(app.screen, ConfirmScreen)
        assert "Approve plan p0001?" in screen_text(app)
        await pilot.press("y")
        await app.workers.wait_for_complete()
        await pilot.pause()
        assert sender.calls == [("approve", "p0001")]
        assert "approve p0001 accepted" in screen_text(app)


@sync
async def test_cancelled_approval_sends_nothing():
    sender = Recorder()
    app = demo_app(sender=sender)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("a", "n")
        await pilot.pause()
        assert sender.calls == [] and not isinstance(app.screen, ConfirmScreen)


@sync
async def test_reject_is_confirmed_and_sent():
    sender = Recorder({"state": "idle"})
    app = demo_app(sender=sender)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("r")
        await pilot.pause()
        assert "Reject plan p0001?" in screen_text(app)
        await pilot.press("y")
        await app.workers.wait_for_complete()
        assert sender.calls == [("reject", "p0001")]


@sync
async def test_stale_approval_refusal_stands_out():
    sender = Recorder({"ok": False, "reason": "stale plan p0001: it is superseded", "state": "awaiting_approval"})
    app = demo_app(sender=sender)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("a", "y")
        await app.workers.wait_for_complete()
        await pilot.pause()
        line = app.model.log[-1]
        assert line.level == "warn" and "REFUSED: stale plan p0001" in line.text
        assert "REFUSED: stale plan p0001" in screen_text(app)


@sync
async def test_plan_replaced_while_confirming_is_not_approved():
    sender = Recorder()
    app = demo_app(sender=sender)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("a")
        await pilot.pause()
        app.feed("plan", P.encode(plan_payload("p0002")))
        app.feed("state", P.encode(state_payload(pending="p0002", seq=2)))
        await pilot.press("y")
        await pilot.pause()
        assert sender.calls == []
        assert "replaced while confirming" in app.model.log[-1].text


@pytest.mark.parametrize("key,command", [("h", "hold"), ("l", "land"), ("b", "return")])
@sync
async def test_flight_commands_are_confirmed(key, command):
    sender = Recorder()
    app = demo_app(sender=sender)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press(key)
        await pilot.pause()
        assert f"Send {command.upper()}" in screen_text(app)
        await pilot.press("y")
        await app.workers.wait_for_complete()
        assert sender.calls == [(command, None)]


@sync
async def test_banner_when_service_gone_or_state_stale():
    app = demo_app()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        assert "SERVICE GONE" not in screen_text(app)
        app.post_message(Liveliness(False))
        await pilot.pause()
        assert "SERVICE GONE" in screen_text(app)
        app.model.set_alive(True)
        app.model.clock = lambda: 130.0  # 30 s after the last state
        app.refresh_panels()
        await pilot.pause()
        assert "STALE: no state for 30 s" in screen_text(app)


@sync
async def test_events_filter_and_refused_payloads():
    app = demo_app()
    async with app.run_test(size=(80, 24)) as pilot:
        app.feed("plan", b"{not json")
        await pilot.pause()
        assert app.model.log[-1].level == "warn" and "plan: garbage" in app.model.log[-1].text
        await pilot.press("slash", *"rejected", "enter")
        await pilot.pause()
        text = screen_text(app)
        assert "events (filter: rejected)" in text and "topic=pose" in text and "service_star" not in text


@sync
async def test_help_screen():
    app = demo_app()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("question_mark")
        await pilot.pause()
        assert isinstance(app.screen, HelpScreen) and "approve the plan on screen" in screen_text(app)
        await pilot.press("escape")
        assert not isinstance(app.screen, HelpScreen)


@sync
async def test_large_map_shrinks_into_the_widget():
    from ui.app import ConsoleApp
    from ui.model import ConsoleModel

    occupancy = ["." * 120 for _ in range(300)]
    occupancy[150] = "#" * 120  # a wall across x = 150 m
    model = ConsoleModel(clock=lambda: 0.0)
    assert model.apply("map", P.encode({"format": "vantage.map/1", "resolution": 1.0, "occupancy": occupancy}))
    app = ConsoleApp(model, tick=0, wall_clock=None)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        rows = app.query_one(MapView).text_rows()
        assert all(len(r) == app.query_one(MapView).size.width for r in rows)
        columns = {k for r in rows for k, ch in enumerate(r) if ch == "#"}
        assert len(columns) == 1  # the wall is one column of the shrunk map


def test_model_takes_the_connect_answers_without_undoing_newer_publications():
    from tests.ui.test_ui_payloads import scene_payloads
    from ui.model import ConsoleModel

    scene, _ = demo()
    fields, poi, _ = P.scene_to_payload(scene)
    m = ConsoleModel(clock=lambda: 0.0)
    moved = P.poi_to_payload(type(poi)((1.0, 3.5)))
    newer = P.current_scene_to_payload(fields, P.poi_from_payload(moved), None, seq=2)
    older = P.current_scene_to_payload(fields, poi, None, seq=1)
    assert m.apply("scene", P.encode(newer)) and m.apply("scene", P.encode(older))
    assert m.scene.poi.position == (1.0, 3.5) and m.seen["map"] == 0.0
    assert not [name for name, _ in scene_payloads() if name not in ("map", "poi", "rewards")]
    # plans: the answer brings the pending plan; a newer state from `plan` is kept
    approved = dict(plan_payload("p7", state="approved"), time=20.0)
    m.apply("plan", P.encode(approved))
    m.apply("plans", P.encode(P.plans_to_payload([dict(plan_payload("p7"), time=10.0),
                                                   dict(plan_payload("p8"), time=15.0)])))
    assert m.plans["p7"]["state"] == "approved" and m.plans["p8"]["state"] == "proposed"
    m.apply("state", P.encode(state_payload(pending="p8")))
    assert m.plan["id"] == "p8"
    # a restarted service counts its scene messages from 1 again
    m.set_alive(False)
    m.set_alive(True)
    assert m.apply("scene", P.encode(P.current_scene_to_payload(fields, poi, None, seq=1)))
    assert m.scene.poi.position == poi.position


@sync
async def test_greedy_comparison_from_the_plan_is_on_the_card_and_the_map():
    from tests.ui.test_ui_payloads import demo_greedy

    scene, plan = demo()
    greedy = demo_greedy()
    app = demo_app()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        text = screen_text(app)
        assert (f"greedy {len(greedy.cells)} cells: reward {greedy.reward - plan.reward:+.3f} "
                f"for risk {greedy.risk - plan.risk:+.3f}") in text
        rows = app.query_one(MapView).text_rows()
        ny = scene.shape[1]
        drawn = [c for c in greedy.cells if c not in plan.cells and c != scene.world_to_cell(scene.poi.position)]
        assert drawn and all(rows[ny - 1 - j][2 * i: 2 * i + 2] == "~~" for i, j in drawn)


@sync
async def test_tether_is_drawn_through_the_modelled_contact_points():
    scene, _ = demo()
    anchor = tuple(scene.tether.anchor)
    # a contact point six cells east of the anchor, the vehicle three cells north of it
    contact = (anchor[0] + 6, anchor[1])
    vehicle = (anchor[0] + 6, anchor[1] + 3)
    assert not scene.grid.is_blocked(contact) and not scene.grid.is_blocked(vehicle)
    app = demo_app()
    async with app.run_test(size=(80, 24)) as pilot:
        app.feed("state", P.encode(state_payload(
            position=[*scene.cell_to_world(vehicle), 1.5], contacts=[scene.cell_to_world(contact)], seq=2)))
        await pilot.pause()
        rows = app.query_one(MapView).text_rows()
        ny = scene.shape[1]

        def at(cell):
            return rows[ny - 1 - cell[1]][2 * cell[0]: 2 * cell[0] + 2]

        assert at(contact)[0] == "c" and at(anchor)[0] == "A"
        between = (contact[0], contact[1] + 1)  # on the segment contact -> vehicle, not anchor -> vehicle
        assert at(between) in ("tt", "oo", "~~"), at(between)
        # the measured count (0) and the model's (1) disagree: the flight panel says so
        assert "0 cp (model 1)" in screen_text(app)


@sync
async def test_a_contact_on_an_obstacle_corner_is_drawn_in_a_free_cell_and_lengths_compared():
    scene, _ = demo()
    blocked = [tuple(int(v) for v in c) for c in np.argwhere(scene.blocked)]
    # an obstacle corner the taut tether wraps: the lower-left corner of the first blocked cell
    cell = blocked[0]
    corner = scene.cell_to_world((cell[0] - 0.5, cell[1] - 0.5))
    vehicle = tuple(scene.start)
    app = demo_app()
    async with app.run_test(size=(80, 24)) as pilot:
        app.feed("state", P.encode(state_payload(
            position=[*scene.cell_to_world(vehicle), 1.5], contacts=[corner], measured_contacts=1,
            measured_length=3.2, modelled_length=2.1, seq=2)))
        await pilot.pause()
        drawn = app.model.tether_contacts()[0]
        assert max(abs(a - b) for a, b in zip(drawn, cell)) <= 1 and not scene.grid.is_blocked(drawn)
        rows = app.query_one(MapView).text_rows()
        assert rows[scene.shape[1] - 1 - drawn[1]][2 * drawn[0]] == "c"
        text = screen_text(app)
        assert "tether 3.20 m / 1 cp (model 2.10 m)" in text and "(model 1)" not in text
        app.feed("state", P.encode(state_payload(
            position=[*scene.cell_to_world(vehicle), 1.5], contacts=[corner], measured_contacts=1,
            measured_length=2.2, modelled_length=2.1, seq=3)))
        await pilot.pause()
        assert "(model" not in screen_text(app)  # within half a metre: nothing to say


def test_console_shades_rewards_as_the_text_renderer_does():
    from mission.render import SHADES, render_map
    from ui.map_view import cell_marks

    app = demo_app()
    scene = app.model.scene
    shade, _ = cell_marks(app.model)
    text = render_map(scene).splitlines()[1:1 + scene.shape[1]]  # inside the frame, north row first
    nx, ny = scene.shape
    compared = 0
    for i in range(nx):
        for j in range(ny):
            ch = text[ny - 1 - j][1 + i]
            if scene.blocked[i, j]:
                assert ch == "#" and shade[i, j] == -1, (i, j)
            elif ch in SHADES:
                assert ch == SHADES[shade[i, j]], (i, j)
                compared += 1
    assert compared > nx * ny // 2


@sync
async def test_command_palette_has_the_consoles_actions_and_confirms_them():
    from ui.app import KEYS, PALETTE

    keys = {k for ks, _ in KEYS for k in ks.split()}
    sender = Recorder()
    app = demo_app(sender=sender)
    async with app.run_test(size=(80, 24)) as pilot:
        titles = [c.title for c in app.get_system_commands(app.screen)]
        assert all(f"{title} ({key})" in titles for title, key, _, _ in PALETTE)
        assert all(key in keys for _, key, _, _ in PALETTE)
        await pilot.press("ctrl+p")
        await pilot.pause()
        await pilot.press(*"Hold (h)")
        await pilot.pause(0.5)
        await pilot.press("enter")
        await pilot.pause()
        assert isinstance(app.screen, ConfirmScreen) and "Send HOLD" in screen_text(app)
        # a dialog is open: the palette offers only Textual's own commands
        assert not any(c.title.startswith("Approve") for c in app.get_system_commands(app.screen))
        await pilot.press("y")
        await app.workers.wait_for_complete()
        assert sender.calls == [("hold", None)]


@sync
async def test_health_bar_dates_a_plan_from_the_connect_answer_and_names_are_whole():
    from ui.model import ConsoleModel

    scene, _ = demo()
    model = ConsoleModel(clock=lambda: 100.0)
    fields, poi, _ = P.scene_to_payload(scene)
    assert model.apply("scene", P.encode(P.current_scene_to_payload(fields, poi, None, seq=1)))
    assert model.apply("plans", P.encode(P.plans_to_payload([plan_payload("p1")])))  # no `plan` message
    assert model.apply("state", P.encode(state_payload(pending="p1")))
    from ui.app import ConsoleApp

    app = ConsoleApp(model, tick=0, wall_clock=None)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        text = screen_text(app)
        assert "plan p1" in text and "plan 0s" in text and "plan never" not in text
        assert "tether_contacts " in text  # the longest element name, not cut


def test_demo_prints_a_new_reason_for_the_same_state_without_an_arrow():
    from vantage.commands.mission import _event_line

    assert _event_line({"kind": "state", "data": {"from": "idle", "to": "idle", "reason": "waiting for a map"}}) \
        == "state idle: waiting for a map"
    assert _event_line({"kind": "state", "data": {"from": "idle", "to": "planning", "reason": "map changed"}}) \
        == "state idle -> planning: map changed"


def test_the_keys_are_the_same_in_the_help_the_readme_and_docs():
    from pathlib import Path

    from ui.app import KEYS

    root = Path(__file__).resolve().parents[2]
    for doc in ("README.md", "docs/console.md"):
        text = (root / doc).read_text()
        for keys, what in KEYS:
            row = "| " + " ".join(f"`{k}`" for k in keys.split()) + " | "
            assert row in text, (doc, keys)
            line = text.split(row, 1)[1].split("\n", 1)[0]
            # the help says "this help" where the docs say "help"
            assert line.rstrip(" |") == what or (keys == "?" and what == "this help"), (doc, keys, line)


@sync
async def test_the_card_shows_a_3d_tethers_bound_beside_its_limit():
    # a plan of demo-3d through the protocol (a floating obstacle: the route bounds the
    # tether): the card shows the bound with the way home along the path against the
    # limit, the numbers the planner held to it (the risk rows carry the estimate)
    from mission.scenes import load_scene
    from tests.planner.test_tether import _three_cells_on
    from tests.ui.test_ui_payloads import payloads_of
    from ui.app import ConsoleApp
    from ui.model import ConsoleModel

    scene = load_scene("demo-3d")
    plan = _three_cells_on(scene)
    model = ConsoleModel(clock=lambda: 100.0, console_id="test-console")
    for topic, msg in payloads_of(scene):
        model.apply(topic, P.encode(msg))
    msg = P.plan_to_payload(plan, plan_id="p0001", scene_revision=P.scene_revision(scene), state="proposed")
    msg["stats"] = {}
    tether = msg["tether"]
    assert tether["bound"] == "route"
    home = max(tether["home_bound"])
    k = tether["home_bound"].index(home)
    expected = (f"bound {tether['length_bound'][k]:.2f}+home {tether['way_home'][k]:.2f}={home:.2f}/"
                f"{scene.tether.max_length:g} m")
    model.apply("plan", P.encode(msg))
    model.apply("state", P.encode(state_payload()))
    model.set_alive(True)
    app = ConsoleApp(model, tick=0, wall_clock=None)
    async with app.run_test(size=(120, 40)) as pilot:
        await pilot.pause()
        text = screen_text(app)
        assert expected in text, text
