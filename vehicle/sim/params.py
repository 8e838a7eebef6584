"""PX4's mode numbers and the simulated vehicle's parameters: plain data, importable with
nothing else loaded (``vantage sim --help`` lists the parameters)."""

from __future__ import annotations

__all__ = ["PX4_MODES", "DEFAULT_PARAMS", "MAIN_AUTO", "MAIN_OFFBOARD", "SUB"]

MAIN_AUTO, MAIN_OFFBOARD = 4, 6
#: AUTO sub-modes by our mode names.
SUB = {"takeoff": 2, "hold": 3, "mission": 4, "return": 5, "land": 6}

#: Our mode names -> PX4 custom_mode (main << 16 | sub << 24).
PX4_MODES = {name: (MAIN_AUTO << 16) | (sub << 24) for name, sub in SUB.items()}
PX4_MODES["offboard"] = MAIN_OFFBOARD << 16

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
    "COM_OF_LOSS_T": 1.0,  # offboard setpoint timeout, WALL seconds (PX4's default, commander_params.yaml)
    "COM_DISARM_LAND": 2.0,  # auto-disarm after landing, s
    "COM_DISARM_PRFLT": 10.0,  # auto-disarm when armed but not taking off, WALL seconds
    "BAT_LOW_THR": 0.15,  # low battery warning, fraction
    "BAT_CRIT_THR": 0.07,  # critical battery: return (failsafe), fraction
    "BAT_DRAIN": 0.0008,  # battery use while armed, fraction per s (about 20 min)
}
