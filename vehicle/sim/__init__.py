"""The simulated PX4-like tethered multicopter (see :mod:`vehicle.sim.core`)."""

from .core import (
    DEFAULT_PARAMS,
    FAULTS,
    PX4_MODES,
    Collision,
    Fault,
    SimState,
    SimVehicle,
    add_sim_arguments,
    main,
    mav,
    mavutil,
    parse_fault,
    pymavlink_url,
    run_cli,
    sim_from_args,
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
    "mav",
    "mavutil",
]
