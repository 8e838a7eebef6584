"""pytest fixtures for scripted tests of the mission service (docs/mission.md).

Enable them in a ``conftest.py`` with ``pytest_plugins = ["mission.pytest_plugin"]``.
Every fixture stops what it started, also when the test fails.

* ``zenoh_pair`` - two connected Zenoh peers on 127.0.0.1 (fresh port, scouting off).
* ``sim_vehicle`` - ``(SimVehicle, ground_url)`` on the bundled demo-2d scene, x4 speed.
* ``mission_stack_factory`` - ``factory(scene=None, **options) -> MissionStack`` (simulated
  vehicle + service + client); options as :class:`mission.testing.MissionStack`; the anytime
  improvement off unless ``settings`` turns it on (``planner.improve_seconds=S``).
* ``mission_stack`` - a started stack on demo-2d with operator approval.
"""

from __future__ import annotations

import time

import pytest

from .testing import MissionStack, free_tcp_port, zenoh_session

__all__ = ["zenoh_pair", "sim_vehicle", "mission_stack_factory", "mission_stack"]


@pytest.fixture
def zenoh_pair():
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    a = zenoh_session(listen=[endpoint])
    b = zenoh_session(connect=[endpoint])
    deadline = time.monotonic() + 5
    while not list(a.info.peers_zid()) and time.monotonic() < deadline:
        time.sleep(0.02)
    try:
        yield a, b
    finally:
        b.close()
        a.close()


@pytest.fixture
def sim_vehicle():
    from vehicle.testing import running_sim

    from .scenes import load_scene

    with running_sim(load_scene("demo-2d"), speedup=4.0) as pair:
        yield pair


@pytest.fixture
def mission_stack_factory(tmp_path):
    stacks = []

    def factory(scene=None, **options):
        from .scenes import load_scene

        options.setdefault("journal", str(tmp_path / f"journal-{len(stacks)}.sqlite"))
        # no anytime improvement unless the test asks (its settings come after): a proposed
        # plan keeps the id the test saw, and no exact search runs behind every proposal
        options["settings"] = ["planner.improve_seconds=0", *options.get("settings", ())]
        stack = MissionStack(scene or load_scene("demo-2d"), **options)
        stacks.append(stack)
        return stack.start()

    try:
        yield factory
    finally:
        for stack in reversed(stacks):
            stack.stop()


@pytest.fixture
def mission_stack(mission_stack_factory):
    return mission_stack_factory()
