"""The vehicle link: an asyncio object over MAVSDK 4 that flies Vantage plans.

Nothing else in Vantage imports mavsdk. Positions cross this border in map ENU
(:mod:`vehicle.frames`); inside, the link speaks PX4's local NED. Every command raises
one :mod:`vehicle.errors` type naming the step and the reason; link loss is detected
from telemetry silence (``link_timeout``, 1 s by default) and reported as an event.

Example
-------
::

    async with VehicleLink(home_enu=(0.0, 0.0, 0.0)) as link:
        await link.connect("udpin://127.0.0.1:14540")
        await link.wait_ready()
        await link.arm()
        await link.takeoff(1.5)
        await link.fly(path_enu, poi=poi_enu, speed=0.5)
        await link.hold()
        await link.return_along_path()
        await link.land()
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from collections import deque
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, replace

import numpy as np

from .errors import (
    Collision,
    CommandDenied,
    CommandTimeout,
    CommandUnsupported,
    ConnectError,
    FlightAborted,
    LinkLost,
    NotReady,
    TetherLimit,
    VehicleError,
)
from .follow import Follower, yaw_towards
from .frames import GeoOrigin, LocalFrame, geodetic_to_ned, ned_to_geodetic
from .urls import check_url

__all__ = [
    "Telemetry",
    "Readiness",
    "VehicleEvent",
    "Progress",
    "LinkDown",
    "LinkUp",
    "StatusMessage",
    "ModeChange",
    "FlightResult",
    "VehicleLink",
    "check_url",
]

log = logging.getLogger(__name__)

# -- what the link reports --------------------------------------------------------------------


@dataclass(frozen=True)
class Telemetry:
    """One snapshot of the vehicle, in the map frame.

    Attributes
    ----------
    time : float
        ``time.monotonic()`` of the snapshot, seconds.
    position_enu, velocity_enu : tuple of float or None
        Map ENU metres and metres per second; ``None`` until the vehicle reports them
        (``position_enu`` also while the link's frame is not placed in the map:
        :meth:`VehicleLink.place`).
    position_ned : tuple of float or None
        The vehicle's own local NED position, metres from its local origin (its home),
        whatever the link knows of the map.
    global_position : tuple of float or None
        Latitude and longitude (degrees) and altitude (metres above mean sea level) the
        vehicle reports (GLOBAL_POSITION_INT); ``None`` until it does.
    gps_ok : bool
        The vehicle says its global position is valid (health ``is_global_position_ok``).
    gps_uncertainty : float or None
        Horizontal uncertainty of the GPS fix, metres (GPS_RAW_INT ``h_acc``); ``None``
        when the vehicle does not report it.
    gps_fix : int or None
        The GPS fix type (MAVLink GPS_FIX_TYPE: 0 no GPS, 1 no fix, 2 2-D, 3 3-D, 4 DGPS,
        5 RTK float, 6 RTK fixed); ``None`` until the vehicle reports one.
    position_ok : bool
        Whether the vehicle's local position estimate is valid and fresh (< 1 s old).
    yaw_enu : float or None
        Heading, radians counter-clockwise from East.
    mode : str
        Flight mode, lower case: ``"hold"``, ``"offboard"``, ``"takeoff"``, ``"land"``,
        ``"return_to_launch"``, ``"mission"``, ...
    armed, in_air : bool
    battery : float or None
        Remaining charge, fraction 0..1.
    tether_length : float or None
        Taut tether length in metres, when the vehicle reports it (``TETH_LEN``).
    tether_contacts : int or None
        Tether contact points (``TETH_CP``).
    tether_at_limit : bool
        The vehicle reports the tether at its maximum length (``TETH_LIM``).
    link_alive : bool
        Telemetry arrived within the link timeout.
    """

    time: float = 0.0
    position_enu: tuple[float, float, float] | None = None
    velocity_enu: tuple[float, float, float] | None = None
    position_ned: tuple[float, float, float] | None = None
    global_position: tuple[float, float, float] | None = None
    gps_ok: bool = False
    gps_uncertainty: float | None = None
    gps_fix: int | None = None
    position_ok: bool = False
    yaw_enu: float | None = None
    mode: str = "unknown"
    armed: bool = False
    in_air: bool = False
    battery: float | None = None
    tether_length: float | None = None
    tether_contacts: int | None = None
    tether_at_limit: bool = False
    link_alive: bool = False


@dataclass(frozen=True)
class Readiness:
    """What the vehicle's health report says (MAVSDK ``Health``)."""

    armable: bool
    local_position_ok: bool
    home_position_ok: bool

    @property
    def ready(self) -> bool:
        return self.armable and self.local_position_ok

    def problems(self) -> list[str]:
        out = []
        if not self.armable:
            out.append("pre-arm checks failing")
        if not self.local_position_ok:
            out.append("no valid local position")
        return out


@dataclass(frozen=True)
class VehicleEvent:
    """Base of the events :meth:`VehicleLink.events` yields; ``time`` is monotonic s."""

    time: float
    text: str


@dataclass(frozen=True)
class Progress(VehicleEvent):
    """Waypoint ``index`` (1-based) of ``total`` reached, at ``position_enu``."""

    index: int = 0
    total: int = 0
    position_enu: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class LinkDown(VehicleEvent):
    """Telemetry has been silent for ``silence`` seconds."""

    silence: float = 0.0


@dataclass(frozen=True)
class LinkUp(VehicleEvent):
    """Telemetry is arriving again (or for the first time)."""


@dataclass(frozen=True)
class StatusMessage(VehicleEvent):
    """A STATUSTEXT from the vehicle; ``severity`` is MAVSDK's name (``"CRITICAL"``...)."""

    severity: str = "INFO"


@dataclass(frozen=True)
class ModeChange(VehicleEvent):
    """The vehicle's flight mode changed to ``mode``."""

    mode: str = ""


@dataclass(frozen=True)
class FlightResult:
    """What :meth:`VehicleLink.fly` did: waypoints reached of the total, the map ENU
    points reached in order, and the wall time taken (s)."""

    reached: int
    total: int
    path_enu: tuple[tuple[float, float, float], ...]
    duration: float


