"""Errors the vehicle layer raises: one type per way a vehicle operation fails.

Every error names the ``step`` that failed (``"arm"``, ``"takeoff"``, ``"fly"``, ...)
and says why. The command line turns them into one stderr line and an exit code
(``vantage.cli``); the mission service turns them into replies and events.
"""

from __future__ import annotations

from planner.errors import VantageError

__all__ = [
    "VehicleError",
    "UrlError",
    "ConnectError",
    "NotReady",
    "CommandDenied",
    "CommandUnsupported",
    "CommandTimeout",
    "LinkLost",
    "FlightAborted",
    "Collision",
    "TetherLimit",
    "KeyFileError",
]


class VehicleError(VantageError):
    """A vehicle operation failed.

    Parameters
    ----------
    step : str
        What was being done, e.g. ``"arm"`` or ``"fly waypoint 3 of 9"``.
    reason : str
        Why it failed, in words an operator understands.

    The command line exits 1 (the operation did not succeed); 3 for the errors that mean
    nothing answered (:class:`ConnectError`, :class:`LinkLost`); 2 for a bad URL.
    """

    exit_code = 1

    def __init__(self, step: str, reason: str):
        self.step = step
        self.reason = reason
        super().__init__(f"{step}: {reason}")


class UrlError(VehicleError):
    """A MAVLink connection URL is malformed or uses an unsupported scheme."""

    exit_code = 2


class ConnectError(VehicleError):
    """No vehicle could be reached (nothing answered within the timeout)."""

    exit_code = 3


class NotReady(VehicleError):
    """The vehicle is connected but not ready (pre-arm checks, no local position)."""


class CommandDenied(VehicleError):
    """The vehicle answered a command with DENIED (or a similar refusal)."""


class CommandUnsupported(VehicleError):
    """The vehicle does not support a command."""


class CommandTimeout(VehicleError):
    """A command was not acknowledged, or its effect not seen, in time."""


class LinkLost(VehicleError):
    """The MAVLink link to the vehicle went silent."""

    exit_code = 3


class FlightAborted(VehicleError):
    """A flight stopped before its end: the vehicle left the commanded mode (failsafe,
    offboard timeout, low battery, position loss) or was disarmed."""


class Collision(FlightAborted):
    """The vehicle reported entering a blocked cell."""


class TetherLimit(FlightAborted):
    """The vehicle reported its tether at maximum length: it cannot go further."""


class KeyFileError(VehicleError):
    """A MAVLink signing key file is missing, unreadable or not 64 hex digits (bad input)."""

    exit_code = 2
