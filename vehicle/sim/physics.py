"""The simulated vehicle's flight: guidance per mode, a PX4-like position controller,
the point-mass dynamics, the ground, the tether's stop and collisions.

The controller (:func:`velocity_step`) is a pure function. :class:`Flight` is the
part of :class:`~vehicle.sim.core.SimVehicle` that steps the vehicle: a mixin rather
than a collaborator because every mode change, mission step and failsafe it makes
changes the state the command handlers and the telemetry read (mode, armed, target),
and that state is the vehicle's one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._mavlink import mav
from ..frames import geodetic_to_ned, ned_to_enu, wrap_angle

__all__ = ["Collision", "velocity_step", "Flight"]

DT = 0.02  # physics step, simulated seconds


@dataclass(frozen=True)
class Collision:
    """The vehicle entered a blocked (or off-map) cell at simulated time ``time`` (s)."""

    time: float
    cell: tuple[int, ...]
    position_enu: tuple[float, float, float]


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


def velocity_step(params: dict, speed_limit: float, landing: bool, pos, vel, yaw: float, target, v_ff, yaw_target, dt):
    """One step of the position controller, PX4-like.

    A sqrt controller per axis (``MPC_XY_P``, braking at half the acceleration
    limits) plus the velocity feed-forward ``v_ff``, a fixed descent while
    ``landing``, the horizontal ``speed_limit`` and the vertical and acceleration
    limits of ``params`` (:data:`~vehicle.sim.px4.DEFAULT_PARAMS`); yaw turns towards
    ``yaw_target`` at ``MPC_YAWRAUTO_MAX``. NED, metres and simulated seconds.

    Returns ``(velocity, yaw, yaw_rate)``.
    """
    p = params
    gain = p["MPC_XY_P"]
    err = target - pos
    d_xy = float(np.linalg.norm(err[:2]))
    v_des = np.zeros(3)
    if d_xy > 1e-9:
        v_des[:2] = err[:2] / d_xy * _sqrt_speed(d_xy, gain, 0.5 * p["MPC_ACC_HOR"])
    v_des[2] = math.copysign(_sqrt_speed(abs(err[2]), gain, 0.5 * p["MPC_ACC_UP_MAX"]), err[2])
    if v_ff is not None:
        v_des = v_des + v_ff
    if landing:
        v_des[2] = p["MPC_LAND_SPEED"]
    v_des[:2] = _limit(v_des[:2], speed_limit)
    v_des[2] = min(max(v_des[2], -p["MPC_Z_VEL_MAX_UP"]), p["MPC_Z_VEL_MAX_DN"])
    dv = v_des - vel
    dv[:2] = _limit(dv[:2], p["MPC_ACC_HOR"] * dt)
    dv[2] = min(max(dv[2], -p["MPC_ACC_UP_MAX"] * dt), p["MPC_ACC_UP_MAX"] * dt)
    vel = vel + dv
    rate = math.radians(p["MPC_YAWRAUTO_MAX"])
    if yaw_target is None:
        return vel, yaw, 0.0
    e = wrap_angle(yaw_target - yaw)
    step = max(-rate * dt, min(rate * dt, e))
    return vel, wrap_angle(yaw + step), step / dt


class Flight:
    """Stepping the vehicle (mixed into :class:`~vehicle.sim.core.SimVehicle`)."""

    def _step(self, dt: float, now: float) -> None:
        self.sim_time += dt
        if self.armed:
            self._battery_step(dt)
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
            self.vel, self.yaw, self.yaw_rate = velocity_step(
                self.params, self._speed_limit, self.mode == "land",
                self.pos, self.vel, self.yaw, target, v_ff, yaw_target, dt,
            )  # fmt: skip
        self._move(self.pos + self.vel * dt, target)
        self._update_cell()
        if self.armed and self.on_ground:
            self._auto_disarm(now)

    def _battery_step(self, dt: float) -> None:
        p = self.params
        self.battery = max(0.0, self.battery - p["BAT_DRAIN"] * dt)
        level = self._battery_level()
        if level < p["BAT_LOW_THR"] and not self._low_battery_warned:
            self._low_battery_warned = True
            self._statustext(mav.MAV_SEVERITY_WARNING, "Low battery level! Return advised")
        if level < p["BAT_CRIT_THR"] and not self.on_ground and self.mode not in ("return", "land"):
            self._statustext(mav.MAV_SEVERITY_CRITICAL, "Critical battery level! Executing RTL")
            self._set_mode("return")

    def _move(self, new: np.ndarray, target: np.ndarray) -> None:
        """Go to ``new`` (NED) unless the ground or the tether stops the vehicle."""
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
            new, self.vel, reached = self._tether.limit(new, self.pos, self.vel)
            if reached:
                max_len = self._tether.max_length
                self._statustext(mav.MAV_SEVERITY_WARNING, f"Tether at maximum length {max_len:.2f} m: stopped")
        self.pos = new
        if grounded and not self.on_ground:
            self._landed_since = self.sim_time
            self._event("landed")
        self.on_ground = grounded
        if not grounded:
            self._landed_since = None
            self._armed_since = None

    def _auto_disarm(self, now: float) -> None:
        # PX4's land detector and auto-disarm (Commander): after a take-off, landed
        # for COM_DISARM_LAND in any mode disarms (<= 0 disables it), except on the
        # ground in the middle of a mission; before one, COM_DISARM_PRFLT does.
        p = self.params
        landed_for = self.sim_time - self._landed_since if self._landed_since is not None else None
        amid_mission = self.mode == "mission" and self._mission_current < len(self._missions[0])
        landed_long = landed_for is not None and p["COM_DISARM_LAND"] > 0 and landed_for >= p["COM_DISARM_LAND"]
        if landed_long and not amid_mission:
            self._disarm("landed")
        elif (
            self._armed_since is not None
            and self.mode not in ("takeoff", "mission")
            and now - self._armed_since >= p["COM_DISARM_PRFLT"]
        ):
            self._disarm("no takeoff")

    # -- guidance ------------------------------------------------------------------------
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
        self._send(self._port.mav.mission_item_reached_encode(self._mission_current))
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

    # -- the world -----------------------------------------------------------------------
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
            self._tether.moved(previous, cell)