def _mode_name(mode) -> str:
    name = getattr(mode, "name", str(mode))
    return name.lower()


def _flight_path(path_enu, speed: float, acceptance_radius: float, acceleration: float) -> np.ndarray:
    path = np.asarray(path_enu, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 3 or len(path) == 0 or not np.all(np.isfinite(path)):
        raise ValueError(f"path must be a non-empty (n, 3) array of finite map ENU points, got {path.shape}")
    if speed <= 0 or acceptance_radius <= 0 or acceleration <= 0:
        raise ValueError("speed, acceptance_radius and acceleration must be > 0")
    return path


class _Aim:
    """Where the vehicle points during a flight: at ``poi`` (NED) when there is one,
    else the last yaw sent (degrees)."""

    def __init__(self, poi, yaw: float):
        self.poi = poi
        self.last = yaw

    def yaw_at(self, p: np.ndarray) -> float:
        self.last = yaw_towards(self.poi, p, self.last)
        return self.last


_NATIVE_POOL = None


def _native_pool():
    """The threads MAVSDK's blocking calls run on (see :meth:`VehicleLink._add_connection`
    and :class:`_Tracked`): enough for a command waiting for its acknowledgement beside the
    20 Hz setpoints."""
    global _NATIVE_POOL
    if _NATIVE_POOL is None:
        import concurrent.futures

        _NATIVE_POOL = concurrent.futures.ThreadPoolExecutor(8, thread_name_prefix="mavsdk-native")
    return _NATIVE_POOL


class _Tracked:
    """A MAVSDK asyncio plugin whose blocking calls run on the link's native threads, each
    remembered until it returns. MAVSDK's own wrappers hand them to the loop's executor,
    where a call goes on after the task awaiting it is cancelled (a take-off waits up to
    seconds for its acknowledgement): destroying the plugin then is a use after free, a
    segmentation fault seen when a service stopped during a take-off. :meth:`VehicleLink.close`
    waits for these calls first. Subscriptions (``subscribe_*``) pass through untouched."""

    def __init__(self, plugin, calls: list):
        self._async = plugin
        self._plugin = plugin._plugin
        self._calls = calls

    def __getattr__(self, name):
        attr = getattr(self._async, name)
        if name.startswith("subscribe_") or not asyncio.iscoroutinefunction(attr):
            return attr
        blocking = getattr(self._plugin, name)

        async def call(*args, **kwargs):
            future = _native_pool().submit(blocking, *args, **kwargs)
            self._calls.append(future)
            future.add_done_callback(lambda f: self._calls.remove(f) if f in self._calls else None)
            return await asyncio.wrap_future(future)

        return call


class VehicleLink:
    """One vehicle over MAVSDK.

    Parameters
    ----------
    home_enu : tuple of float or None
        Map ENU position (metres) of the vehicle's local NED origin (its home): the
        map-origin-to-home offset. See :func:`vehicle.frames.scene_home_enu`. ``None``:
        not known yet; the link connects and reports the vehicle's own (local and
        global) positions, but nothing in the map frame until :meth:`place`, and refuses
        to fly (``NotReady``).
    link_timeout : float
        Telemetry silence (s) after which the link counts as lost. Must stay below 2.
    command_timeout : float
        Longest wait (s) for a command's effect (take-off reached, landed, ...), on top
        of the time the motion itself needs.
    on_event : callable, optional
        Called with every :class:`VehicleEvent` (also available from :meth:`events`).
    mavsdk_log : bool
        Let MAVSDK print its own log lines (off: they go to the ``vehicle.link`` logger
        at debug level).
    signing_key : bytes, optional
        32-byte MAVLink 2 signing key: everything MAVSDK sends is signed on the way out,
        and only packets signed with this key reach it (:class:`vehicle.signing.SigningRelay`).
    """

    def __init__(
        self,
        *,
        home_enu=(0.0, 0.0, 0.0),
        link_timeout: float = 1.0,
        command_timeout: float = 15.0,
        on_event: Callable[[VehicleEvent], None] | None = None,
        mavsdk_log: bool = False,
        signing_key: bytes | None = None,
    ):
        if not 0 < link_timeout < 2:
            raise ValueError(f"link_timeout must be in (0, 2) s, got {link_timeout!r}")
        self.frame: LocalFrame | None = None if home_enu is None else LocalFrame(tuple(float(v) for v in home_enu))
        self.link_timeout = float(link_timeout)
        self.command_timeout = float(command_timeout)
        self._on_event = on_event
        self._mavsdk_log = mavsdk_log
        self._signing_key = signing_key
        self._relay = None
        self._native_calls: list = []  # threading.Events of MAVSDK calls running on a thread
        self._heard: set[str] = set()  # the Telemetry fields reported at least once
        self._sdk = None
        self._system = None
        self._tasks: list[asyncio.Task] = []
        self._subscribers: list[asyncio.Queue] = []
        self._telemetry_waiters: list[asyncio.Queue] = []
        self._t = Telemetry()
        self._last_rx = 0.0
        self._last_position_rx = 0.0
        self._alive = False
        self._mode_confirmed_at: dict[str, float] = {}
        self._health = Readiness(False, False, False)
        self._status: deque[tuple[float, str, str]] = deque(maxlen=50)
        self._collisions: list[str] = []
        self._flown: list[tuple[float, float, float]] = []
        self._home_geo: GeoOrigin | None = None
        self._yaw_ned_deg = 0.0
        self.url: str | None = None

    # -- life cycle -------------------------------------------------------------------
    async def __aenter__(self) -> VehicleLink:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def connect(self, url: str, timeout: float = 10.0) -> None:
        """Open ``url`` and wait up to ``timeout`` seconds for an autopilot.

        Raises
        ------
        UrlError
            The URL is malformed or uses an unknown scheme.
        ConnectError
            MAVSDK cannot open it (port in use, bad address) or no vehicle answers.
        """
        from mavsdk import log_subscribe
        from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError

        check_url(url)
        if not self._mavsdk_log:
            log_subscribe(self._mavsdk_log_line)
        self.url = url
        self._sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            await self._connect(url, timeout, MavsdkConnectionError)
        except BaseException:
            # Whatever ends the attempt (no vehicle, a bad port, or the caller cancelling us
            # while it shuts down), release MAVSDK here and now. Left to the garbage
            # collector, Mavsdk.__del__ destroys it on whatever thread collects it, and the
            # C++ side aborts the process.
            await self.close()
            raise

    async def _connect(self, url: str, timeout: float, connection_error) -> None:
        if self._signing_key is not None:
            await self._connect_signed(url, connection_error)
        else:
            try:
                await self._add_connection(url)
            except connection_error as e:
                raise ConnectError("connect", f"MAVSDK cannot open {url}: {e}") from None
        system = await self._sdk.first_autopilot(timeout_s=timeout)
        if system is None:
            raise ConnectError("connect", f"no vehicle answered on {url} within {timeout:g} s")
        self._system = system
        self._make_plugins(system)
        self._last_rx = time.monotonic()
        self._start_streams()
        # MAVSDK asks for EXTENDED_SYS_STATE at 1 Hz; take-off and landing need the
        # landed state sooner (best effort: a vehicle may refuse)
        for set_rate in (self._telemetry.set_rate_in_air, self._telemetry.set_rate_landed_state):
            with contextlib.suppress(Exception):
                await asyncio.wait_for(set_rate(5.0), 1.0)
        # first telemetry, so that a snapshot is meaningful when connect returns
        deadline = time.monotonic() + min(timeout, 5.0)
        while self._t.position_ned is None and time.monotonic() < deadline:
            await asyncio.sleep(0.05)

    async def _add_connection(self, url: str):
        """MAVSDK's ``add_any_connection``, on a thread as its asyncio wrapper does, but
        tracked: when the caller is cancelled a call already running goes on to its end
        on that thread, and :meth:`close` must not destroy MAVSDK under it (a use after
        free: a segmentation fault seen when a service stopped while connecting)."""
        from mavsdk.asyncio import MavsdkConnectionError
        from mavsdk.asyncio.enums import ForwardingOption

        call = _native_pool().submit(self._sdk._mavsdk.add_any_connection_with_handle_and_forwarding, url,
                                     ForwardingOption.OFF)
        self._native_calls.append(call)
        try:
            return await asyncio.wrap_future(call)  # cancelled: a call not yet started never starts
        except Exception as e:  # as the asyncio wrapper does: one exception type for every failure
            raise MavsdkConnectionError(str(e)) from e

    async def _connect_signed(self, url: str, connection_error) -> None:
        """MAVSDK on a ``raw://`` connection, its bytes signed and checked by a relay on
        the real one (MAVSDK itself cannot sign)."""
        from .signing import SigningRelay

        try:
            await self._add_connection("raw://")
        except connection_error as e:
            raise ConnectError("connect", f"MAVSDK cannot open its raw connection: {e}") from None
        relay = SigningRelay(self._sdk._mavsdk, url, self._signing_key)
        try:
            self._relay = relay.start()
        except OSError as e:
            relay.close()
            raise ConnectError("connect", f"cannot open {url}: {e}") from None

    @property
    def health_known(self) -> bool:
        """Whether a health report (readiness, GPS validity) has arrived since connecting."""
        return "health" in self._heard

    @property
    def connected(self) -> bool:
        """Whether :meth:`connect` found a vehicle (and :meth:`close` was not called)."""
        return self._system is not None

    async def wait_state(self, timeout: float = 5.0) -> Telemetry:
        """Wait until the vehicle has reported whether it is armed, in the air and its mode
        (``connect`` waits for a position only; a default ``in_air`` of False is not
        "on the ground"); return the snapshot.

        Raises
        ------
        NotReady
            Not all three reported within ``timeout`` s.
        """
        needed = {"armed", "in_air", "mode"}
        deadline = time.monotonic() + timeout
        while not needed <= self._heard:
            if time.monotonic() > deadline:
                missing = ", ".join(sorted(needed - self._heard))
                raise NotReady("vehicle state", f"not reported within {timeout:g} s: {missing}")
            await asyncio.sleep(0.05)
        return self._t

    async def wait_until(self, step: str, condition: Callable[[], bool], timeout: float, what: str) -> None:
        """Wait up to ``timeout`` s for ``condition()``.

        Raises
        ------
        CommandTimeout
            Not ``what`` in time (the vehicle's mode, arming and recent messages quoted).
        LinkLost
            The link went down while waiting.
        """
        await self._wait_for(step, condition, timeout, what)

    def _make_plugins(self, system) -> None:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        calls = self._native_calls
        self._action = _Tracked(ActionAsync(system), calls)
        self._offboard = _Tracked(OffboardAsync(system), calls)
        self._telemetry = _Tracked(TelemetryAsync(system), calls)
        self._mission = _Tracked(MissionRawAsync(system), calls)
        self._direct = _Tracked(MavlinkDirectAsync(system), calls)

    @staticmethod
    def _mavsdk_log_line(level, message, file, line) -> bool:
        log.debug("mavsdk %s: %s", getattr(level, "name", level), message)
        return True

    async def close(self) -> None:
        """Stop the streams and release MAVSDK; idempotent. Never raises."""
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(BaseException):
                await t
        self._tasks.clear()
        if self._sdk is not None:
            # a command still waiting on its thread (a take-off's acknowledgement, a few seconds
            # at most) returns first: destroying the plugin under it would crash the process
            for call in list(self._native_calls):
                with contextlib.suppress(BaseException):
                    call.result(timeout=10.0)
            for name in ("_action", "_offboard", "_telemetry", "_mission", "_direct"):
                plugin = self.__dict__.pop(name, None)
                if plugin is not None:
                    with contextlib.suppress(Exception):
                        plugin._plugin.destroy()
            if self._relay is not None:
                self._relay.close()
                self._relay = None
            # a connection call cancelled while on its thread finishes first (it binds a
            # socket: milliseconds); blocking here, not awaiting, so that no second
            # cancellation can skip the destroy below
            for call in self._native_calls:
                with contextlib.suppress(BaseException):
                    call.result(timeout=10.0)
            self._native_calls.clear()
            with contextlib.suppress(Exception):
                self._sdk.destroy()
            self._sdk = None
        self._system = None
        self._alive = False

    # -- telemetry ----------------------------------------------------------------------
    @property
    def telemetry(self) -> Telemetry:
        """The latest snapshot."""
        return self._t

    @property
    def link_alive(self) -> bool:
        return self._alive

    @property
    def flown_path(self) -> list[tuple[float, float, float]]:
        """Map ENU points reached by :meth:`fly` since connecting, in order."""
        return list(self._flown)

    @property
    def collisions_reported(self) -> list[str]:
        """Collision messages the vehicle sent (STATUSTEXT starting with "Collision")."""
        return list(self._collisions)

    async def telemetry_stream(self) -> AsyncIterator[Telemetry]:
        """Yield a snapshot each time one changes (position arrives at about 10 Hz); a
        slow consumer gets the latest, never a backlog."""
        q: asyncio.Queue = asyncio.Queue(maxsize=1)
        self._telemetry_waiters.append(q)
        try:
            while True:
                yield await q.get()
        finally:
            self._telemetry_waiters.remove(q)

    async def events(self) -> AsyncIterator[VehicleEvent]:
        """Yield every :class:`VehicleEvent` from now on."""
        q: asyncio.Queue = asyncio.Queue()
        self._subscribers.append(q)
        try:
            while True:
                yield await q.get()
        finally:
            self._subscribers.remove(q)

    def _emit(self, event: VehicleEvent) -> None:
        for q in self._subscribers:
            q.put_nowait(event)
        if self._on_event is not None:
            try:
                self._on_event(event)
            except Exception:  # a broken observer must not stop the flight
                log.exception("event callback failed")

    def _update(self, **changes) -> None:
        self._heard.update(changes)
        self._t = replace(self._t, time=time.monotonic(), **changes)
        for q in self._telemetry_waiters:
            if q.full():
                q.get_nowait()
            q.put_nowait(self._t)

    def _start_streams(self) -> None:
        tel = self._telemetry
        streams = [
            (tel.subscribe_position_velocity_ned, self._on_position_velocity),
            (tel.subscribe_attitude_euler, self._on_attitude),
            (tel.subscribe_flight_mode, self._on_flight_mode),
            (tel.subscribe_armed, lambda v: self._update(armed=bool(v))),
            (tel.subscribe_in_air, lambda v: self._update(in_air=bool(v))),
            (tel.subscribe_battery, self._on_battery),
            (tel.subscribe_health, self._on_health),
            (tel.subscribe_status_text, self._on_status_text),
            (tel.subscribe_home, self._on_home),
            (tel.subscribe_position, self._on_global_position),
            (tel.subscribe_raw_gps, self._on_raw_gps),
            (tel.subscribe_gps_info, lambda g: self._update(gps_fix=int(g.fix_type))),
            (lambda: self._direct.subscribe_message("NAMED_VALUE_FLOAT"), self._on_named_value),
        ]
        for subscribe, handler in streams:
            self._tasks.append(asyncio.create_task(self._pump(subscribe, handler)))
        self._tasks.append(asyncio.create_task(self._watchdog()))

    async def _pump(self, subscribe, handler) -> None:
        async for value in subscribe():
            self._last_rx = time.monotonic()
            try:
                handler(value)
            except Exception:
                log.exception("telemetry handler failed")

    async def _watchdog(self) -> None:
        while True:
            self._poll_link()
            await asyncio.sleep(0.05)

    def _poll_link(self) -> bool:
        """Update the link state from the telemetry silence (the one place that decides
        and reports link loss); return whether the link is alive."""
        now = time.monotonic()
        silence = now - self._last_rx
        if self._alive and silence > self.link_timeout:
            self._alive = False
            self._update(link_alive=False)
            self._emit(LinkDown(now, f"no telemetry for {silence:.1f} s: link lost", silence=silence))
        elif not self._alive and silence <= self.link_timeout:
            self._alive = True
            self._update(link_alive=True)
            self._emit(LinkUp(now, "telemetry arriving: link up"))
        if self._t.position_ok and now - self._last_position_rx > 1.0:
            self._update(position_ok=False)
        return self._alive

    def _on_position_velocity(self, pv) -> None:
        p = np.array([pv.position.north_m, pv.position.east_m, pv.position.down_m])
        v = np.array([pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s])
        if not np.all(np.isfinite(p)):
            return
        self._last_position_rx = time.monotonic()
        venu = np.array([v[1], v[0], -v[2]])
        ned = tuple(float(c) for c in p)
        self._update(
            position_ned=ned,
            position_enu=self._enu(ned),
            velocity_enu=tuple(float(c) for c in venu),
            position_ok=self._health.local_position_ok,
        )

    def _enu(self, ned) -> tuple[float, float, float] | None:
        if ned is None or self.frame is None:
            return None
        return tuple(float(c) for c in self.frame.to_enu(np.asarray(ned, dtype=np.float64)))

    def place(self, home_enu) -> None:
        """Place the vehicle's local frame in the map: its origin (the vehicle's home) is
        at ``home_enu`` (map ENU metres); ``None`` takes the placement back. Positions in
        the map frame are reported from now on (the last one at once)."""
        self.frame = None if home_enu is None else LocalFrame(tuple(float(v) for v in home_enu))
        self._update(position_enu=self._enu(self._t.position_ned))

    def _placed(self, step: str) -> LocalFrame:
        """The frame, for a step that needs map positions.

        Raises
        ------
        NotReady
            The link's frame is not placed in the map (:meth:`place`).
        """
        if self.frame is None:
            raise NotReady(step, "the vehicle's home is not placed in the map")
        return self.frame

    def _on_global_position(self, pos) -> None:
        values = (pos.latitude_deg, pos.longitude_deg, pos.absolute_altitude_m)
        if all(math.isfinite(v) for v in values):
            self._update(global_position=tuple(float(v) for v in values))

    def _on_raw_gps(self, raw) -> None:
        h = raw.horizontal_uncertainty_m
        self._update(gps_uncertainty=float(h) if math.isfinite(h) and h > 0 else None)

    def _on_attitude(self, e) -> None:
        if math.isfinite(e.yaw_deg):
            self._yaw_ned_deg = float(e.yaw_deg)
            self._update(yaw_enu=(math.pi / 2 - math.radians(e.yaw_deg) + math.pi) % (2 * math.pi) - math.pi)

    def _on_flight_mode(self, mode) -> None:
        name = _mode_name(mode)
        if name != self._t.mode:
            self._update(mode=name)
            self._emit(ModeChange(time.monotonic(), f"mode {name}", mode=name))
        self._mode_confirmed_at[name] = time.monotonic()

    def _on_battery(self, b) -> None:
        r = b.remaining_percent
        if math.isfinite(r):
            self._update(battery=r / 100.0)  # MAVSDK 4 reports 0..100 (1 % is 1.0, not full)

    def _on_health(self, h) -> None:
        self._heard.add("health")
        self._health = Readiness(bool(h.is_armable), bool(h.is_local_position_ok), bool(h.is_home_position_ok))
        if bool(h.is_global_position_ok) != self._t.gps_ok:
            self._update(gps_ok=bool(h.is_global_position_ok))
        if not h.is_local_position_ok and self._t.position_ok:
            self._update(position_ok=False)

    def _on_status_text(self, s) -> None:
        now = time.monotonic()
        severity = getattr(s.type, "name", str(s.type))
        self._status.append((now, severity, s.text))
        if s.text.startswith("Collision"):
            self._collisions.append(s.text)
        self._emit(StatusMessage(now, s.text, severity=severity))

    def _on_home(self, h) -> None:
        if math.isfinite(h.latitude_deg) and math.isfinite(h.longitude_deg):
            self._home_geo = GeoOrigin(h.latitude_deg, h.longitude_deg, h.absolute_altitude_m)

    def _on_named_value(self, message) -> None:
        fields = json.loads(message.fields_json)
        name = str(fields.get("name", "")).rstrip("\x00")
        value = float(fields.get("value", math.nan))
        if name == "TETH_LEN":
            self._update(tether_length=value)
        elif name == "TETH_CP":
            self._update(tether_contacts=int(value))
        elif name == "TETH_LIM":
            self._update(tether_at_limit=value > 0.5)

    # -- readiness ----------------------------------------------------------------------
    async def readiness(self) -> Readiness:
        """The latest health report."""
        return self._health

    async def wait_ready(self, timeout: float = 10.0) -> Readiness:
        """Wait until the vehicle is armable and has a local position.

        Raises
        ------
        NotReady
            After ``timeout`` seconds, naming the checks still failing.
        LinkLost
            When the link is down.
        """
        self._require_link("wait for readiness")
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._health.ready and self._t.position_ned is not None:
                return self._health
            await asyncio.sleep(0.05)
        reasons = self._health.problems() or ["no position received"]
        recent = self._recent_status(10.0)
        raise NotReady("wait for readiness", f"after {timeout:g} s: {', '.join(reasons)}" + recent)

    # -- commands -----------------------------------------------------------------------
    def _link_ok(self) -> bool:
        return self._poll_link()

    def _require_link(self, step: str) -> None:
        if self._system is None:
            raise ConnectError(step, "not connected (call connect first)")
        if not self._poll_link():
            raise LinkLost(step, f"no telemetry for {time.monotonic() - self._last_rx:.1f} s")

    def _recent_status(self, seconds: float = 1.5) -> str:
        now = time.monotonic()
        texts = [t for when, sev, t in self._status if now - when <= seconds and sev != "INFO"]
        return f" (vehicle says: {'; '.join(texts[-3:])})" if texts else ""

    async def _call(self, step: str, request, retries: int = 2, done: Callable[[], bool] | None = None) -> None:
        """Run a MAVSDK request (``request()`` makes the coroutine); turn its failure into
        our error naming ``step``.

        MAVSDK resends an unacknowledged command a few times, then gives up with TIMEOUT
        although the vehicle may have obeyed; on a lossy link that happens. Our commands
        are idempotent, so a timeout is retried ``retries`` more times, and ``done()``
        (when given) says whether the effect is already visible, which counts as success.
        """
        from mavsdk.exceptions import MavsdkError

        for attempt in range(retries + 1):
            try:
                await request()
                return
            except MavsdkError as e:
                result = getattr(getattr(e, "result", None), "name", "UNKNOWN")
                if result == "TIMEOUT" and done is not None and done():
                    return
                if result != "TIMEOUT" or attempt == retries or not self._poll_link():
                    await self._raise_for(step, result)
                log.info("%s: no acknowledgement, retrying (%d of %d)", step, attempt + 1, retries)

    async def _raise_for(self, step: str, result: str) -> None:
        """Raise the error for a failed MAVSDK request with result ``result``."""
        await asyncio.sleep(0.15)  # the STATUSTEXT explaining a refusal trails the ACK
        recent = self._recent_status()
        if result in ("TIMEOUT",):
            raise CommandTimeout(step, "the vehicle did not acknowledge the command (timeout)" + recent)
        if result.startswith("COMMAND_DENIED") or result in ("DENIED", "NO_SETPOINT_SET"):
            why = {
                "COMMAND_DENIED_NOT_LANDED": "the vehicle is not landed",
                "NO_SETPOINT_SET": "no setpoint was set before starting offboard",
            }.get(result, "")
            raise CommandDenied(step, "denied by the vehicle" + (f": {why}" if why else "") + recent)
        if result == "UNSUPPORTED":
            raise CommandUnsupported(step, "the vehicle does not support this command" + recent)
        if result in ("NO_SYSTEM", "CONNECTION_ERROR"):
            raise LinkLost(step, f"no connection to the vehicle ({result})")
        raise VehicleError(step, f"failed: {result}" + recent)

    async def _wait_for(self, step: str, condition: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            if not self._poll_link():
                raise LinkLost(step, f"link lost while waiting until {what}")
            if time.monotonic() > deadline:
                t = self._t
                raise CommandTimeout(
                    step,
                    f"not {what} after {timeout:g} s (mode {t.mode}, armed {t.armed}, "
                    f"in air {t.in_air})" + self._recent_status(timeout),
                )
            await asyncio.sleep(0.05)

    async def arm(self) -> None:
        """Arm the motors.

        Raises
        ------
        CommandDenied
            Pre-arm checks failed (the vehicle's reason is quoted).
        CommandTimeout, LinkLost
        """
        self._require_link("arm")
        await self._call("arm", self._action.arm, done=lambda: self._t.armed)
        await self._wait_for("arm", lambda: self._t.armed, 4.0, "armed")

    async def disarm(self) -> None:
        """Disarm (no-op when already disarmed). Refused by the vehicle in the air."""
        self._require_link("disarm")
        if not self._t.armed:
            return
        await self._call("disarm", self._action.disarm, done=lambda: not self._t.armed)
        await self._wait_for("disarm", lambda: not self._t.armed, 4.0, "disarmed")

    async def takeoff(self, altitude: float, timeout: float | None = None) -> None:
        """Take off to ``altitude`` metres above home and wait until there (within
        0.15 m) and hovering (climb rate below 0.2 m/s).

        Raises
        ------
        CommandDenied, CommandTimeout, LinkLost, FlightAborted
        """
        step = f"takeoff to {altitude:g} m"
        if not (math.isfinite(altitude) and altitude > 0):
            raise ValueError(f"takeoff altitude must be > 0 m, got {altitude!r}")
        self._require_link(step)
        if not self._t.armed:
            raise NotReady(step, "the vehicle is not armed")
        await self._call(step, lambda: self._action.set_takeoff_altitude(float(altitude)))
        await self._call(step, self._action.takeoff)

        def reached() -> bool:
            p = self._t.position_ned  # the altitude is above home, the local origin
            if not self._t.armed:
                raise FlightAborted(step, "the vehicle disarmed during takeoff" + self._recent_status(5))
            v = self._t.velocity_enu
            climbing = v is not None and abs(v[2]) > 0.2
            return p is not None and abs(-p[2] - altitude) < 0.15 and self._t.in_air and not climbing

        await self._wait_for(step, reached, timeout or self.command_timeout + altitude * 3, "at altitude")

    async def hold(self, duration: float = 0.0) -> None:
        """Switch to hold (position hold) and, if ``duration`` > 0, stay there that many
        seconds while watching the link and the mode.

        Raises
        ------
        CommandDenied, CommandTimeout, LinkLost
        FlightAborted
            The vehicle left hold (or disarmed) during ``duration``.
        """
        step = "hold"
        self._require_link(step)
        await self._call(step, self._action.hold)
        if duration <= 0:
            return
        t0 = time.monotonic()
        await self._wait_for(step, lambda: self._mode_is("hold", since=t0 - 1.0), 3.0, "in hold mode")
        end = t0 + duration
        while time.monotonic() < end:
            if not self._alive:
                raise LinkLost(f"hold for {duration:g} s", "link lost while holding")
            if self._t.mode != "hold" or not self._t.armed:
                raise FlightAborted(
                    f"hold for {duration:g} s",
                    f"the vehicle left hold for {self._t.mode}" + self._recent_status(3),
                )
            await asyncio.sleep(0.05)

    def _mode_is(self, name: str, since: float) -> bool:
        return self._t.mode == name and self._mode_confirmed_at.get(name, 0.0) >= since

    async def land(self, wait: bool = True, timeout: float | None = None) -> None:
        """Land where the vehicle is; with ``wait``, until it is on the ground (and
        disarmed, which PX4 does by itself shortly after touching down)."""
        step = "land"
        self._require_link(step)
        try:
            await self._call(step, self._action.land, done=lambda: self._t.mode == "land")
        except CommandDenied:
            if not (self._t.armed and self._t.in_air):
                return  # already down: a resent land arrived after touchdown and disarm
            raise
        if not wait:
            return
        p = self._t.position_ned
        height = -p[2] if p is not None else 5.0
        await self._wait_for(step, lambda: not self._t.in_air, timeout or self.command_timeout + 3 * height, "landed")

    async def return_to_launch(self) -> None:
        """The autopilot's own return (straight home, then land)."""
        await self._call("return to launch", self._action.return_to_launch)

    # -- flying a path --------------------------------------------------------------------
    async def fly(
        self,
        path_enu,
        *,
        poi_enu=None,
        speed: float = 0.5,
        acceptance_radius: float = 0.1,
        acceleration: float = 0.5,
        stall_timeout: float = 10.0,
        record: bool = True,
        label: str = "fly",
    ) -> FlightResult:
        """Fly through ``path_enu`` (``(n, 3)`` map ENU metres) in offboard mode.

        A setpoint moves along the path at up to ``speed`` m/s, slowing down with
        ``acceleration`` m/s^2 to stop at every turn, so the vehicle follows the
        straight segments between waypoints instead of cutting corners; it waits at a
        turn until the vehicle is within ``acceptance_radius`` metres. Position and
        velocity feed-forward are streamed at 20 Hz, yaw pointed at ``poi_enu`` (else
        kept). A :class:`Progress` event is emitted per waypoint reached.

        On return the vehicle is in offboard, holding the last point. If the flight
        ends early for any reason the setpoint is first frozen at the vehicle's
        position and hold is commanded when the link allows, so the vehicle is never
        left flying on a stale setpoint.

        Raises
        ------
        NotReady
            The vehicle is not armed and in the air.
        LinkLost
            Telemetry stopped (the vehicle holds by its offboard timeout).
        Collision
            The vehicle reported entering a blocked cell.
        FlightAborted
            The vehicle left offboard (failsafe, low battery, position loss).
        CommandDenied, CommandTimeout
            Offboard could not start, or no progress for ``stall_timeout`` s.
        """
        from mavsdk.plugins.offboard import PositionNedYaw

        path = _flight_path(path_enu, speed, acceptance_radius, acceleration)
        step = label
        self._require_airborne(step)
        frame = self._placed(step)
        t = self._t
        here = np.asarray(t.position_ned, dtype=np.float64)
        route = np.vstack([here, frame.to_ned(path)])  # route[k + 1] is waypoint k
        follower = Follower(route, speed=speed, acceleration=acceleration, acceptance_radius=acceptance_radius)
        aim = _Aim(None if poi_enu is None else frame.to_ned(np.asarray(poi_enu, dtype=np.float64)),
                   self._yaw_ned_deg)  # fmt: skip
        collisions_before = len(self._collisions)
        tether_free = not t.tether_at_limit  # a limit counts once the tether was free
        start = time.monotonic()
        finished = False
        try:
            started = await self._start_offboard(step, aim, follower.carrot)
            await self._follow(
                step, follower, aim, path,
                start=start, started=started, stall_timeout=stall_timeout, record=record,
                collisions_before=collisions_before, tether_free=tether_free,
            )  # fmt: skip
            await self._setpoint(step, aim, route[-1], np.zeros(3))
            finished = True
            reached = follower.reached
            return FlightResult(
                reached, len(path), tuple(tuple(float(c) for c in p) for p in path[:reached]), time.monotonic() - start
            )
        except BaseException as e:
            if not finished:
                await self._freeze(step, PositionNedYaw, aim.last, e)
            raise

    def _require_airborne(self, step: str) -> None:
        self._require_link(step)
        t = self._t
        if not (t.armed and t.in_air):
            raise NotReady(step, "the vehicle must be armed and in the air (take off first)")
        if t.position_ned is None or not self._health.local_position_ok:
            raise NotReady(step, "no valid local position")

    async def _setpoint(self, step: str, aim: _Aim, p: np.ndarray, v: np.ndarray) -> None:
        """Send one offboard setpoint: position ``p`` and velocity ``v`` (NED), yaw aimed."""
        from mavsdk.plugins.offboard import PositionNedYaw, VelocityNedYaw

        yaw = aim.yaw_at(p)
        await self._call(
            step,
            lambda: self._offboard.set_position_velocity_ned(
                PositionNedYaw(float(p[0]), float(p[1]), float(p[2]), yaw),
                VelocityNedYaw(float(v[0]), float(v[1]), float(v[2]), yaw),
            ),
        )

    async def _start_offboard(self, step: str, aim: _Aim, hold_at: np.ndarray) -> float:
        """Switch to offboard holding at ``hold_at``; return the wall time it started."""
        # PX4 switches to offboard only while setpoints are streaming, and a lossy link
        # can eat a lone one ("no offboard setpoints"): stream a few first, and on a
        # denial stream again and retry twice before giving up.
        for attempt in range(3):
            for _ in range(5):
                await self._setpoint(step, aim, hold_at, np.zeros(3))
                await asyncio.sleep(0.05)
            try:
                await self._call(f"{step}: start offboard", self._offboard.start)
                break
            except CommandDenied:
                if attempt == 2:
                    raise
        return time.monotonic()

    async def _follow(
        self, step: str, follower: Follower, aim: _Aim, path, *,
        start, started, stall_timeout, record, collisions_before, tether_free,
    ) -> None:  # fmt: skip
        """Stream the follower's setpoints at 20 Hz until every waypoint is reached and
        the vehicle has stopped; emit a :class:`Progress` per waypoint. ``start`` is
        when the flight began (the stall timeout counts from it), ``started`` when
        offboard did; ``collisions_before`` the collisions reported before it."""
        n = follower.total
        last_tick, last_progress = started, start
        while True:
            await asyncio.sleep(0.05)
            now = time.monotonic()
            dt = min(now - last_tick, 0.2)
            last_tick = now
            self._check_flight(step, follower.reached, n, started, collisions_before)
            tether_free = self._check_tether(step, follower.reached, n, tether_free)
            vehicle = np.asarray(self._t.position_ned, dtype=np.float64)
            for k in follower.reached_since(vehicle):
                enu = tuple(float(c) for c in path[k - 1])
                if record:
                    self._flown.append(enu)
                self._emit(Progress(now, f"waypoint {k} of {n} reached", index=k, total=n, position_enu=enu))
                last_progress = now
            if follower.reached == n and float(np.linalg.norm(self._t.velocity_enu or (0, 0, 0))) < 0.1:
                return
            if now - last_progress > stall_timeout:
                raise CommandTimeout(
                    step, f"no waypoint reached for {stall_timeout:g} s (at waypoint {follower.reached} of {n})"
                )
            p, v = follower.advance(dt, vehicle)
            await self._setpoint(step, aim, p, v)

    def _check_tether(self, step: str, reached: int, n: int, tether_free: bool) -> bool:
        """Raise :class:`TetherLimit` when the tether came to its limit after it was
        free (a limit counts once the tether was free); return whether it is free now
        or was."""
        if not self._t.tether_at_limit:
            return True
        if tether_free:
            length = self._t.tether_length or math.nan
            raise TetherLimit(
                step,
                f"the tether is at its maximum length ({length:.2f} m) at waypoint {reached} of {n}; "
                "the vehicle stopped",
            )
        return False

    def _check_flight(self, step: str, reached: int, n: int, started: float, collisions_before: int) -> None:
        where = f" at waypoint {reached} of {n}"
        if len(self._collisions) > collisions_before:
            raise Collision(step, f"the vehicle reported a collision{where}: {self._collisions[-1]}")
        silence = time.monotonic() - self._last_rx
        if not self._poll_link():
            raise LinkLost(
                step,
                f"no telemetry for {silence:.1f} s{where}; the vehicle holds when its offboard setpoints time out",
            )
        t = self._t
        if not t.armed:
            raise FlightAborted(step, f"the vehicle disarmed{where}" + self._recent_status(3))
        confirmed = self._mode_is("offboard", since=started - 0.5)
        now = time.monotonic()
        if confirmed and t.mode != "offboard":
            raise FlightAborted(step, f"the vehicle left offboard for {t.mode}{where}" + self._recent_status(3))
        if not confirmed and now - started > 2.5:
            raise FlightAborted(
                step,
                f"the vehicle did not enter offboard (mode {t.mode}){where}" + self._recent_status(3),
            )
        # position silent while the rest of the telemetry arrives: the estimate is lost
        if now - self._last_position_rx > 1.5 * self.link_timeout:
            raise FlightAborted(step, f"the vehicle stopped reporting its position{where}" + self._recent_status(3))

    async def _freeze(self, step: str, PositionNedYaw, yaw: float, error: BaseException) -> None:
        """After an interrupted flight: stop at the vehicle's position, then hold
        (unless the vehicle is already landing after a collision)."""
        ned = self._t.position_ned
        if ned is not None:
            with contextlib.suppress(Exception):
                await self._offboard.set_position_ned(PositionNedYaw(float(ned[0]), float(ned[1]), float(ned[2]), yaw))
        if isinstance(error, Collision):
            self._emit(StatusMessage(time.monotonic(), f"{step} interrupted by a collision", "WARNING"))
        elif isinstance(error, LinkLost) or not self._link_ok():
            self._emit(
                StatusMessage(
                    time.monotonic(),
                    f"{step} interrupted: link lost, the vehicle holds by its offboard timeout",
                    "WARNING",
                )
            )
        elif self._t.armed and self._t.mode == "offboard":
            try:
                await asyncio.wait_for(self._action.hold(), 3.0)
                self._emit(StatusMessage(time.monotonic(), f"{step} interrupted: hold commanded", "WARNING"))
            except Exception as e:  # the caller is already handling the original failure
                self._emit(StatusMessage(time.monotonic(), f"{step} interrupted: hold failed ({e})", "ERROR"))
        else:
            self._emit(StatusMessage(time.monotonic(), f"{step} interrupted: vehicle in {self._t.mode}", "WARNING"))

    async def return_along_path(
        self,
        *,
        speed: float = 0.5,
        acceptance_radius: float = 0.1,
        acceleration: float = 0.5,
        fallback: bool = True,
    ) -> str:
        """Fly back along the points :meth:`fly` reached, in reverse, to the first one
        (a tethered vehicle must unwind its contact points; a straight line could snag
        the tether). Falls back to the autopilot's return when there is no flown path or
        the offboard return fails (``fallback``); collisions and link loss are raised,
        not hidden.

        Returns
        -------
        str
            ``"path"`` or ``"autopilot"``: which return was flown.
        """
        from .flight import Flight, FlightHooks  # the one way back (vehicle.flight imports nothing of this)

        link = self

        class _Warn(FlightHooks):
            def note(self, text: str) -> None:
                link._emit(StatusMessage(time.monotonic(), text, "WARNING"))

        flight = Flight(self, speed=speed, acceptance_radius=acceptance_radius, acceleration=acceleration,
                        hooks=_Warn())
        how = await flight.return_along(list(self._flown), fallback=fallback)
        if how == "path":
            self._flown.clear()
        return how

    # -- missions -------------------------------------------------------------------------
    async def _geo(self, step: str) -> GeoOrigin:
        deadline = time.monotonic() + 3.0
        while self._home_geo is None and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        if self._home_geo is None:
            raise NotReady(step, "the vehicle has not reported its home position")
        return self._home_geo

    async def upload_mission(self, path_enu, *, acceptance_radius: float = 0.15) -> int:
        """Upload ``path_enu`` (``(n, 3)`` map ENU metres) as NAV_WAYPOINT items in
        global coordinates relative to home. Returns the item count."""
        from mavsdk.plugins.mission_raw import MissionItem

        step = "upload mission"
        self._require_link(step)
        geo = await self._geo(step)
        items = []
        frame = self._placed(step)
        for k, p in enumerate(frame.to_ned(np.atleast_2d(np.asarray(path_enu, dtype=np.float64)))):
            lat, lon, alt = ned_to_geodetic(p, geo)
            items.append(
                MissionItem(
                    seq=k,
                    frame=6,
                    command=16,
                    current=int(k == 0),
                    autocontinue=1,
                    param1=0.0,
                    param2=float(acceptance_radius),
                    param3=0.0,
                    param4=math.nan,
                    x=int(round(lat * 1e7)),
                    y=int(round(lon * 1e7)),
                    z=float(alt - geo.altitude),
                    mission_type=0,
                )
            )
        await self._call(step, lambda: self._mission.upload_mission(items))
        return len(items)

    async def download_mission(self) -> np.ndarray:
        """The vehicle's mission as an ``(n, 3)`` map ENU array (positional items only)."""
        step = "download mission"
        self._require_link(step)
        frame = self._placed(step)
        geo = await self._geo(step)
        from mavsdk.exceptions import MavsdkError

        try:
            items = await self._mission.download_mission()
        except MavsdkError as e:
            name = getattr(getattr(e, "result", None), "name", "UNKNOWN")
            if name == "NO_MISSION_AVAILABLE":
                return np.zeros((0, 3))
            raise VehicleError(step, f"failed: {name}") from None
        out = []
        for it in items:
            if it.frame in (3, 6):
                ned = geodetic_to_ned(it.x / 1e7, it.y / 1e7, geo.altitude + it.z, geo)
            elif it.frame in (0, 5):
                ned = geodetic_to_ned(it.x / 1e7, it.y / 1e7, it.z, geo)
            else:
                continue
            out.append(frame.to_enu(ned))
        return np.array(out).reshape(-1, 3)

    async def mission_progress(self) -> tuple[int, int]:
        """``(current, total)``: mission items done (the one being flown) of the total."""
        from mavsdk.exceptions import MavsdkError

        try:
            p = await self._mission.mission_progress()
        except MavsdkError as e:
            raise VehicleError("mission progress", f"failed: {getattr(e.result, 'name', e)}") from None
        return int(p.current), int(p.total)

    async def start_mission(self) -> None:
        """Fly the uploaded mission (the vehicle must be armed)."""
        await self._call("start mission", self._mission.start_mission)
