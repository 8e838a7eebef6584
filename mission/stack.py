"""The whole system on loopback in one process: simulated vehicle + mission service + a
client, as ``vantage demo`` and ``vantage scenario run`` use it (and the tests, through
:mod:`mission.testing`). Everything started here is stopped on exit, in reverse order.

* :func:`free_tcp_port` - a TCP port free on 127.0.0.1 now.
* :class:`ServiceThread` - a :class:`~mission.service.MissionService` in a thread.
* :func:`service_config` - a loopback service config: fresh Zenoh port, the given journal.
* :func:`scene_messages` - the (map, poi, rewards) messages that describe a scene.
* :class:`MissionStack` - the simulated vehicle, a :class:`ServiceThread` and a
  :class:`~mission.client.MissionClient`.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import tempfile
import threading
from pathlib import Path

from . import protocol as P
from .client import MissionClient
from .config import ServiceConfig, apply_overrides, load_config

__all__ = ["free_tcp_port", "ServiceThread", "service_config", "scene_messages", "MissionStack"]


def free_tcp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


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
    security : str, optional
        A folder written by ``vantage security init`` (:func:`mission.pki.init_security`):
        the service takes its ``service/service.toml`` security and listens on a fresh
        ``tls/127.0.0.1`` port; :meth:`client_as` opens a client as one of its identities.
    identity : str, optional
        With ``security``: the identity of the stack's own client (``client``), which
        publishes the scene and waits for plans (so a feeder and an observer at least).
    sim_options : dict, optional
        Further options of the simulated vehicle (those :class:`vehicle.sim.process.SimProcess`
        forwards), e.g. ``{"signing_key": key}``. The vehicle runs in a process of its own:
        ``stack.sim`` is its :class:`~vehicle.sim.process.SimProcess` (``state()``,
        ``inject()``, ``clear()``, ``counters()``, ``home_enu``).
    link_timeout : float
        The service's ``vehicle.link_timeout``: 1.9 s, not the product's 1 s, because the
        simulator, MAVSDK and the service share this machine's cores, and on a loaded one
        (a test suite beside a CPU hog) telemetry is delivered up to 1.5 s late with no link
        fault at all. ``settings`` may still set it.
    """

    def __init__(self, scene, *, approval: str = "operator", speedup: float = 4.0, journal: str | None = None,
                 hold_seconds: float = 0.0, speed: float = 1.5, worker: str = "thread", max_bytes=None,
                 settings=(), security: str | None = None, identity: str | None = None, sim_options=None,
                 link_timeout: float = 1.9):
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
        self.security = security
        self.identity = identity
        self.sim_options = dict(sim_options or {})
        self.link_timeout = link_timeout
        self._stack = contextlib.ExitStack()
        self.sim = None
        self.service: ServiceThread | None = None
        self.client: MissionClient | None = None

    def start(self) -> MissionStack:
        from vehicle.loopback import sim_pair_urls
        from vehicle.sim.process import SimProcess  # at first use: it loads the simulator's module

        try:
            # the simulator in a process of its own, as PX4's SITL: its clocks share no
            # interpreter with the service, MAVSDK and a console (docs/vehicle.md)
            vehicle_url, ground = sim_pair_urls(vehicle_listens=True)
            self.sim = self._stack.enter_context(SimProcess(self.scene, vehicle_url, speedup=self.speedup,
                                                            **self.sim_options))
            self.config = service_config(self.journal, ground, approval=self.approval,
                                         hold_seconds=self.hold_seconds, speed=self.speed, worker=self.worker)
            self.config.mission.max_bytes = self.max_bytes
            self.config.vehicle.link_timeout = self.link_timeout
            if self.security is not None:
                self.config.security = load_config(Path(self.security) / "service" / "service.toml").security
                self.config.zenoh.listen = [f"tls/127.0.0.1:{free_tcp_port()}"]
            apply_overrides(self.config, self.settings)
            self.service = self._stack.enter_context(ServiceThread(self.config))
            if self.security is not None:
                self.client = self._stack.enter_context(self.client_as(self.identity))
            else:
                self.client = self._stack.enter_context(MissionClient(self.config.prefix, self.config.zenoh.listen))
            self.client.wait_service()
        except BaseException:
            self.stop()
            raise
        return self

    def client_as(self, identity: str) -> MissionClient:
        """A new client of this (secured) stack's service as ``identity`` (the caller
        closes it): its credentials from ``<security>/<identity>/vantage.toml``."""
        sec = load_config(Path(self.security) / identity / "vantage.toml").security
        return MissionClient(self.config.prefix, self.config.zenoh.listen, security=sec)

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
