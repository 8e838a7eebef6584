"""The simulated vehicle: :class:`SimVehicle`, its life cycle, its loop and its
vehicle logic (arming, modes, battery, failsafes, faults).

The jobs live beside it: the wire in :mod:`~vehicle.sim.transport`, faults in
:mod:`~vehicle.sim.faults`, the MAVLink handlers in :mod:`~vehicle.sim.handlers`,
flight (guidance, controller, dynamics) in :mod:`~vehicle.sim.physics`, the tether in
:mod:`~vehicle.sim.tether` and the outgoing stream in :mod:`~vehicle.sim.telemetry`.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass

import numpy as np

from planner.scene import Scene

from .._mavlink import mav
from ..frames import GeoOrigin, ned_to_enu, scene_home_enu
from .faults import FAULTS, Fault, FaultState, parse_fault
from .handlers import Handlers, Setpoint, Transfer
from .physics import DT, Collision, Flight
from .px4 import DEFAULT_PARAMS
from .telemetry import Telemetry
from .tether import SimTether
from .transport import MavlinkPort

__all__ = ["SimState", "SimVehicle"]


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


def _home(scene: Scene, start) -> tuple[float, float, float]:
    if start is None:
        home = np.asarray(scene_home_enu(scene))
    else:
        home = np.asarray(start, dtype=np.float64)
        if home.shape not in ((2,), (3,)):
            raise ValueError(f"start must be 2 or 3 coordinates, got {list(home)!r}")
    home = np.concatenate([home, [0.0]]) if len(home) == 2 else home
    return tuple(float(v) for v in home)


def _geo_of_home(scene: Scene, home_enu) -> GeoOrigin:
    """Home's geodetic position: through the scene's ``geo`` reference when it has one."""
    if scene.geo is None:
        return GeoOrigin()
    from planner.geo import enu_to_geodetic

    lat, lon, alt = (float(v) for v in enu_to_geodetic(np.asarray(home_enu, dtype=np.float64), scene.geo))
    return GeoOrigin(lat, lon, alt)


class SimVehicle(Handlers, Flight, Telemetry):
    """The simulated vehicle. Start it with :meth:`start` (background thread) or
    :meth:`run` (this thread); stop it with :meth:`stop`. Thread-safe.

    Parameters
    ----------
    scene : Scene
        The world (occupancy, resolution, tether).
    url : str or list of str
        Where to talk: ``udpout://HOST:PORT`` sends to a ground station listening there
        (as PX4 SITL does); ``udpin://HOST:PORT`` listens for one. Several URLs are
        several links: telemetry goes to all, an answer to the link its request came on.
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
    geo_origin : GeoOrigin, optional
        Geodetic position of home. Default: where the scene's ``geo`` reference puts
        home (so the vehicle's GPS places it in the map, as a real one's would), else
        PX4 SITL's usual home.
    echo : callable, optional
        Called with a line of text for each event (the command line prints them).
    gcs_sysid : int, optional
        The one ground-station system id allowed to change the vehicle (MAVSDK is 245).
        From any other system only reading is answered (heartbeats, telemetry,
        parameter and mission reads, message requests); a command is DENIED with a
        STATUSTEXT naming the sender, everything else that changes the vehicle is
        dropped. A guard against a second ground station taking over by mistake, not
        authentication: a system id is whatever the sender writes in its packets.
    signing_key : bytes, optional
        32-byte MAVLink 2 signing key: the vehicle signs every packet and drops every
        packet without a valid signature (see :mod:`vehicle.signing`).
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
        gcs_sysid: int | None = None,
        signing_key: bytes | None = None,
    ):
        if not (math.isfinite(speedup) and speedup > 0):
            raise ValueError(f"speedup must be > 0, got {speedup!r}")
        if not 1 <= int(system_id) <= 254:
            raise ValueError(f"system id must be in 1..254, got {system_id!r}")
        if gcs_sysid is not None and not 1 <= int(gcs_sysid) <= 255:
            raise ValueError(f"gcs sysid must be in 1..255, got {gcs_sysid!r}")
        self.scene = scene
        self.urls = [url] if isinstance(url, str) else list(url)
        self.url = self.urls[0]
        self.gcs_sysid = None if gcs_sysid is None else int(gcs_sysid)
        self.system_id = int(system_id)
        self.speedup = float(speedup)
        self.seed = seed
        self.params = dict(DEFAULT_PARAMS)
        for k, v in (params or {}).items():
            if k not in self.params:
                raise ValueError(f"unknown parameter {k!r}; known: {', '.join(self.params)}")
            self.params[k] = float(v)
        self._echo = echo
        #: Map ENU position of the local NED origin (home, on the ground).
        self.home_enu = _home(scene, start)
        self.geo = geo_origin or _geo_of_home(scene, self.home_enu)
        self._faults = FaultState(seed)
        self._initial_faults = [parse_fault(f) if isinstance(f, str) else f for f in faults]
        self._port = MavlinkPort(self.urls, self.system_id, self._faults, tlog, signing_key)
        self._lock = threading.RLock()
        self._control: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._init_flight()
        self.cell = self._cell_of(self.pos)
        if scene.grid.is_blocked(self.cell):
            raise ValueError(f"start position {self.home_enu} is in blocked cell {list(self.cell)}")
        self._tether = SimTether(scene, self.home_enu, self.cell) if scene.tether is not None else None
        # protocols
        self._missions: dict[int, list] = {0: [], 1: [], 2: []}
        self._mission_current = 0
        self._upload: Transfer | None = None
        self._intervals: dict[int, float] = {}
        self._last_sent: dict[int, float] = {}
        self._boot_wall = 0.0
        self._heartbeat_now = False
        self._peers: set[tuple[int, int]] = set()
        self._rx_link: int | None = None  # the link of the message being handled
        self._refused_said: dict[int, float] = {}  # sender sysid -> wall time of its last STATUSTEXT
        #: Messages refused by the ``gcs_sysid`` guard.
        self.refused = 0

    def _init_flight(self) -> None:
        """The vehicle at rest on the ground at home (local NED, simulated units)."""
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
        self._setpoint: Setpoint | None = None
        self.setpoints_received = 0
        self._low_battery_warned = False
        self._crashed = False  # collided: accepts nothing but land until disarmed

    @property
    def packets_sent(self) -> int:
        """Packets sent."""
        return self._port.packets_sent

    @property
    def packets_lost(self) -> int:
        """Packets not sent because of a link drop or packet loss."""
        return self._port.packets_lost

    @property
    def tether_at_limit(self) -> bool:
        """Whether the tether is at its maximum length, holding the vehicle."""
        return self._tether is not None and self._tether.at_limit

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
            raise RuntimeError(f"simulated vehicle did not start on {', '.join(self.urls)}") from self._error
        return self

    def wait_ready(self, timeout: float | None = None) -> bool:
        """Wait until the MAVLink port is open and the starting faults are in force (True),
        or the vehicle failed to start or ``timeout`` s passed (False)."""
        return self._ready.wait(timeout) and self._error is None

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the loop, close the port and the log; idempotent."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    @property
    def stopping(self) -> bool:
        """Whether :meth:`stop` was called (or the run's duration is over)."""
        return self._stop.is_set()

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

    def sync(self, timeout: float = 5.0) -> bool:
        """Wait until the loop has taken every fault command given before this call (they
        are queued for the loop); False when it did not within ``timeout`` s (stopped)."""
        if self._thread is None and not self._ready.is_set():
            return True  # not running: nothing is queued for a loop
        done = threading.Event()
        self._control.put(("sync", done))
        return done.wait(timeout)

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
            tether = self._tether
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
                tether_length=tether.length(self.pos) if tether is not None else None,
                tether_contacts=tether.contacts() if tether is not None else None,
                tether_at_limit=self.tether_at_limit,
                collisions=tuple(self.collisions),
                faults=tuple(sorted(self._faults.names())),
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
            self._port.close()

    def _open(self) -> None:
        self._port.open()
        self._boot_wall = time.monotonic()
        for f in self._initial_faults:
            self._apply_fault(f, self._boot_wall)

    def _loop(self) -> None:
        start_wall = time.monotonic()
        while not self._stop.is_set():
            self._drain_control()
            self._port.wait(0.004)
            self._receive_all()
            now = time.monotonic()
            target = (now - start_wall) * self.speedup
            with self._lock:
                while self.sim_time + DT <= target:
                    self._step(DT, now)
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
                    self._apply_fault(arg, now)
                elif action == "clear":
                    self._faults.clear(arg)
                elif action == "sync":
                    arg.set()

    def _receive_all(self) -> None:
        for link, msg in self._port.receive():
            if msg.get_type() == "HEARTBEAT":
                peer = (msg.get_srcSystem(), msg.get_srcComponent())
                if peer not in self._peers:
                    # answer a new ground station at once rather than at the next 1 Hz beat
                    self._peers.add(peer)
                    self._heartbeat_now = True
            target = getattr(msg, "target_system", 0)
            if target not in (0, self.system_id):
                continue
            with self._lock:
                self._rx_link = link
                try:
                    if self._allowed(msg):
                        self._handle(msg)
                finally:
                    self._rx_link = None

    #: What any system may send when ``gcs_sysid`` is set: nothing that changes the vehicle.
    _READ_ONLY = frozenset({
        "HEARTBEAT", "PING", "TIMESYNC", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ",
        "MISSION_REQUEST_LIST", "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK",
    })  # fmt: skip
    _READ_ONLY_COMMANDS = frozenset({mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES})

    def _allowed(self, msg) -> bool:
        """The ``gcs_sysid`` guard: whether ``msg`` may be handled; a refused command is
        answered DENIED, and the refusal said in a STATUSTEXT (at most every 2 s per
        sender)."""
        sender = msg.get_srcSystem()
        if self.gcs_sysid is None or sender == self.gcs_sysid:
            return True
        kind = msg.get_type()
        command = getattr(msg, "command", None) if kind in ("COMMAND_LONG", "COMMAND_INT") else None
        if kind in self._READ_ONLY or command in self._READ_ONLY_COMMANDS:
            return True
        self.refused += 1
        what = f"command {command}" if command is not None else kind
        log_text = f"{what} from system {sender} refused: only system {self.gcs_sysid} may command"
        now = time.monotonic()
        if now - self._refused_said.get(sender, -math.inf) >= 2.0:  # a setpoint stream must not flood
            self._refused_said[sender] = now
            self._event(log_text)
            self._statustext(mav.MAV_SEVERITY_WARNING, f"Sysid {sender} refused: only GCS sysid {self.gcs_sysid}")
        if command is not None:
            self._ack(msg, mav.MAV_RESULT_DENIED)
        elif kind == "MISSION_COUNT" or kind == "MISSION_CLEAR_ALL":
            self._mission_ack((sender, msg.get_srcComponent()), mav.MAV_MISSION_DENIED,
                              getattr(msg, "mission_type", 0))
        return False

    def _send(self, msg) -> None:
        """Send on every link."""
        self._port.send(msg)

    def _reply(self, msg) -> None:
        """Send on the link of the message being handled (every link outside a handler)."""
        self._port.send(msg, self._rx_link)

    # -- faults and events -------------------------------------------------------------
    def _apply_fault(self, f: Fault, now: float) -> None:
        if not self._faults.apply(f, now):
            return  # after its delay
        if f.name == "low-battery":
            self._low_battery_warned = False
        if f.name == "position-loss":
            self._statustext(mav.MAV_SEVERITY_CRITICAL, "Navigation failure: no position estimate")
        self._event(f"fault {f.name}" + (f"={f.value:g}" if f.value is not None else "") + " active")

    def _event(self, text: str) -> None:
        if self._echo is not None:
            self._echo(text)

    def _statustext(self, severity: int, text: str) -> None:
        self._event(f"statustext: {text}")
        self._send(self._port.mav.statustext_encode(severity, text.encode()[:50]))

    def _wall_timers(self, now: float) -> None:
        for f in self._faults.due(now):
            self._apply_fault(f, now)
        if self.mode == "offboard":
            sp = self._setpoint
            if sp is None or now - sp.wall > self.params["COM_OF_LOSS_T"]:
                self._statustext(mav.MAV_SEVERITY_CRITICAL, "Failsafe: offboard signal lost, holding")
                self._set_mode("hold")
        self._upload_timers(now)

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
