"""What the simulated vehicle shares with PX4: mode numbers, parameters, sensor bits."""

from __future__ import annotations

from .._mavlink import mav

__all__ = ["PX4_MODES", "DEFAULT_PARAMS"]

from .params import DEFAULT_PARAMS, MAIN_AUTO, MAIN_OFFBOARD, PX4_MODES, SUB  # noqa: F401  (re-exported)

SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_GPS
)
PREARM = 0x10000000  # MAV_SYS_STATUS_PREARM_CHECK
FORCE_MAGIC = 21196  # ARM_DISARM param2 that skips checks
