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

The package is split by job: :mod:`.core` (the vehicle, its loop and logic),
:mod:`.transport` (the port and its packet loss), :mod:`.faults`, :mod:`.handlers`
(MAVLink commands, parameters, missions), :mod:`.physics` (guidance, controller,
dynamics), :mod:`.tether`, :mod:`.telemetry` (the outgoing stream), :mod:`.px4` (modes
and parameters) and :mod:`.cli` (the command line and its stdin loop).
"""

from ..urls import pymavlink_url
from .cli import add_sim_arguments, main, run_cli, sim_from_args
from .core import SimState, SimVehicle
from .faults import FAULTS, Fault, parse_fault
from .physics import Collision
from .px4 import DEFAULT_PARAMS, PX4_MODES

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
