"""What the simulated vehicle sends by itself: the messages a PX4 vehicle streams
(HEARTBEAT, positions, attitude, states, battery, mission progress, the tether's
NAMED_VALUE_FLOATs), each encoded from the vehicle's state, at PX4's default rates or
the ones a ground station asked for.

:class:`Telemetry` is mixed into :class:`~vehicle.sim.core.SimVehicle`: a mixin
rather than a collaborator because each encoder reads most of the vehicle's state.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .._mavlink import mav
from ..frames import ned_to_geodetic
from .px4 import PREARM, PX4_MODES, SENSORS

__all__ = ["Telemetry"]

_TETHER = -1  # key of the tether values in the last-sent times
#: Horizontal accuracy the simulated GPS reports (GPS_RAW_INT ``h_acc``, millimetres): an
#: RTK-class fix, so that the service may place the vehicle in the map from it.
_GPS_H_ACC_MM = 20


class Telemetry:
    """Encoding and scheduling the outgoing stream (mixed into the vehicle)."""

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
    _POSITIONS = (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)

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

    def _due(self, now: float) -> list[int]:
        """The message ids whose period has passed (marked sent at ``now``)."""
        if self._heartbeat_now:
            self._heartbeat_now = False
            self._last_sent[mav.MAVLINK_MSG_ID_HEARTBEAT] = -math.inf
        due = []
        for msg_id, period in self._PERIODS.items():
            period = self._intervals.get(msg_id, period)
            if now - self._last_sent.get(msg_id, -math.inf) >= period:
                self._last_sent[msg_id] = now
                due.append(msg_id)
        return due

    def _send_periodic(self, now: float) -> None:
        with self._lock:
            due = self._due(now)
            since = now - self._last_sent.get(_TETHER, -math.inf)
            tether_due = self._tether is not None and since >= self._TETHER_PERIOD
            if tether_due:
                self._last_sent[_TETHER] = now
            builders = self._builders()
            lost = "position-loss" in self._faults
            msgs = [builders[msg_id]() for msg_id in due if not (lost and msg_id in self._POSITIONS)]
            if tether_due:
                msgs.extend(self._tether_values())
        for m in msgs:
            self._send(m)

    def _tether_values(self) -> list:
        t = self._boot_ms()
        enc = self._port.mav.named_value_float_encode
        return [
            enc(t, b"TETH_LEN", self._tether.length(self.pos)),
            enc(t, b"TETH_CP", float(self._tether.contacts())),
            enc(t, b"TETH_MAX", self._tether.max_length),
            enc(t, b"TETH_LIM", float(self._tether.at_limit)),
        ]

    def _boot_ms(self) -> int:
        return int((time.monotonic() - self._boot_wall) * 1000) & 0xFFFFFFFF

    # -- encoders ------------------------------------------------------------------------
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
        return self._port.mav.heartbeat_encode(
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
        return self._port.mav.autopilot_version_encode(
            caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5600, 0x56414E54 + self.system_id
        )

    def _home_position(self):
        lat, lon, alt = self.geo.latitude, self.geo.longitude, self.geo.altitude
        return self._port.mav.home_position_encode(
            round(lat * 1e7), round(lon * 1e7), round(alt * 1000), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0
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
        return self._port.mav.extended_sys_state_encode(mav.MAV_VTOL_STATE_UNDEFINED, self._landed_state())

    def _sys_status(self):
        present = SENSORS | PREARM
        health = present
        if "position-loss" in self._faults:
            health &= ~mav.MAV_SYS_STATUS_SENSOR_GPS
        if self._prearm_problem() is not None:
            health &= ~PREARM
        level = self._battery_level()
        return self._port.mav.sys_status_encode(
            present, present, health, 200, int(self._voltage(level) * 1000), int(150 if self.armed else 20),
            int(round(level * 100)), 0, 0, 0, 0, 0, 0,
        )  # fmt: skip

    @staticmethod
    def _voltage(level: float) -> float:
        return 4 * (3.5 + 0.7 * level)  # 4S pack

    def _attitude(self):
        # tilt follows horizontal acceleration loosely; only yaw matters to Vantage
        return self._port.mav.attitude_encode(
            self._boot_ms(), 0.0, 0.0, self.yaw, 0.0, 0.0, self.yaw_rate * self.speedup
        )

    def _local_position(self):
        v = self.vel * self.speedup
        return self._port.mav.local_position_ned_encode(self._boot_ms(), *map(float, self.pos), *map(float, v))

    def _global_position(self):
        lat, lon, alt = ned_to_geodetic(self.pos, self.geo)
        v = self.vel * self.speedup
        hdg = int(math.degrees(self.yaw) % 360 * 100)
        return self._port.mav.global_position_int_encode(
            self._boot_ms(), round(lat * 1e7), round(lon * 1e7), round(alt * 1000), round(-self.pos[2] * 1000),
            int(v[0] * 100), int(v[1] * 100), int(v[2] * 100), hdg,
        )  # fmt: skip

    def _gps_raw(self):
        lost = "position-loss" in self._faults
        lat, lon, alt = ned_to_geodetic(self.pos, self.geo)
        fix = mav.GPS_FIX_TYPE_NO_FIX if lost else mav.GPS_FIX_TYPE_3D_FIX
        return self._port.mav.gps_raw_int_encode(
            int(time.time() * 1e6), fix, 0 if lost else round(lat * 1e7), 0 if lost else round(lon * 1e7),
            int(alt * 1000), 9999 if lost else 80, 9999 if lost else 120,
            int(np.linalg.norm(self.vel[:2]) * self.speedup * 100), 0, 0 if lost else 12,
            0, 0 if lost else _GPS_H_ACC_MM, 0 if lost else 2 * _GPS_H_ACC_MM,
        )  # fmt: skip

    def _battery_status(self):
        level = self._battery_level()
        state = mav.MAV_BATTERY_CHARGE_STATE_OK
        if level < self.params["BAT_CRIT_THR"]:
            state = mav.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif level < self.params["BAT_LOW_THR"]:
            state = mav.MAV_BATTERY_CHARGE_STATE_LOW
        cell_mv = int(self._voltage(level) / 4 * 1000)
        return self._port.mav.battery_status_encode(
            0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 2500, [cell_mv] * 4 + [65535] * 6,
            1500 if self.armed else 200, -1, -1, int(round(level * 100)), 0, state,
        )  # fmt: skip

    def _mission_current_msg(self):
        total = len(self._missions[0])
        if total == 0:
            state = mav.MISSION_STATE_NO_MISSION
        elif self._mission_current >= total:
            state = mav.MISSION_STATE_COMPLETE
        else:
            state = mav.MISSION_STATE_ACTIVE if self.mode == "mission" else mav.MISSION_STATE_NOT_STARTED
        seq = min(self._mission_current, max(total - 1, 0))
        return self._port.mav.mission_current_encode(seq, total, state, 0)
