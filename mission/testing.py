"""Building blocks for scripted tests of the mission service, over real Zenoh sessions
on 127.0.0.1 (scouting off, explicit endpoints, a fresh port each time) and real
MAVLink to the simulated vehicle. Everything started here is stopped on exit.

* :func:`free_tcp_port` - a TCP port free on 127.0.0.1 now.
* :func:`zenoh_session` - a Zenoh peer listening and/or connecting on loopback.
* :class:`MissionClient` - what a console does: publish inputs, send commands, collect
  ``plan``, ``state`` and ``events``.
* :class:`ServiceThread` - a :class:`~mission.service.MissionService` in a thread.
* :class:`MissionStack` - simulated vehicle + service + client, as ``vantage demo``
  and ``vantage scenario run`` use it.

These are the product's own (:mod:`mission.client`, :mod:`mission.stack`), named here
for tests. The pytest fixtures built on them are in :mod:`mission.pytest_plugin`
(docs/mission.md, "Testing your own scenarios").
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from .client import MissionClient, zenoh_session
from .stack import MissionStack, ServiceThread, free_tcp_port, scene_messages, service_config

__all__ = ["free_tcp_port", "zenoh_session", "MissionClient", "ServiceThread", "MissionStack", "service_config",
           "scene_messages", "mission_stack"]


@contextlib.contextmanager
def mission_stack(scene, **options) -> Iterator[MissionStack]:
    with MissionStack(scene, **options) as stack:
        yield stack
