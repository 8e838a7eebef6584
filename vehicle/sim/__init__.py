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

# Each name is loaded from its module at first use (PEP 562): the command line's options
# (cli.add_sim_arguments) must not load pymavlink and numpy for `--help`.
_EXPORTS = {
    "pymavlink_url": "..urls", "add_sim_arguments": ".cli", "main": ".cli", "run_cli": ".cli",
    "sim_from_args": ".cli", "SimState": ".core", "SimVehicle": ".core", "FAULTS": ".faults", "Fault": ".faults",
    "parse_fault": ".faults", "Collision": ".physics", "DEFAULT_PARAMS": ".params", "PX4_MODES": ".params",
}


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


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
