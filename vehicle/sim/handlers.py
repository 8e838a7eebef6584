"""The simulated vehicle's MAVLink handlers: commands (arm, take-off, modes, message
requests...), offboard setpoints, the parameter protocol and the mission protocol.

:class:`Handlers` is mixed into :class:`~vehicle.sim.core.SimVehicle`; a message of
type ``KIND`` goes to ``_on_kind``. A mixin rather than a collaborator: every handler
reads or changes the vehicle's one state (mode, armed, parameters, missions).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from .._mavlink import mav
from .px4 import FORCE_MAGIC, MAIN_AUTO, MAIN_OFFBOARD, SUB

__all__ = ["Handlers"]

log = logging.getLogger("vehicle.sim")

_A, _D, _U = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED, mav.MAV_RESULT_UNSUPPORTED


@dataclass
class Setpoint:
    """The last offboard setpoint: NED metres, metres per simulated second, rad NED, and
    the wall time it arrived."""

    position: np.ndarray | None
    velocity: np.ndarray | None
    yaw: float | None
    wall: float


@dataclass
class Transfer:
    """A mission upload in progress."""

    mission_type: int
    count: int
    peer: tuple[int, int]
    link: int | None = None
    items: list = field(default_factory=list)
    last_request: float = 0.0
    retries: int = 0


def _param_id(msg) -> str:
    return msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode()


class Handlers:
    """Answers to what a ground station sends (mixed into the vehicle)."""

    def _handle(self, msg) -> None:
        handler = getattr(self, f"_on_{msg.get_type().lower()}", None)
        if handler is not None:
            handler(msg)

    def _ack(self, msg, result: int, reason: str | None = None) -> None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        log.debug("command %d from %d/%d -> result %d %s", msg.command, *src, result, reason or "")
        if reason:
            severity = mav.MAV_SEVERITY_WARNING if result != _A else mav.MAV_SEVERITY_INFO
            self._statustext(severity, reason)
        self._reply(self._port.mav.command_ack_encode(msg.command, result, 0, 0, *src))

    # -- commands ------------------------------------------------------------------------
    def _on_command_long(self, msg) -> None:
        self._command(msg, [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7])

    def _on_command_int(self, msg) -> None:
        self._command(msg, [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z])

    _COMMANDS = {
        mav.MAV_CMD_COMPONENT_ARM_DISARM: "_cmd_arm_disarm",
        mav.MAV_CMD_NAV_TAKEOFF: "_cmd_takeoff",
        mav.MAV_CMD_NAV_LAND: "_cmd_land",
        mav.MAV_CMD_NAV_RETURN_TO_LAUNCH: "_cmd_return",
        mav.MAV_CMD_DO_SET_MODE: "_cmd_set_mode",
        mav.MAV_CMD_MISSION_START: "_cmd_mission_start",
        mav.MAV_CMD_REQUEST_MESSAGE: "_cmd_request_message",
        mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: "_cmd_request_message",
        mav.MAV_CMD_SET_MESSAGE_INTERVAL: "_cmd_message_interval",
        mav.MAV_CMD_DO_CHANGE_SPEED: "_cmd_change_speed",
        mav.MAV_CMD_DO_SET_HOME: "_cmd_set_home",
    }

    def _command(self, msg, p) -> None:
        """Run COMMAND_LONG / COMMAND_INT ``msg`` with its seven parameters ``p``."""
        name = self._COMMANDS.get(msg.command)
        if name is None:
            self._ack(msg, _U)
            return
        getattr(self, name)(msg, p)

    def _cmd_arm_disarm(self, msg, p) -> None:
        force = p[1] == FORCE_MAGIC
        if p[0] == 1:
            problem = None if force else self._prearm_problem()
            if problem:
                self._ack(msg, _D, f"Arming denied: {problem}")
                return
            if not self.armed:
                self._arm()
            self._ack(msg, _A)
            return
        if self.armed and not self.on_ground and not force:
            self._ack(msg, _D, "Disarming denied: not landed")
            return
        self._disarm("commanded")
        self._ack(msg, _A)

    def _cmd_takeoff(self, msg, p) -> None:
        if not self.armed:
            self._ack(msg, _D, "Takeoff denied: disarmed")
            return
        if "position-loss" in self._faults:
            self._ack(msg, _D, "Takeoff denied: no position estimate")
            return
        alt = self.params["MIS_TAKEOFF_ALT"]
        if p[6] is not None and math.isfinite(p[6]):
            alt = float(p[6]) - self.geo.altitude  # AMSL on the wire
        self._takeoff_alt = max(alt, 0.05)
        self._set_mode("takeoff")
        self._ack(msg, _A)

    def _cmd_land(self, msg, p) -> None:
        if not self.armed:
            self._ack(msg, _D, "Land denied: disarmed")
            return
        self._set_mode("land")
        self._ack(msg, _A)

    def _cmd_return(self, msg, p) -> None:
        self._mode_request(msg, "return")

    def _cmd_mission_start(self, msg, p) -> None:
        self._mode_request(msg, "mission")

    def _cmd_set_mode(self, msg, p) -> None:
        main = int(p[1]) if math.isfinite(p[1]) else 0
        sub = int(p[2]) if math.isfinite(p[2]) else 0
        if main == MAIN_OFFBOARD:
            self._mode_request(msg, "offboard")
        elif main == MAIN_AUTO and sub in SUB.values():
            self._mode_request(msg, next(n for n, s in SUB.items() if s == sub))
        else:
            self._ack(msg, _U, f"Mode {main}.{sub} not supported by this vehicle")

    def _cmd_request_message(self, msg, p) -> None:
        if msg.command == mav.MAV_CMD_REQUEST_MESSAGE and math.isfinite(p[0]):
            msg_id = int(p[0])
        else:
            msg_id = mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION
        builder = self._builders().get(msg_id)
        if builder is None:
            self._ack(msg, _D)
            return
        self._ack(msg, _A)
        self._reply(builder())

    def _cmd_message_interval(self, msg, p) -> None:
        msg_id = int(p[0]) if math.isfinite(p[0]) else -1
        if msg_id not in self._builders():
            self._ack(msg, _D)
            return
        interval = p[1]
        if interval == -1:
            self._intervals[msg_id] = math.inf
        elif interval == 0 or not math.isfinite(interval):
            self._intervals.pop(msg_id, None)
        else:
            self._intervals[msg_id] = max(interval / 1e6, 0.02)
        self._ack(msg, _A)

    def _cmd_change_speed(self, msg, p) -> None:
        speed = p[1]
        if math.isfinite(speed) and speed > 0:
            self._speed_limit = min(speed / self.speedup, self.params["MPC_XY_VEL_MAX"])
        elif speed == -1:
            self._speed_limit = self.params["MPC_XY_VEL_MAX"]
        self._ack(msg, _A)

    def _cmd_set_home(self, msg, p) -> None:
        self._ack(msg, _D, "Changing home is not supported: home is the map's start")

    def _mode_request(self, msg, name: str) -> None:
        problem = self._mode_problem(name)
        if problem:
            self._ack(msg, _D, f"{name.capitalize()} denied: {problem}")
            return
        if name != self.mode:
            self._set_mode(name)
        self._ack(msg, _A)

    def _mode_problem(self, name: str) -> str | None:
        if self._crashed and name != "land":
            return "the vehicle crashed and is landing"
        if "position-loss" in self._faults and name in ("offboard", "hold", "mission", "return", "takeoff"):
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

    # -- offboard, ping, time ------------------------------------------------------------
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
        self._setpoint = Setpoint(position, velocity, yaw, time.monotonic())
        self.setpoints_received += 1

    def _on_ping(self, msg) -> None:
        if msg.target_system == 0:
            self._reply(self._port.mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()))

    def _on_timesync(self, msg) -> None:
        if msg.tc1 == 0:
            self._reply(self._port.mav.timesync_encode(time.monotonic_ns(), msg.ts1))

    # -- parameters ----------------------------------------------------------------------
    def _on_param_request_list(self, msg) -> None:
        for k, name in enumerate(self.params):
            self._send_param(name, k, reply=True)

    def _on_param_request_read(self, msg) -> None:
        names = list(self.params)
        pid = _param_id(msg)
        if msg.param_index >= 0 and msg.param_index < len(names):
            self._send_param(names[msg.param_index], msg.param_index, reply=True)
        elif pid in self.params:
            self._send_param(pid, names.index(pid), reply=True)

    def _on_param_set(self, msg) -> None:
        pid = _param_id(msg)
        if pid not in self.params:
            return  # PX4 ignores unknown parameters (the requester times out)
        value = float(msg.param_value)
        if math.isfinite(value):
            self.params[pid] = value
            if pid == "MPC_XY_VEL_MAX":
                self._speed_limit = value
        self._send_param(pid, list(self.params).index(pid))  # a change goes to every link, as in PX4

    def _send_param(self, name: str, index: int, reply: bool = False) -> None:
        msg = self._port.mav.param_value_encode(
            name.encode(), self.params[name], mav.MAV_PARAM_TYPE_REAL32, len(self.params), index
        )
        (self._reply if reply else self._send)(msg)

    # -- missions (vehicle side) ---------------------------------------------------------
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
        self._upload = Transfer(mt, msg.count, peer, self._rx_link)
        self._request_item()

    def _request_item(self) -> None:
        up = self._upload
        up.last_request = time.monotonic()
        self._port.send(
            self._port.mav.mission_request_int_encode(up.peer[0], up.peer[1], len(up.items), up.mission_type), up.link
        )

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

    def _upload_timers(self, now: float) -> None:
        """Ask again for a mission item not received within 0.5 wall seconds; give up
        after ten times."""
        up = self._upload
        if up is None or now - up.last_request <= 0.5:
            return
        up.retries += 1
        if up.retries > 10:
            cancelled = self._port.mav.mission_ack_encode(
                *up.peer, mav.MAV_MISSION_OPERATION_CANCELLED, up.mission_type
            )
            self._port.send(cancelled, up.link)
            self._upload = None
        else:
            self._request_item()

    def _on_mission_request_list(self, msg) -> None:
        mt = getattr(msg, "mission_type", 0)
        items = self._missions.get(mt, [])
        self._reply(self._port.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), len(items), mt))

    def _on_mission_request_int(self, msg) -> None:
        mt = getattr(msg, "mission_type", 0)
        items = self._missions.get(mt, [])
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if not 0 <= msg.seq < len(items):
            self._mission_ack(peer, mav.MAV_MISSION_INVALID_SEQUENCE, mt)
            return
        it = items[msg.seq]
        current = int(it.seq == self._mission_current)
        self._reply(
            self._port.mav.mission_item_int_encode(
                *peer, it.seq, it.frame, it.command, current, it.autocontinue,
                it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z, mt,
            )  # fmt: skip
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
        self._reply(self._port.mav.mission_ack_encode(peer[0], peer[1], result, mission_type))

    def _send_mission_current(self) -> None:
        self._send(self._mission_current_msg())
