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

The pytest fixtures built on these are in :mod:`mission.pytest_plugin`
(docs/mission.md, "Testing your own scenarios").
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from . import protocol as P
from .config import ServiceConfig, ZenohConfig, apply_overrides, zenoh_config_json

__all__ = ["free_tcp_port", "zenoh_session", "MissionClient", "ServiceThread", "MissionStack", "service_config"]


def free_tcp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def zenoh_session(listen=(), connect=()):
    """A Zenoh peer on loopback with scouting off (close it when done)."""
    import zenoh

    text = zenoh_config_json(ZenohConfig(), listen=list(listen), connect=list(connect))
    return zenoh.open(zenoh.Config.from_json5(text))


class MissionClient:
    """A console's view of one service: inputs out, commands with replies, and every
    ``plan``, ``state`` and ``events`` message collected in arrival order.

    Parameters
    ----------
    prefix : str
        The service's key prefix (``vantage/<vehicle_id>/``).
    connect : list of str
        Endpoints to connect to (the service's ``zenoh.listen``).
    """

    def __init__(self, prefix: str, connect, listen=()):
        self.prefix = prefix
        self.session = zenoh_session(listen=listen, connect=connect)
        self.plans: list[dict] = []
        self.states: list[dict] = []
        self.events: list[dict] = []
        self._cond = threading.Condition()
        self._subs = [
            self.session.declare_subscriber(prefix + name, self._collector(target))
            for name, target in (("plan", self.plans), ("state", self.states), ("events", self.events))
        ]

    def _collector(self, target: list):
        def handler(sample) -> None:
            try:
                msg = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            msg["_received"] = time.monotonic()
            with self._cond:
                target.append(msg)
                self._cond.notify_all()

        return handler

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        with contextlib.suppress(Exception):
            self.session.close()

    def __enter__(self) -> MissionClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_service(self, timeout: float = 10.0) -> None:
        """Until the service's liveliness token is visible (the link is up)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            replies = list(self.session.liveliness().get(self.prefix + "alive/service", timeout=0.5))
            if any(r.ok is not None for r in replies):
                return
            time.sleep(0.1)
        raise TimeoutError(f"no service alive at {self.prefix} within {timeout} s")

    def publish(self, topic: str, message) -> None:
        """Put a message (dict, or raw bytes for fault tests) on an input topic."""
        import zenoh

        payload = message if isinstance(message, (bytes, bytearray)) else P.encode(message)
        # Block rather than drop when the queue is full: put's default drops, and a map
        # or a POI silently lost is a scene that never changed.
        self.session.put(self.prefix + topic, bytes(payload), encoding=zenoh.Encoding.APPLICATION_JSON,
                         congestion_control=zenoh.CongestionControl.BLOCK)

    def command(self, name: str, plan_id: str | None = None, timeout: float = 10.0) -> dict:
        """Send a command query; return the service's reply (raises TimeoutError)."""
        payload = P.encode(P.command_to_payload(plan_id, console="client"))
        for reply in self.session.get(self.prefix + "cmd/" + name, payload=payload, timeout=timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        raise TimeoutError(f"no reply to {name} within {timeout} s")

    def wait(self, kind: str, predicate: Callable[[dict], bool], timeout: float = 10.0, since: int = 0) -> dict:
        """The first ``plans``/``states``/``events`` message from index ``since`` on
        that satisfies ``predicate``; raises TimeoutError quoting the last few."""
        target = {"plan": self.plans, "state": self.states, "event": self.events}[kind]
        deadline = time.monotonic() + timeout
        k = since
        with self._cond:
            while True:
                while k < len(target):
                    if predicate(target[k]):
                        return target[k]
                    k += 1
                left = deadline - time.monotonic()
                if left <= 0:
                    tail = [{kk: v for kk, v in m.items() if kk in ("kind", "data", "state", "reason", "id")}
                            for m in target[-6:]]
                    raise TimeoutError(f"no matching {kind} within {timeout} s; last: {tail}")
                self._cond.wait(min(left, 0.2))

    def wait_state(self, state: str, timeout: float = 10.0, since: int = 0) -> dict:
        return self.wait("state", lambda m: m["state"] == state, timeout, since)

    def wait_event(self, kind: str, timeout: float = 10.0, since: int = 0, predicate=None) -> dict:
        return self.wait("event", lambda m: m["kind"] == kind and (predicate is None or predicate(m)), timeout,
                         since)

    def wait_plan(self, state: str = "proposed", timeout: float = 10.0, since: int = 0) -> dict:
        return self.wait("plan", lambda m: m["state"] == state, timeout, since)


class ServiceThread:
    """A :class:`MissionService` running in its own thread and event loop."""

    def __init__(self, config: ServiceConfig, link_factory=None):
        self.config = config
        self.link_factory = link_factory
        self.service = None
        self.error: BaseException | None = None
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self._loop = None
        self._stop = None

    def start(self, timeout: float = 30.0) -> ServiceThread:
        self._thread = threading.Thread(target=self._main, name="mission-service", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            self.stop()
            raise TimeoutError("the mission service did not start")
        if self.error is not None:
            self.stop()
            raise RuntimeError("the mission service failed to start") from self.error
        return self

    def _main(self) -> None:
        from .service import MissionService

        async def main():
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            self.service = MissionService(self.config, link_factory=self.link_factory)
            waiter = asyncio.create_task(self.service.started.wait())
            runner = asyncio.create_task(self.service.run(self._stop))
            done, _ = await asyncio.wait({waiter, runner}, return_when=asyncio.FIRST_COMPLETED)
            self._ready.set()
            await runner

        try:
            asyncio.run(main())
        except BaseException as e:
            self.error = e
        finally:
            self._ready.set()

    def call(self, fn, timeout: float = 10.0):
        """Run ``fn(service)`` on the service's loop and return its result."""
        async def run():
            return fn(self.service)

        return asyncio.run_coroutine_threadsafe(run(), self._loop).result(timeout)

    def stop(self, timeout: float = 15.0) -> None:
        if self._loop is not None and self._stop is not None:
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout)

    def __enter__(self) -> ServiceThread:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def service_config(journal: str, vehicle_url: str, *, port: int | None = None, approval: str = "operator",
                   hold_seconds: float = 0.0, speed: float = 1.5, worker: str = "thread",
                   vehicle_id: str = "sim") -> ServiceConfig:
    """A loopback config for tests and the demo: fresh Zenoh port, the given journal."""
    cfg = ServiceConfig()
    cfg.zenoh.listen = [f"tcp/127.0.0.1:{port or free_tcp_port()}"]
    cfg.vehicle.id = vehicle_id
    cfg.vehicle.url = vehicle_url
    cfg.vehicle.speed = speed
    cfg.mission.approval = approval
    cfg.mission.hold_seconds = hold_seconds
    cfg.planner.worker = worker
    cfg.journal.path = journal
    return cfg.validate()


def scene_messages(scene) -> tuple[dict, dict | None, dict | None]:
    """The (map, poi, rewards) messages that describe a scene."""
    fields, poi, rewards = P.scene_to_payload(scene)
    return (P.map_to_payload(fields), P.poi_to_payload(poi) if poi is not None else None,
            P.rewards_to_payload(rewards) if rewards is not None else None)


class MissionStack:
    """Simulated vehicle + mission service + a client, all on loopback.

    Parameters
    ----------
    scene : Scene
        The world the vehicle flies in, and the scene first published.
    approval : str
        The service's approval policy.
    speedup : float
        The simulator's speed-up.
    journal : str, optional
        Journal file (default: a fresh temporary one).
    settings : list of str, optional
        Further config fields as ``SECTION.FIELD=VALUE`` (what ``vantage serve --set``
        takes), e.g. ``["vehicle.deviation_limit=0.3"]``.
    """

    def __init__(self, scene, *, approval: str = "operator", speedup: float = 4.0, journal: str | None = None,
                 hold_seconds: float = 0.0, speed: float = 1.5, worker: str = "thread", max_bytes=None,
                 settings=()):
        self.scene = scene
        self.approval = approval
        self.speedup = speedup
        self._tmp = None
        if journal is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="vantage-")
            journal = str(Path(self._tmp.name) / "journal.sqlite")
        self.journal = journal
        self.hold_seconds = hold_seconds
        self.speed = speed
        self.worker = worker
        self.max_bytes = dict(max_bytes or {})
        self.settings = list(settings)
        self._stack = contextlib.ExitStack()
        self.sim = None
        self.service: ServiceThread | None = None
        self.client: MissionClient | None = None

    def start(self) -> MissionStack:
        from vehicle.testing import running_sim

        try:
            self.sim, ground = self._stack.enter_context(running_sim(self.scene, speedup=self.speedup))
            self.config = service_config(self.journal, ground, approval=self.approval,
                                         hold_seconds=self.hold_seconds, speed=self.speed, worker=self.worker)
            self.config.mission.max_bytes = self.max_bytes
            apply_overrides(self.config, self.settings)
            self.service = self._stack.enter_context(ServiceThread(self.config))
            self.client = self._stack.enter_context(MissionClient(self.config.prefix, self.config.zenoh.listen))
            self.client.wait_service()
        except BaseException:
            self.stop()
            raise
        return self

    def publish_scene(self, scene=None) -> None:
        m, poi, rewards = scene_messages(scene or self.scene)
        if poi is not None:  # the map last: it completes the scene, so one plan follows
            self.client.publish("poi", poi)
        if rewards is not None:
            self.client.publish("rewards", rewards)
        self.client.publish("map", m)

    def stop(self) -> None:
        self._stack.close()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    def __enter__(self) -> MissionStack:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


@contextlib.contextmanager
def mission_stack(scene, **options) -> Iterator[MissionStack]:
    with MissionStack(scene, **options) as stack:
        yield stack
