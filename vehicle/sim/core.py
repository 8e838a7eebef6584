"""A simulated PX4-like tethered multicopter that speaks MAVLink 2 (pymavlink).

A ground station (MAVSDK, QGroundControl) sees a PX4 quadrotor: HEARTBEAT at 1 Hz with
PX4 custom modes, COMMAND_ACK for every command, AUTOPILOT_VERSION, the parameter and
mission protocols, and about 10 Hz of the telemetry MAVSDK needs. Behind the wire a
point-mass flies in a Vantage scene: entering a blocked cell is a collision (the
vehicle reports it, lands and disarms), and the tether from :mod:`planner.tether`
stops the vehicle at its maximum length.

Clocks: motion, battery and vehicle timers run on the simulated clock, ``speedup``
times faster than the wall clock. Everything the ground station times (heartbeat and
telemetry rates, the offboard setpoint timeout, link drops) runs on the wall clock,
and velocities on the wire are per wall second, so a sped-up vehicle simply looks
``speedup`` times as fast to the ground station.

Use :class:`SimVehicle` in a background thread (``with SimVehicle(...) as sim:``) or
run ``python -m vehicle.sim SCENE.json --url udpout://127.0.0.1:14540``; the
``vantage sim`` command adds bundled scenes.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import queue
import random
import select
import struct
import sys
import threading
import time
from dataclasses import dataclass, field

os.environ["MAVLINK20"] = "1"  # before pymavlink: start in MAVLink 2 (extension fields)

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav  # noqa: E402

from planner.scene import Scene  # noqa: E402
from planner.tether import TetherModel  # noqa: E402

from ..errors import UrlError  # noqa: E402
from ..frames import (  # noqa: E402
    GeoOrigin,
    geodetic_to_ned,
    ned_to_enu,
    ned_to_geodetic,
    scene_home_enu,
)

__all__ = [
    "PX4_MODES",
    "DEFAULT_PARAMS",
    "FAULTS",
    "Fault",
    "parse_fault",
    "Collision",
    "SimState",
    "SimVehicle",
    "pymavlink_url",
    "add_sim_arguments",
    "sim_from_args",
    "run_cli",
    "main",
]

# -- PX4 modes on the wire -----------------------------------------------------------------

_MAIN_AUTO, _MAIN_OFFBOARD = 4, 6
_SUB = {"takeoff": 2, "hold": 3, "mission": 4, "return": 5, "land": 6}

#: Our mode names -> PX4 custom_mode (main << 16 | sub << 24).
PX4_MODES = {name: (_MAIN_AUTO << 16) | (sub << 24) for name, sub in _SUB.items()}
PX4_MODES["offboard"] = _MAIN_OFFBOARD << 16

#: Parameters served over the param protocol (all REAL32), with their defaults.
#: Speeds are metres per simulated second; times in simulated seconds unless noted.
DEFAULT_PARAMS: dict[str, float] = {
    "MIS_TAKEOFF_ALT": 2.5,  # takeoff altitude above home, m
    "MPC_XY_VEL_MAX": 1.0,  # horizontal speed limit, m/s (indoor tethered vehicle)
    "MPC_Z_VEL_MAX_UP": 1.0,  # climb rate limit, m/s
    "MPC_Z_VEL_MAX_DN": 0.7,  # descent rate limit, m/s
    "MPC_ACC_HOR": 2.0,  # horizontal acceleration limit, m/s^2
    "MPC_ACC_UP_MAX": 2.0,  # vertical acceleration limit, m/s^2
    "MPC_YAWRAUTO_MAX": 60.0,  # yaw rate limit, deg/s
    "MPC_LAND_SPEED": 0.5,  # landing descent rate, m/s
    "MPC_XY_P": 1.5,  # position loop gain, 1/s
    "NAV_ACC_RAD": 0.15,  # mission acceptance radius, m
    "COM_OF_LOSS_T": 0.5,  # offboard setpoint timeout, WALL seconds
    "COM_DISARM_LAND": 2.0,  # auto-disarm after landing, s
    "COM_DISARM_PRFLT": 10.0,  # auto-disarm when armed but not taking off, WALL seconds
    "BAT_LOW_THR": 0.15,  # low battery warning, fraction
    "BAT_CRIT_THR": 0.07,  # critical battery: return (failsafe), fraction
    "BAT_DRAIN": 0.0008,  # battery use while armed, fraction per s (about 20 min)
}

_SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_GPS
)
_PREARM = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK
_FORCE_MAGIC = 21196  # ARM_DISARM param2 that skips checks
_DT = 0.02  # physics step, simulated seconds

log = logging.getLogger(__name__)


# -- faults --------------------------------------------------------------------------------

#: Fault names and what their value means.
FAULTS = {
    "link-drop": "seconds (wall) during which nothing is sent or received",
    "packet-loss": "percent of packets lost in each direction",
    "refuse-arm": "pre-arm checks fail: SYS_STATUS unhealthy, arming DENIED",
    "low-battery": "battery percent to report, 0-100 (default 12; below 15 warns, below 7 in flight returns)",
    "position-loss": "no position estimate: position messages stop; in flight, land",
}


@dataclass(frozen=True)
class Fault:
    """One fault: ``name`` (see :data:`FAULTS`), its ``value`` and an optional ``delay``
    in wall seconds before it takes effect."""

    name: str
    value: float | None = None
    delay: float = 0.0


def parse_fault(text: str) -> Fault:
    """Parse ``NAME[=VALUE][@DELAY]``, e.g. ``link-drop=3@10`` (drop the link for 3 s,
    10 s after start) or ``packet-loss=20``.

    Raises
    ------
    ValueError
        For an unknown fault or a bad number, naming the text.
    """
    spec, _, delay_text = text.partition("@")
    name, _, value_text = spec.partition("=")
    name = name.strip()
    if name not in FAULTS:
        raise ValueError(f"unknown fault {name!r}; known: {', '.join(FAULTS)}")
    try:
        value = float(value_text) if value_text else None
        delay = float(delay_text) if delay_text else 0.0
    except ValueError:
        raise ValueError(f"fault {text!r}: value and delay must be numbers") from None
    if name in ("link-drop", "packet-loss") and value is None:
        raise ValueError(f"fault {name} needs a value: {name}=N ({FAULTS[name]})")
    if value is not None and (not math.isfinite(value) or value < 0):
        raise ValueError(f"fault {text!r}: value must be a finite number >= 0")
    if name in ("packet-loss", "low-battery") and value is not None and value > 100:
        raise ValueError(f"fault {text!r}: {name} is a percentage in [0, 100]")
    if not math.isfinite(delay) or delay < 0:
        raise ValueError(f"fault {text!r}: delay must be >= 0 seconds")
    return Fault(name, value, delay)


# -- reported state ------------------------------------------------------------------------


@dataclass(frozen=True)
class Collision:
    """The vehicle entered a blocked (or off-map) cell at simulated time ``time`` (s)."""

    time: float
    cell: tuple[int, ...]
    position_enu: tuple[float, float, float]


@dataclass(frozen=True)
class SimState:
    """A consistent snapshot of the simulated vehicle (map ENU, metres, simulated s)."""

    time: float
    position_enu: tuple[float, float, float]
    velocity_enu: tuple[float, float, float]
    yaw_ned: float
    mode: str
    armed: bool
    in_air: bool
    cell: tuple[int, ...]
    battery: float
    tether_length: float | None
    tether_contacts: int | None
    tether_at_limit: bool
    collisions: tuple[Collision, ...]
    faults: tuple[str, ...]
    setpoints_received: int


@dataclass
class _Setpoint:
    position: np.ndarray | None  # NED, m
    velocity: np.ndarray | None  # NED, m per simulated s
    yaw: float | None  # rad NED
    wall: float


@dataclass
class _Transfer:
    """A mission upload in progress."""

    mission_type: int
    count: int
    peer: tuple[int, int]
    items: list = field(default_factory=list)
    last_request: float = 0.0
    retries: int = 0


def pymavlink_url(url: str) -> str:
    """A MAVSDK-style URL (``udpin://host:port``, ``udpout://``, ``tcpin://``,
    ``tcpout://``) as the pymavlink connection string for the vehicle's side.

    Raises
    ------
    UrlError
        For another scheme or a missing host/port.
    """
    scheme, sep, rest = url.partition("://")
    kinds = {"udpin": "udpin", "udpout": "udpout", "tcpin": "tcpin", "tcpout": "tcp"}
    if not sep or scheme not in kinds:
        raise UrlError(
            "url",
            f"{url!r} is not a MAVLink URL; use udpin://HOST:PORT, udpout://HOST:PORT, "
            "tcpin://HOST:PORT or tcpout://HOST:PORT",
        )
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UrlError("url", f"{url!r} needs HOST:PORT with a port in 1..65535")
    if scheme == "udpout" and host == "0.0.0.0":
        raise UrlError("url", f"{url!r}: udpout needs a destination address, not 0.0.0.0")
    return f"{kinds[scheme]}:{host}:{int(port)}"


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _sqrt_speed(distance: float, gain: float, accel: float) -> float:
    """PX4-style sqrt controller: linear near the target, braking-limited far away."""
    if accel <= 0:
        return gain * distance
    linear = accel / (gain * gain)
    if distance <= linear:
        return gain * distance
    return math.sqrt(2 * accel * (distance - linear / 2))


def _limit(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v * (limit / n) if n > limit > 0 or (limit == 0 and n > 0) else v


class SimVehicle:
    """The simulated vehicle. Start it with :meth:`start` (background thread) or
    :meth:`run` (this thread); stop it with :meth:`stop`. Thread-safe.

    Parameters
    ----------
    scene : Scene
        The world (occupancy, resolution, tether).
    url : str
        Where to talk: ``udpout://HOST:PORT`` sends to a ground station listening there
        (as PX4 SITL does); ``udpin://HOST:PORT`` listens for one.
    system_id : int
        MAVLink system id (component is 1, the autopilot).
    start : tuple of float, optional
        Start position in map ENU metres (on the ground: z is the ground level); by
        default the scene's start cell (z = 0 for a 2-D scene). This is home.
    speedup : float
        How many simulated seconds pass per wall second.
    seed : int
        Seeds the random packet loss, so a run is repeatable.
    tlog : str, optional
        Path of a telemetry log (pymavlink .tlog format: big-endian microseconds since
        the epoch then the raw packet, both directions).
    faults : iterable of Fault or str
        Faults active from the start (or after their delay).
    params : dict, optional
        Overrides of :data:`DEFAULT_PARAMS`.
    geo_origin : GeoOrigin
        Geodetic position of home.
    """

    def __init__(
        self,
        scene: Scene,
        url: str,
        *,
        system_id: int = 1,
        start=None,
        speedup: float = 1.0,
        seed: int = 0,
        tlog: str | None = None,
        faults=(),
        params: dict | None = None,
        geo_origin: GeoOrigin | None = None,
        echo=None,
    ):
        if not (math.isfinite(speedup) and speedup > 0):
            raise ValueError(f"speedup must be > 0, got {speedup!r}")
        if not 1 <= int(system_id) <= 254:
            raise ValueError(f"system id must be in 1..254, got {system_id!r}")
        self.scene = scene
        self.url = url
        self._device = pymavlink_url(url)
        self.system_id = int(system_id)
        self.speedup = float(speedup)
        self.seed = seed
        self.params = dict(DEFAULT_PARAMS)
        for k, v in (params or {}).items():
            if k not in self.params:
                raise ValueError(f"unknown parameter {k!r}; known: {', '.join(self.params)}")
            self.params[k] = float(v)
        self.geo = geo_origin or GeoOrigin()
        self._echo = echo  # callable(str) for events, used by the command line
        if start is None:
            home = np.asarray(scene_home_enu(scene))
        else:
            home = np.asarray(start, dtype=np.float64)
            if home.shape not in ((2,), (3,)):
                raise ValueError(f"start must be 2 or 3 coordinates, got {list(home)!r}")
        home = np.concatenate([home, [0.0]]) if len(home) == 2 else home
        #: Map ENU position of the local NED origin (home, on the ground).
        self.home_enu = tuple(float(v) for v in home)
        self._tlog_path = tlog
        self._rng = random.Random(seed)
        self._lock = threading.RLock()
        self._control: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

        # physics (local NED, simulated units)
        self.sim_time = 0.0
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.yaw = 0.0
        self.yaw_rate = 0.0
        self.armed = False
        self.on_ground = True
        self.mode = "hold"
        self._target = np.zeros(3)
        self._target_yaw: float | None = None
        self._takeoff_alt = 0.0
        self._landed_since: float | None = None
        self._armed_since: float | None = None
        self._return_phase = 0
        self._speed_limit = self.params["MPC_XY_VEL_MAX"]
        self.battery = 1.0
        self.collisions: list[Collision] = []
        self._setpoint: _Setpoint | None = None
        self.setpoints_received = 0
        self._low_battery_warned = False
        self._crashed = False  # collided: accepts nothing but land until disarmed
        self._heartbeat_now = False
        self._peers: set[tuple[int, int]] = set()

        # world
        self.cell = self._cell_of(self.pos)
        if scene.grid.is_blocked(self.cell):
            raise ValueError(f"start position {self.home_enu} is in blocked cell {list(self.cell)}")
        self._tether: TetherModel | None = None
        self._stack = None
        self.tether_at_limit = False
        if scene.tether is not None:
            t = scene.tether
            self._tether = TetherModel(scene.blocked, scene.resolution, tuple(t.anchor), float(t.max_length))
            self._stack = self._tether.initial(
                self._tether.index(self.cell), [self._tether.index(c) for c in t.contacts]
            )

        # faults
        self._faults: dict[str, float | None] = {}
        self._link_drop_until = 0.0
        self._pending_faults: list[tuple[float, Fault]] = []
        self._initial_faults = [parse_fault(f) if isinstance(f, str) else f for f in faults]

        # protocols
        self._missions: dict[int, list] = {0: [], 1: [], 2: []}
        self._mission_current = 0
        self._upload: _Transfer | None = None
        self._intervals: dict[int, float] = {}
        self._last_sent: dict[int, float] = {}
        self._boot_wall = 0.0
        self._conn = None
        self._tlog = None
        #: Packets sent, and not sent because of a link drop or packet loss.
        self.packets_sent = 0
        self.packets_lost = 0
        self._packets_received = 0

    # -- lifecycle ---------------------------------------------------------------------
    def start(self, timeout: float = 5.0) -> SimVehicle:
        """Run in a daemon thread; return once the MAVLink port is open.

        Raises
        ------
        RuntimeError
            When the thread failed to open its port (the cause is chained).
        """
        self._thread = threading.Thread(target=self._run_guarded, name=f"sim-vehicle-{self.system_id}", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout) or self._error is not None:
            self.stop()
            raise RuntimeError(f"simulated vehicle did not start on {self.url}") from self._error
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the loop, close the port and the log; idempotent."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def __enter__(self) -> SimVehicle:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def run(self, duration: float | None = None) -> None:
        """Run in this thread until :meth:`stop` (or for ``duration`` wall seconds)."""
        if duration is not None:
            threading.Timer(duration, self._stop.set).start()
        self._run_guarded()
        if self._error is not None:
            raise self._error

    # -- runtime control (any thread) ---------------------------------------------------
    def inject(self, fault: Fault | str) -> None:
        """Switch a fault on now (or after its delay)."""
        f = parse_fault(fault) if isinstance(fault, str) else fault
        self._control.put(("inject", f))

    def clear(self, name: str) -> None:
        """Switch a fault off (``"all"`` clears every fault)."""
        if name != "all" and name not in FAULTS:
            raise ValueError(f"unknown fault {name!r}; known: {', '.join(FAULTS)}")
        self._control.put(("clear", name))

    def state(self) -> SimState:
        """A snapshot of the vehicle, its tether and its collisions."""
        with self._lock:
            enu = ned_to_enu(self.pos, self.home_enu)
            vel = ned_to_enu(self.vel * 1.0, (0, 0, 0))
            length = self._tether_length(self.pos) if self._tether is not None else None
            return SimState(
                time=self.sim_time,
                position_enu=tuple(float(v) for v in enu),
                velocity_enu=tuple(float(v) for v in vel),
                yaw_ned=self.yaw,
                mode=self.mode,
                armed=self.armed,
                in_air=not self.on_ground,
                cell=self.cell,
                battery=self._battery_level(),
                tether_length=length,
                tether_contacts=self._tether.contacts(self._stack) if self._tether is not None else None,
                tether_at_limit=self.tether_at_limit,
                collisions=tuple(self.collisions),
                faults=tuple(sorted(self._active_fault_names())),
                setpoints_received=self.setpoints_received,
            )

    # -- the loop -----------------------------------------------------------------------
    def _run_guarded(self) -> None:
        try:
            self._open()
        except BaseException as e:  # reported by start()/run()
            self._error = e
            self._ready.set()
            return
        self._ready.set()
        try:
            self._loop()
        except BaseException as e:
            self._error = e
            raise
        finally:
            self._close()

    def _open(self) -> None:
        self._conn = mavutil.mavlink_connection(
            self._device,
            source_system=self.system_id,
            source_component=mav.MAV_COMP_ID_AUTOPILOT1,
            dialect="common",
            autoreconnect=True,
        )
        self._conn.mav.robust_parsing = True
        if self._tlog_path:
            self._tlog = open(self._tlog_path, "wb")  # noqa: SIM115 - closed in _close
        self._boot_wall = time.monotonic()
        for f in self._initial_faults:
            self._apply_fault(f, self._boot_wall)

    def _close(self) -> None:
        with contextlib.suppress(Exception):
            self._conn.close()
        if self._tlog is not None:
            self._tlog.close()
            self._tlog = None

    def _loop(self) -> None:
        start_wall = time.monotonic()
        fd = getattr(self._conn, "fd", None)
        while not self._stop.is_set():
            self._drain_control()
            if fd is not None:
                with contextlib.suppress(OSError, ValueError):
                    select.select([fd], [], [], 0.004)
            else:
                time.sleep(0.004)
            self._receive_all()
            now = time.monotonic()
            target = (now - start_wall) * self.speedup
            with self._lock:
                while self.sim_time + _DT <= target:
                    self._step(_DT, now)
                self._wall_timers(now)
            self._send_periodic(now)

    def _drain_control(self) -> None:
        while True:
            try:
                action, arg = self._control.get_nowait()
            except queue.Empty:
                return
            now = time.monotonic()
            with self._lock:
                if action == "inject":
                    if arg.delay > 0:
                        self._pending_faults.append((now + arg.delay, Fault(arg.name, arg.value)))
                    else:
                        self._apply_fault(arg, now)
                elif action == "clear":
                    names = list(FAULTS) if arg == "all" else [arg]
                    for n in names:
                        self._faults.pop(n, None)
                        if n == "link-drop":
                            self._link_drop_until = 0.0
                    self._pending_faults = [(t, f) for t, f in self._pending_faults if f.name not in names]

    def _apply_fault(self, f: Fault, now: float) -> None:
        if f.delay > 0:
            self._pending_faults.append((now + f.delay, Fault(f.name, f.value)))
            return
        if f.name == "link-drop":
            self._link_drop_until = now + float(f.value)
        elif f.name == "low-battery":
            self._faults[f.name] = 12.0 if f.value is None else float(f.value)
            self._low_battery_warned = False
        else:
            self._faults[f.name] = f.value
        if f.name == "position-loss":
            self._statustext(mav.MAV_SEVERITY_CRITICAL, "Navigation failure: no position estimate")
        self._event(f"fault {f.name}" + (f"={f.value:g}" if f.value is not None else "") + " active")

    def _active_fault_names(self) -> list[str]:
        names = list(self._faults)
        if time.monotonic() < self._link_drop_until:
            names.append("link-drop")
        return names

    def _event(self, text: str) -> None:
        if self._echo is not None:
            self._echo(text)

    # -- the wire -----------------------------------------------------------------------
    def _link_down(self) -> bool:
        return time.monotonic() < self._link_drop_until

    def _lost(self) -> bool:
        p = self._faults.get("packet-loss")
        return p is not None and self._rng.random() * 100 < p

    def _send(self, msg) -> None:
        if self._link_down() or self._lost():
            self.packets_lost += 1
            return
        try:
            self._conn.mav.send(msg)
        except OSError:
            return  # nobody listening yet (udpin before a peer, refused TCP)
        self.packets_sent += 1
        self._log(msg)

    def _log(self, msg) -> None:
        if self._tlog is not None:
            buf = msg.get_msgbuf()
            if buf:
                self._tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(buf))

    def _receive_all(self) -> None:
        for _ in range(200):
            try:
                msg = self._conn.recv_msg()
            except (OSError, mav.MAVError):
                return
            if msg is None:
                return
            if msg.get_type() == "BAD_DATA" or self._link_down() or self._lost():
                continue
            self._packets_received += 1
            if msg.get_type() == "HEARTBEAT":
                peer = (msg.get_srcSystem(), msg.get_srcComponent())
                if peer not in self._peers:
                    # answer a new ground station at once rather than at the next 1 Hz beat
                    self._peers.add(peer)
                    self._heartbeat_now = True
            self._log(msg)
            target = getattr(msg, "target_system", 0)
            if target not in (0, self.system_id):
                continue
            with self._lock:
                self._handle(msg)

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._boot_wall) * 1000) & 0xFFFFFFFF

    def _statustext(self, severity: int, text: str) -> None:
        self._event(f"statustext: {text}")
        self._send(self._conn.mav.statustext_encode(severity, text.encode()[:50]))

    def _ack(self, msg, result: int, reason: str | None = None) -> None:
        log.debug(
            "command %d from %d/%d -> result %d %s",
            msg.command,
            msg.get_srcSystem(),
            msg.get_srcComponent(),
            result,
            reason or "",
        )
        if reason:
            self._statustext(
                mav.MAV_SEVERITY_WARNING if result != mav.MAV_RESULT_ACCEPTED else mav.MAV_SEVERITY_INFO,
                reason,
            )
        self._send(
            self._conn.mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
        )

    # -- message handlers ---------------------------------------------------------------
    def _handle(self, msg) -> None:
        kind = msg.get_type()
        handler = getattr(self, f"_on_{kind.lower()}", None)
        if handler is not None:
            handler(msg)

    def _on_command_long(self, msg) -> None:
        self._command(
            msg,
            [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7],
        )

    def _on_command_int(self, msg) -> None:
        self._command(msg, [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z])

    def _command(self, msg, p) -> None:
        c = msg.command
        A, D, U = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED, mav.MAV_RESULT_UNSUPPORTED
        if c == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            force = p[1] == _FORCE_MAGIC
            if p[0] == 1:
                problem = None if force else self._prearm_problem()
                if problem:
                    self._ack(msg, D, f"Arming denied: {problem}")
                    return
                if not self.armed:
                    self._arm()
                self._ack(msg, A)
            else:
                if self.armed and not self.on_ground and not force:
                    self._ack(msg, D, "Disarming denied: not landed")
                    return
                self._disarm("commanded")
                self._ack(msg, A)
        elif c == mav.MAV_CMD_NAV_TAKEOFF:
            if not self.armed:
                self._ack(msg, D, "Takeoff denied: disarmed")
                return
            if "position-loss" in self._faults:
                self._ack(msg, D, "Takeoff denied: no position estimate")
                return
            alt = self.params["MIS_TAKEOFF_ALT"]
            if p[6] is not None and math.isfinite(p[6]):
                alt = float(p[6]) - self.geo.altitude  # AMSL on the wire
            self._takeoff_alt = max(alt, 0.05)
            self._set_mode("takeoff")
            self._ack(msg, A)
        elif c == mav.MAV_CMD_NAV_LAND:
            if not self.armed:
                self._ack(msg, D, "Land denied: disarmed")
                return
            self._set_mode("land")
            self._ack(msg, A)
        elif c == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._mode_request(msg, "return")
        elif c == mav.MAV_CMD_DO_SET_MODE:
            main = int(p[1]) if math.isfinite(p[1]) else 0
            sub = int(p[2]) if math.isfinite(p[2]) else 0
            if main == _MAIN_OFFBOARD:
                self._mode_request(msg, "offboard")
            elif main == _MAIN_AUTO and sub in _SUB.values():
                name = next(n for n, s in _SUB.items() if s == sub)
                self._mode_request(msg, name)
            else:
                self._ack(msg, U, f"Mode {main}.{sub} not supported by this vehicle")
        elif c == mav.MAV_CMD_MISSION_START:
            self._mode_request(msg, "mission")
        elif c in (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = (
                int(p[0])
                if c == mav.MAV_CMD_REQUEST_MESSAGE and math.isfinite(p[0])
                else mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            )
            builder = self._builders().get(msg_id)
            if builder is None:
                self._ack(msg, D)
                return
            self._ack(msg, A)
            self._send(builder())
        elif c == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = int(p[0]) if math.isfinite(p[0]) else -1
            if msg_id not in self._builders():
                self._ack(msg, D)
                return
            interval = p[1]
            if interval == -1:
                self._intervals[msg_id] = math.inf
            elif interval == 0 or not math.isfinite(interval):
                self._intervals.pop(msg_id, None)
            else:
                self._intervals[msg_id] = max(interval / 1e6, 0.02)
            self._ack(msg, A)
        elif c == mav.MAV_CMD_DO_CHANGE_SPEED:
            speed = p[1]
            if math.isfinite(speed) and speed > 0:
                self._speed_limit = min(speed / self.speedup, self.params["MPC_XY_VEL_MAX"])
            elif speed == -1:
                self._speed_limit = self.params["MPC_XY_VEL_MAX"]
            self._ack(msg, A)
        elif c == mav.MAV_CMD_DO_SET_HOME:
            self._ack(msg, D, "Changing home is not supported: home is the map's start")
        else:
            self._ack(msg, U)

    def _mode_request(self, msg, name: str) -> None:
        problem = self._mode_problem(name)
        if problem:
            self._ack(msg, mav.MAV_RESULT_DENIED, f"{name.capitalize()} denied: {problem}")
            return
        if name != self.mode:
            self._set_mode(name)
        self._ack(msg, mav.MAV_RESULT_ACCEPTED)

    def _mode_problem(self, name: str) -> str | None:
        if self._crashed and name != "land":
            return "the vehicle crashed and is landing"
        if "position-loss" in self._faults and name in (
            "offboard",
            "hold",
            "mission",
            "return",
            "takeoff",
        ):
            return "no position estimate"
        if name == "offboard":
            sp = self._setpoint
            if sp is None or time.monotonic() - sp.wall > self.params["COM_OF_LOSS_T"]:
                return "no offboard setpoints"
        if name == "mission" and not self._missions[0]:
            return "no mission"
        if name in ("mission", "return", "land", "takeoff") and not self.armed:
            return "disarmed"
        return None

    def _on_set_position_target_local_ned(self, msg) -> None:
        if msg.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
            return
        m = msg.type_mask
        position = None if m & 0b111 else np.array([msg.x, msg.y, msg.z])
        velocity = None if m & 0b111000 else np.array([msg.vx, msg.vy, msg.vz]) / self.speedup
        yaw = None if m & 1024 else float(msg.yaw)
        if position is not None and not np.all(np.isfinite(position)):
            position = None
        if velocity is not None and not np.all(np.isfinite(velocity)):
            velocity = None
        if yaw is not None and not math.isfinite(yaw):
            yaw = None
        self._setpoint = _Setpoint(position, velocity, yaw, time.monotonic())
        self.setpoints_received += 1

    def _on_param_request_list(self, msg) -> None:
        for k, name in enumerate(self.params):
            self._send_param(name, k)

    def _on_param_request_read(self, msg) -> None:
        names = list(self.params)
        pid = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode()
        if msg.param_index >= 0 and msg.param_index < len(names):
            self._send_param(names[msg.param_index], msg.param_index)
        elif pid in self.params:
            self._send_param(pid, names.index(pid))

    def _on_param_set(self, msg) -> None:
        pid = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode()
        if pid not in self.params:
            return  # PX4 ignores unknown parameters (the requester times out)
        value = float(msg.param_value)
        if math.isfinite(value):
            self.params[pid] = value
            if pid == "MPC_XY_VEL_MAX":
                self._speed_limit = value
        self._send_param(pid, list(self.params).index(pid))

    def _send_param(self, name: str, index: int) -> None:
        self._send(
            self._conn.mav.param_value_encode(
                name.encode(), self.params[name], mav.MAV_PARAM_TYPE_REAL32, len(self.params), index
            )
        )

    def _on_ping(self, msg) -> None:
        if msg.target_system == 0:
            self._send(self._conn.mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_timesync(self, msg) -> None:
        if msg.tc1 == 0:
            self._send(self._conn.mav.timesync_encode(time.monotonic_ns(), msg.ts1))

    # mission protocol (vehicle side)
    def _on_mission_count(self, msg) -> None:
        mt = getattr(msg, "mission_type", 0)
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if mt not in self._missions:
            self._mission_ack(peer, mav.MAV_MISSION_UNSUPPORTED, mt)
            return
        if msg.count == 0:
            self._missions[mt] = []
            self._mission_ack(peer, mav.MAV_MISSION_ACCEPTED, mt)
            return
        self._upload = _Transfer(mt, msg.count, peer)
        self._request_item()

    def _request_item(self) -> None:
        up = self._upload
        up.last_request = time.monotonic()
        self._send(self._conn.mav.mission_request_int_encode(up.peer[0], up.peer[1], len(up.items), up.mission_type))

    def _on_mission_item_int(self, msg) -> None:
        up = self._upload
        if up is None or getattr(msg, "mission_type", 0) != up.mission_type:
            return
        if msg.seq == len(up.items):
            up.items.append(msg)
            up.retries = 0
            if len(up.items) == up.count:
                self._missions[up.mission_type] = up.items
                if up.mission_type == 0:
                    self._mission_current = 0
                self._upload = None
                self._mission_ack(up.peer, mav.MAV_MISSION_ACCEPTED, up.mission_type)
                self._event(f"mission of {up.count} items uploaded")
                return
        self._request_item()

    def _on_mission_request_list(self, msg) -> None:
        mt = getattr(msg, "mission_type", 0)
        items = self._missions.get(mt, [])
        self._send(self._conn.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), len(items), mt))

    def _on_mission_request_int(self, msg) -> None:
        mt = getattr(msg, "mission_type", 0)
        items = self._missions.get(mt, [])
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if not 0 <= msg.seq < len(items):
            self._mission_ack(peer, mav.MAV_MISSION_INVALID_SEQUENCE, mt)
            return
        it = items[msg.seq]
        self._send(
            self._conn.mav.mission_item_int_encode(
                peer[0],
                peer[1],
                it.seq,
                it.frame,
                it.command,
                int(it.seq == self._mission_current),
                it.autocontinue,
                it.param1,
                it.param2,
                it.param3,
                it.param4,
                it.x,
                it.y,
                it.z,
                mt,
            )
        )

    _on_mission_request = _on_mission_request_int

    def _on_mission_clear_all(self, msg) -> None:
        mt = getattr(msg, "mission_type", 0)
        if mt in self._missions:
            self._missions[mt] = []
        self._mission_ack((msg.get_srcSystem(), msg.get_srcComponent()), mav.MAV_MISSION_ACCEPTED, mt)

    def _on_mission_set_current(self, msg) -> None:
        if 0 <= msg.seq < len(self._missions[0]):
            self._mission_current = msg.seq
        self._send_mission_current()

    def _mission_ack(self, peer, result: int, mission_type: int) -> None:
        self._send(self._conn.mav.mission_ack_encode(peer[0], peer[1], result, mission_type))

    def _send_mission_current(self) -> None:
        total = len(self._missions[0])
        state = (
            mav.MISSION_STATE_NO_MISSION
            if total == 0
            else (mav.MISSION_STATE_ACTIVE if self.mode == "mission" else mav.MISSION_STATE_NOT_STARTED)
        )
        if total and self._mission_current >= total:
            state = mav.MISSION_STATE_COMPLETE
        self._send(
            self._conn.mav.mission_current_encode(min(self._mission_current, max(total - 1, 0)), total, state, 0)
        )

    # -- vehicle logic ------------------------------------------------------------------
    def _prearm_problem(self) -> str | None:
        if "refuse-arm" in self._faults:
            return "preflight checks failed (simulated fault)"
        if "position-loss" in self._faults:
            return "no position estimate"
        if self._battery_level() < self.params["BAT_CRIT_THR"]:
            return "battery critically low"
        return None

    def _arm(self) -> None:
        self._heartbeat_now = True
        self.armed = True
        self._armed_since = time.monotonic()  # wall: it waits for the ground station
        self._landed_since = None
        if self.mode in ("land", "return", "takeoff"):
            self.mode = "hold"
        self._target = self.pos.copy()
        self._event("armed")

    def _disarm(self, why: str) -> None:
        if self.armed:
            self._event(f"disarmed ({why})")
            self._heartbeat_now = True
        self.armed = False
        self._crashed = self._crashed and not self.on_ground
        self._armed_since = None
        if self.on_ground:
            self.vel[:] = 0.0

    def _set_mode(self, name: str) -> None:
        old = self.mode
        self.mode = name
        # PX4 waits for its next 1 Hz heartbeat; an extra one at once is legal MAVLink
        # and keeps ground-station mode changes prompt in sped-up tests
        self._heartbeat_now = self._heartbeat_now or old != name
        if name == "hold":
            self._target = self.pos.copy()
            if self.on_ground:
                self._target[2] = 0.0
        elif name == "takeoff":
            self._target = np.array([self.pos[0], self.pos[1], -self._takeoff_alt])
        elif name == "land":
            self._target = self.pos.copy()
        elif name == "return":
            # PX4's RTL does not take off again from the ground: it stays landed
            self._return_phase = 2 if self.on_ground else 0
        elif name == "mission" and self._mission_current >= len(self._missions[0]):
            self._mission_current = 0
        if old != name:
            self._event(f"mode {name}")

    def _battery_level(self) -> float:
        forced = self._faults.get("low-battery")
        return self.battery if forced is None else min(self.battery, forced / 100.0)

    def _wall_timers(self, now: float) -> None:
        due = [f for t, f in self._pending_faults if t <= now]
        if due:
            self._pending_faults = [(t, f) for t, f in self._pending_faults if t > now]
            for f in due:
                self._apply_fault(f, now)
        if self.mode == "offboard":
            sp = self._setpoint
            if sp is None or now - sp.wall > self.params["COM_OF_LOSS_T"]:
                self._statustext(mav.MAV_SEVERITY_CRITICAL, "Failsafe: offboard signal lost, holding")
                self._set_mode("hold")
        up = self._upload
        if up is not None and now - up.last_request > 0.5:
            up.retries += 1
            if up.retries > 10:
                self._mission_ack(up.peer, mav.MAV_MISSION_OPERATION_CANCELLED, up.mission_type)
                self._upload = None
            else:
                self._request_item()

    def _step(self, dt: float, now: float) -> None:
        self.sim_time += dt
        p = self.params
        if self.armed:
            self.battery = max(0.0, self.battery - p["BAT_DRAIN"] * dt)
            level = self._battery_level()
            if level < p["BAT_LOW_THR"] and not self._low_battery_warned:
                self._low_battery_warned = True
                self._statustext(mav.MAV_SEVERITY_WARNING, "Low battery level! Return advised")
            if level < p["BAT_CRIT_THR"] and not self.on_ground and self.mode not in ("return", "land"):
                self._statustext(mav.MAV_SEVERITY_CRITICAL, "Critical battery level! Executing RTL")
                self._set_mode("return")
        if self.armed and not self.on_ground and "position-loss" in self._faults and self.mode != "land":
            self._statustext(mav.MAV_SEVERITY_CRITICAL, "Failsafe: no position estimate, landing")
            self._set_mode("land")

        target, v_ff, yaw_target = self._guidance(now)
        if not self.armed:
            if not self.on_ground:  # disarmed in the air: falls
                self.vel[2] = min(self.vel[2] + 9.81 * dt, 5.0)
                self.vel[:2] *= 0.9
            else:
                self.vel[:] = 0.0
        else:
            self._control_step(dt, target, v_ff, yaw_target)
        new = self.pos + self.vel * dt
        # The ground is at home altitude. A position controller only approaches a target
        # on the ground asymptotically; within 1 cm of it, as PX4's land detector would,
        # the vehicle is down (a setpoint on the ground ends an offboard flight landed).
        settling = self.armed and target[2] >= -0.02 and new[2] >= -0.01
        if new[2] >= 0.0 or settling:
            new[2] = 0.0
            self.vel[2] = min(self.vel[2], 0.0)
            grounded = not self.armed or self.mode == "land" or target[2] >= -0.02
            if grounded:
                self.vel[:] = 0.0
        else:
            grounded = False
        if self._tether is not None:
            new = self._tether_limit(new)
        self.pos = new
        if grounded and not self.on_ground:
            self._landed_since = self.sim_time
            self._event("landed")
        self.on_ground = grounded
        if not grounded:
            self._landed_since = None
            self._armed_since = None
        self._update_cell()
        if self.armed and self.on_ground:
            # PX4's land detector and auto-disarm (Commander): after a take-off, landed
            # for COM_DISARM_LAND in any mode disarms (<= 0 disables it), except on the
            # ground in the middle of a mission; before one, COM_DISARM_PRFLT does.
            landed_for = self.sim_time - self._landed_since if self._landed_since is not None else None
            amid_mission = self.mode == "mission" and self._mission_current < len(self._missions[0])
            if (
                landed_for is not None
                and p["COM_DISARM_LAND"] > 0
                and landed_for >= p["COM_DISARM_LAND"]
                and not amid_mission
            ):
                self._disarm("landed")
            elif (
                self._armed_since is not None
                and self.mode not in ("takeoff", "mission")
                and now - self._armed_since >= p["COM_DISARM_PRFLT"]
            ):
                self._disarm("no takeoff")

    def _guidance(self, now: float):
        """Position target (NED), velocity feed-forward and yaw target for the mode."""
        v_ff = None
        yaw_target = self._target_yaw
        mode = self.mode
        if mode == "offboard" and self._setpoint is not None:
            sp = self._setpoint
            v_ff = sp.velocity
            self._target = sp.position.copy() if sp.position is not None else self.pos.copy()
            yaw_target = sp.yaw
        elif mode == "takeoff":
            if abs(self.pos[2] - self._target[2]) < 0.05:
                reached = self._target.copy()
                self._event("takeoff complete")
                self._set_mode("hold")
                self._target = reached  # loiter at the takeoff point, as PX4 does
        elif mode == "land":
            self._target = np.array([self._target[0], self._target[1], 0.0])
        elif mode == "return":
            self._guide_return()
        elif mode == "mission":
            self._guide_mission()
        self._target_yaw = yaw_target
        return self._target, v_ff, yaw_target

    def _guide_return(self) -> None:
        home_xy = np.zeros(2)
        if self._return_phase == 0:
            self._target = np.array([0.0, 0.0, min(self.pos[2], -0.5)])
            if np.linalg.norm(self.pos[:2] - home_xy) < 0.1:
                self._return_phase = 1
        if self._return_phase == 1:
            self._set_mode("land")
        elif self._return_phase == 2:
            self._target = np.array([self.pos[0], self.pos[1], 0.0])

    def _guide_mission(self) -> None:
        items = self._missions[0]
        while self._mission_current < len(items):
            it = items[self._mission_current]
            if it.command == mav.MAV_CMD_NAV_TAKEOFF:
                alt = (
                    it.z
                    if it.frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
                    else it.z - self.geo.altitude
                )
                self._target = np.array([self.pos[0], self.pos[1], -max(alt, 0.5)])
            elif it.command == mav.MAV_CMD_NAV_WAYPOINT:
                self._target = self._item_ned(it)
            elif it.command == mav.MAV_CMD_NAV_LAND:
                self._target = self._item_ned(it)
                self._target[2] = 0.0
                self._set_mode("land")
                return
            elif it.command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                self._set_mode("return")
                return
            else:  # a DO_ command or one we do not fly: skip it
                self._advance_mission()
                continue
            if np.linalg.norm(self.pos - self._target) <= self.params["NAV_ACC_RAD"]:
                self._advance_mission()
                continue
            return
        last = self._target.copy()
        self._set_mode("hold")
        self._target = last  # loiter at the last waypoint, as PX4 does

    def _advance_mission(self) -> None:
        self._send(self._conn.mav.mission_item_reached_encode(self._mission_current))
        self._mission_current += 1
        self._send_mission_current()

    def _item_ned(self, it) -> np.ndarray:
        if it.frame in (mav.MAV_FRAME_LOCAL_NED,):
            return np.array([it.x / 1e4, it.y / 1e4, it.z])
        lat, lon = it.x / 1e7, it.y / 1e7
        if it.frame in (mav.MAV_FRAME_GLOBAL_RELATIVE_ALT, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt = self.geo.altitude + it.z
        else:
            alt = it.z
        return geodetic_to_ned(lat, lon, alt, self.geo)

    def _control_step(self, dt: float, target: np.ndarray, v_ff, yaw_target) -> None:
        p = self.params
        gain = p["MPC_XY_P"]
        err = target - self.pos
        d_xy = float(np.linalg.norm(err[:2]))
        v_des = np.zeros(3)
        if d_xy > 1e-9:
            v_des[:2] = err[:2] / d_xy * _sqrt_speed(d_xy, gain, 0.5 * p["MPC_ACC_HOR"])
        v_des[2] = math.copysign(_sqrt_speed(abs(err[2]), gain, 0.5 * p["MPC_ACC_UP_MAX"]), err[2])
        if v_ff is not None:
            v_des = v_des + v_ff
        if self.mode == "land":
            v_des[2] = p["MPC_LAND_SPEED"]
        v_des[:2] = _limit(v_des[:2], self._speed_limit)
        v_des[2] = min(max(v_des[2], -p["MPC_Z_VEL_MAX_UP"]), p["MPC_Z_VEL_MAX_DN"])
        dv = v_des - self.vel
        dv[:2] = _limit(dv[:2], p["MPC_ACC_HOR"] * dt)
        dv[2] = min(max(dv[2], -p["MPC_ACC_UP_MAX"] * dt), p["MPC_ACC_UP_MAX"] * dt)
        self.vel = self.vel + dv
        rate = math.radians(p["MPC_YAWRAUTO_MAX"])
        if yaw_target is not None:
            e = _wrap(yaw_target - self.yaw)
            step = max(-rate * dt, min(rate * dt, e))
            self.yaw = _wrap(self.yaw + step)
            self.yaw_rate = step / dt
        else:
            self.yaw_rate = 0.0

    # -- the world ----------------------------------------------------------------------
    def _enu(self, p_ned) -> np.ndarray:
        return ned_to_enu(p_ned, self.home_enu)

    def _cell_of(self, p_ned) -> tuple[int, ...]:
        return self.scene.world_to_cell(self._enu(p_ned))

    def _update_cell(self) -> None:
        cell = self._cell_of(self.pos)
        if cell == self.cell:
            return
        previous = self.cell
        self.cell = cell
        if self.scene.grid.is_blocked(cell):
            enu = tuple(float(v) for v in self._enu(self.pos))
            self.collisions.append(Collision(self.sim_time, cell, enu))
            self._statustext(mav.MAV_SEVERITY_CRITICAL, f"Collision: entered blocked cell {list(cell)}")
            self.vel[:] = 0.0
            if self.armed:
                self._crashed = True
                self._set_mode("land")
            return
        if self._tether is not None and not self.scene.grid.is_blocked(previous):
            self._stack = self._tether.step(self._stack, self._tether.index(previous), self._tether.index(cell))

    def _tether_points(self) -> np.ndarray:
        """Anchor and contact points, map ENU metres (in the map's dimensions)."""
        return np.array([self.scene.cell_to_world(self._tether.cell(v)) for v in self._stack])

    def _tether_geometry(self, p_ned):
        """The taut tether to a vehicle at ``p_ned``, unfolded into a plane.

        Returns ``(fixed, rel, dz)``: ``fixed`` is the length from the anchor to the last
        contact point, ``rel`` the vehicle's offset from that point (in the map's
        dimensions) and ``dz`` the height that is not in ``rel``. In a 3-D scene the
        points are 3-D and ``dz`` is 0. A 2-D scene's blocked cells are walls from the
        floor up and the anchor stands on the floor (home's height), so the tether
        bends around vertical edges: unfolded, it is a straight line whose length is
        ``hypot(fixed + |rel|, dz)``, with ``dz`` the vehicle's height above the anchor.
        """
        nd = self.scene.ndim
        pts = self._tether_points()
        enu = self._enu(p_ned)
        fixed = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) if len(pts) > 1 else 0.0
        rel = enu[:nd] - pts[-1]
        dz = float(enu[2] - self.home_enu[2]) if nd == 2 else 0.0
        return fixed, rel, dz

    def _tether_length(self, p_ned) -> float:
        """Taut tether length, metres: anchor -> contact points -> vehicle, in 3-D."""
        fixed, rel, dz = self._tether_geometry(p_ned)
        return math.hypot(fixed + float(np.linalg.norm(rel)), dz)

    def _tether_limit(self, new_ned: np.ndarray) -> np.ndarray:
        """Clamp a proposed position to the tether's reach, as a real tether stops the
        vehicle: where the taut length (height included) would exceed ``max_length``,
        the vehicle stops at ``max_length``, keeping the height it is at while the
        tether allows (PX4 holds altitude; the tether limits how far out it gets), else
        straight above (or below) the last contact point. The velocity that would
        lengthen the tether is removed."""
        max_len = self._tether.max_length
        fixed, rel, dz = self._tether_geometry(new_ned)
        r = float(np.linalg.norm(rel))
        length = math.hypot(fixed + r, dz)
        if length <= max_len:
            if self.tether_at_limit and length < max_len - 0.05:
                self.tether_at_limit = False
            return new_ned
        if not self.tether_at_limit:
            self.tether_at_limit = True
            self._statustext(mav.MAV_SEVERITY_WARNING, f"Tether at maximum length {max_len:.2f} m: stopped")
        if fixed >= max_len:  # wrapped to its full length already: it holds the vehicle where it is
            self.vel[:] = 0.0
            return self.pos.copy()
        nd = self.scene.ndim
        unit = rel / r if r > 1e-9 else np.zeros(nd)  # outward, away from the contact point
        up = 0.0  # +1 / -1 when the height is clamped too (up / down lengthens the tether)
        if dz * dz < max_len**2 - fixed**2:  # out as far as the tether reaches at this height
            s_new, dz_new = math.sqrt(max_len**2 - dz * dz), dz
        else:  # not even straight above the contact point at this height: lower (or raise) it
            s_new, dz_new = fixed, math.copysign(math.sqrt(max_len**2 - fixed**2), dz)
            up = math.copysign(1.0, dz)
        enu = self._enu(new_ned)
        enu[:nd] = self._tether_points()[-1] + unit * (s_new - fixed)
        if nd == 2:
            enu[2] = self.home_enu[2] + dz_new
        v_enu = np.array([self.vel[1], self.vel[0], -self.vel[2]])
        h = float(v_enu[:nd] @ unit)
        if h > 0:
            v_enu[:nd] -= h * unit
        if up and v_enu[2] * up > 0:
            v_enu[2] = 0.0
        self.vel = np.array([v_enu[1], v_enu[0], -v_enu[2]])
        d = enu - np.asarray(self.home_enu)
        return np.array([d[1], d[0], -d[2]])

    # -- telemetry ----------------------------------------------------------------------
    def _builders(self) -> dict:
        return {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
            mav.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mav.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mav.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mav.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw,
            mav.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            mav.MAVLINK_MSG_ID_MISSION_CURRENT: self._mission_current_msg,
        }

    #: Default periods in wall seconds.
    _PERIODS = {
        mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
        mav.MAVLINK_MSG_ID_ATTITUDE: 0.1,
        mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.1,
        mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1,
        mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.2,
        mav.MAVLINK_MSG_ID_SYS_STATUS: 0.2,
        mav.MAVLINK_MSG_ID_GPS_RAW_INT: 0.2,
        mav.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
        mav.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
        mav.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    }
    _TETHER_PERIOD = 0.2

    def _send_periodic(self, now: float) -> None:
        with self._lock:
            due = []
            if self._heartbeat_now:
                self._heartbeat_now = False
                self._last_sent[mav.MAVLINK_MSG_ID_HEARTBEAT] = -math.inf
            for msg_id, period in self._PERIODS.items():
                period = self._intervals.get(msg_id, period)
                if now - self._last_sent.get(msg_id, -math.inf) >= period:
                    self._last_sent[msg_id] = now
                    due.append(msg_id)
            tether_due = self._tether is not None and now - self._last_sent.get(-1, -math.inf) >= self._TETHER_PERIOD
            if tether_due:
                self._last_sent[-1] = now
            builders = self._builders()
            msgs = []
            for msg_id in due:
                if (
                    msg_id
                    in (
                        mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                        mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                    )
                    and "position-loss" in self._faults
                ):
                    continue
                msgs.append(builders[msg_id]())
            if tether_due:
                t = self._boot_ms()
                msgs.append(self._conn.mav.named_value_float_encode(t, b"TETH_LEN", self._tether_length(self.pos)))
                msgs.append(
                    self._conn.mav.named_value_float_encode(t, b"TETH_CP", float(self._tether.contacts(self._stack)))
                )
                msgs.append(self._conn.mav.named_value_float_encode(t, b"TETH_MAX", self._tether.max_length))
                msgs.append(self._conn.mav.named_value_float_encode(t, b"TETH_LIM", float(self.tether_at_limit)))
        for m in msgs:
            self._send(m)

    def _heartbeat(self):
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode in ("offboard", "mission", "return", "takeoff", "land", "hold"):
            base |= (
                mav.MAV_MODE_FLAG_AUTO_ENABLED | mav.MAV_MODE_FLAG_GUIDED_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
            )
        status = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
        if self.collisions and not self.armed:
            status = mav.MAV_STATE_CRITICAL
        return self._conn.mav.heartbeat_encode(
            mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base, PX4_MODES[self.mode], status
        )

    def _autopilot_version(self):
        caps = (
            mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
            | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        )
        version = (1 << 24) | (15 << 16) | (0 << 8) | 255  # 1.15.0 release
        return self._conn.mav.autopilot_version_encode(
            caps,
            version,
            0,
            0,
            0,
            [0] * 8,
            [0] * 8,
            [0] * 8,
            0x1209,
            0x5600,
            0x56414E54 + self.system_id,
        )

    def _home_position(self):
        lat, lon, alt = self.geo.latitude, self.geo.longitude, self.geo.altitude
        return self._conn.mav.home_position_encode(
            int(lat * 1e7),
            int(lon * 1e7),
            int(alt * 1000),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
        )

    def _landed_state(self) -> int:
        if self.on_ground:
            return mav.MAV_LANDED_STATE_ON_GROUND
        if self.mode == "takeoff":
            return mav.MAV_LANDED_STATE_TAKEOFF
        if self.mode == "land":
            return mav.MAV_LANDED_STATE_LANDING
        return mav.MAV_LANDED_STATE_IN_AIR

    def _extended_sys_state(self):
        return self._conn.mav.extended_sys_state_encode(mav.MAV_VTOL_STATE_UNDEFINED, self._landed_state())

    def _sys_status(self):
        present = _SENSORS | _PREARM
        health = present
        if "position-loss" in self._faults:
            health &= ~mav.MAV_SYS_STATUS_SENSOR_GPS
        if self._prearm_problem() is not None:
            health &= ~_PREARM
        level = self._battery_level()
        return self._conn.mav.sys_status_encode(
            present,
            present,
            health,
            200,
            int(self._voltage(level) * 1000),
            int(150 if self.armed else 20),
            int(round(level * 100)),
            0,
            0,
            0,
            0,
            0,
            0,
        )

    @staticmethod
    def _voltage(level: float) -> float:
        return 4 * (3.5 + 0.7 * level)  # 4S pack

    def _attitude(self):
        # tilt follows horizontal acceleration loosely; only yaw matters to Vantage
        return self._conn.mav.attitude_encode(
            self._boot_ms(), 0.0, 0.0, self.yaw, 0.0, 0.0, self.yaw_rate * self.speedup
        )

    def _local_position(self):
        v = self.vel * self.speedup
        return self._conn.mav.local_position_ned_encode(self._boot_ms(), *map(float, self.pos), *map(float, v))

    def _global_position(self):
        lat, lon, alt = ned_to_geodetic(self.pos, self.geo)
        v = self.vel * self.speedup
        hdg = int(math.degrees(self.yaw) % 360 * 100)
        return self._conn.mav.global_position_int_encode(
            self._boot_ms(),
            int(lat * 1e7),
            int(lon * 1e7),
            int(alt * 1000),
            int(-self.pos[2] * 1000),
            int(v[0] * 100),
            int(v[1] * 100),
            int(v[2] * 100),
            hdg,
        )

    def _gps_raw(self):
        lost = "position-loss" in self._faults
        lat, lon, alt = ned_to_geodetic(self.pos, self.geo)
        fix = mav.GPS_FIX_TYPE_NO_FIX if lost else mav.GPS_FIX_TYPE_3D_FIX
        return self._conn.mav.gps_raw_int_encode(
            int(time.time() * 1e6),
            fix,
            0 if lost else int(lat * 1e7),
            0 if lost else int(lon * 1e7),
            int(alt * 1000),
            9999 if lost else 80,
            9999 if lost else 120,
            int(np.linalg.norm(self.vel[:2]) * self.speedup * 100),
            0,
            0 if lost else 12,
        )

    def _battery_status(self):
        level = self._battery_level()
        state = mav.MAV_BATTERY_CHARGE_STATE_OK
        if level < self.params["BAT_CRIT_THR"]:
            state = mav.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif level < self.params["BAT_LOW_THR"]:
            state = mav.MAV_BATTERY_CHARGE_STATE_LOW
        cell_mv = int(self._voltage(level) / 4 * 1000)
        return self._conn.mav.battery_status_encode(
            0,
            mav.MAV_BATTERY_FUNCTION_ALL,
            mav.MAV_BATTERY_TYPE_LIPO,
            2500,
            [cell_mv] * 4 + [65535] * 6,
            1500 if self.armed else 200,
            -1,
            -1,
            int(round(level * 100)),
            0,
            state,
        )

    def _mission_current_msg(self):
        total = len(self._missions[0])
        state = (
            mav.MISSION_STATE_NO_MISSION
            if total == 0
            else (mav.MISSION_STATE_ACTIVE if self.mode == "mission" else mav.MISSION_STATE_NOT_STARTED)
        )
        if total and self._mission_current >= total:
            state = mav.MISSION_STATE_COMPLETE
        return self._conn.mav.mission_current_encode(min(self._mission_current, max(total - 1, 0)), total, state, 0)


# -- command line --------------------------------------------------------------------------


def _floats(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if len(values) not in (2, 3) or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected X,Y or X,Y,Z in metres, got {text!r}")
    return values


def _fault_arg(text: str) -> Fault:
    try:
        return parse_fault(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _param_arg(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or name not in DEFAULT_PARAMS:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with NAME one of {', '.join(DEFAULT_PARAMS)}")
    try:
        return name, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"parameter {name}: {value!r} is not a number") from None


def add_sim_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the simulator's options (everything but the scene) to a parser."""
    fault_help = "; ".join(f"{k}: {v}" for k, v in FAULTS.items())
    parser.add_argument(
        "--url",
        required=True,
        help="MAVLink URL of the vehicle side: udpout://HOST:PORT sends to a ground station "
        "listening there (MAVSDK udpin://HOST:PORT, like PX4 SITL); udpin://HOST:PORT "
        "listens (the ground station uses udpout://); tcpin:// and tcpout:// also work",
    )
    parser.add_argument("--sysid", type=int, default=1, metavar="N", help="MAVLink system id (default 1)")
    parser.add_argument(
        "--start",
        type=_floats,
        metavar="X,Y[,Z]",
        help="start (home) position in map ENU metres, on the ground; default: the scene's start cell",
    )
    parser.add_argument(
        "--speedup",
        type=float,
        default=1.0,
        metavar="K",
        help="simulated seconds per wall second (default 1); the ground station sees a vehicle K times as fast",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the random packet loss (default 0)")
    parser.add_argument("--tlog", metavar="PATH", help="write a pymavlink .tlog of both directions to PATH")
    parser.add_argument(
        "--fault",
        type=_fault_arg,
        action="append",
        default=[],
        metavar="NAME[=V][@T]",
        help=f"fault active from the start, or T wall seconds after it; repeatable. {fault_help}. "
        "At run time type 'fault NAME[=V]', 'clear NAME|all' or 'status' on stdin",
    )
    parser.add_argument(
        "--param",
        type=_param_arg,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a vehicle parameter (repeatable): "
        + ", ".join(f"{k} ({v:g})" for k, v in DEFAULT_PARAMS.items()),
    )
    parser.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop after S wall seconds (default: run until interrupted or stdin says 'quit')",
    )


def sim_from_args(scene: Scene, args: argparse.Namespace, echo=None) -> SimVehicle:
    """Build a :class:`SimVehicle` from parsed :func:`add_sim_arguments` options."""
    try:
        return SimVehicle(
            scene,
            args.url,
            system_id=args.sysid,
            start=args.start,
            speedup=args.speedup,
            seed=args.seed,
            tlog=args.tlog,
            faults=args.fault,
            params=dict(args.param),
            echo=echo,
        )
    except ValueError as e:
        raise UrlError("sim", str(e)) from None


def _stdin_lines(sim: SimVehicle):
    try:
        fd = sys.stdin.fileno()
    except (AttributeError, OSError, ValueError):
        return
    pending = b""
    while not sim._stop.is_set():
        try:
            ready, _, _ = select.select([fd], [], [], 0.2)
            if not ready:
                continue
            chunk = os.read(fd, 4096)
        except OSError:
            return
        if not chunk:
            return
        pending += chunk
        while b"\n" in pending:
            line, pending = pending.split(b"\n", 1)
            yield line.decode(errors="replace")


def _stdin_control(sim: SimVehicle, out) -> None:
    """Read run-time commands from stdin: ``fault SPEC``, ``clear NAME``, ``status``,
    ``quit``. Replies are one line each (``status`` answers JSON).

    Reads the file descriptor directly (not ``sys.stdin``) and polls the stop flag, so
    the thread never holds the interpreter's stdin lock at exit."""
    for line in _stdin_lines(sim):
        words = line.split()
        if not words:
            continue
        try:
            if words[0] == "fault" and len(words) == 2:
                sim.inject(words[1])
            elif words[0] == "clear" and len(words) == 2:
                sim.clear(words[1])
            elif words[0] == "status":
                s = sim.state()
                out(
                    json.dumps(
                        {
                            "time": round(s.time, 3),
                            "position_enu": [round(v, 3) for v in s.position_enu],
                            "mode": s.mode,
                            "armed": s.armed,
                            "in_air": s.in_air,
                            "cell": list(s.cell),
                            "battery": round(s.battery, 3),
                            "tether_length": s.tether_length,
                            "tether_contacts": s.tether_contacts,
                            "tether_at_limit": s.tether_at_limit,
                            "collisions": [{"time": round(c.time, 3), "cell": list(c.cell)} for c in s.collisions],
                            "faults": list(s.faults),
                        }
                    )
                )
            elif words[0] == "quit":
                sim.stop()
                return
            else:
                out("error: commands are 'fault NAME[=V][@T]', 'clear NAME|all', 'status', 'quit'")
        except ValueError as e:
            out(f"error: {e}")


def run_cli(scene: Scene, args: argparse.Namespace) -> int:
    """Run the simulator in the foreground until interrupted, ``--duration`` or
    ``quit`` on stdin; print events on stdout. Returns the exit code."""
    import signal

    def out(text: str) -> None:
        print(text, flush=True)

    sim = sim_from_args(scene, args, echo=lambda t: out(f"[{time.strftime('%H:%M:%S')}] {t}"))
    home = ", ".join(f"{v:.2f}" for v in sim.home_enu)
    out(
        f"simulated vehicle {sim.system_id} on {args.url}: home (map ENU) {home}, "
        f"cell {list(sim.cell)}, speed-up {sim.speedup:g}"
    )
    previous = (
        signal.signal(signal.SIGTERM, lambda *_: sim.stop())
        if threading.current_thread() is threading.main_thread()
        else None
    )
    threading.Thread(target=_stdin_control, args=(sim, out), daemon=True).start()
    try:
        sim.run(args.duration)
    except KeyboardInterrupt:
        sim.stop()
    except OSError as e:
        raise UrlError("sim", f"cannot open {args.url}: {e}") from None
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    s = sim.state()
    out(f"stopped after {s.time:.1f} simulated s; collisions: {len(s.collisions)}")
    return 0


def main(argv=None) -> int:
    """``python -m vehicle.sim SCENE.json --url URL ...`` (a scene file; the
    ``vantage sim`` command also takes bundled scene names)."""
    from planner.errors import VantageError
    from planner.scene import scene_from_dict

    parser = argparse.ArgumentParser(prog="python -m vehicle.sim", description=__doc__.split("\n\n")[0])
    parser.add_argument("scene", help="scene file (vantage.scene/1 JSON)")
    add_sim_arguments(parser)
    args = parser.parse_args(argv)
    try:
        with open(args.scene) as f:
            scene = scene_from_dict(json.load(f))
        return run_cli(scene, args)
    except (OSError, json.JSONDecodeError) as e:
        print(f"{parser.prog}: error: cannot read {args.scene}: {e}", file=sys.stderr)
        return 2
    except VantageError as e:
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return e.exit_code


if __name__ == "__main__":
    sys.exit(main())
