"""The error hierarchy every Vantage layer raises.

Each error says what was wrong and where. The command line maps them to exit codes
in one place (``vantage.cli``); the service maps them to replies and events.
"""

__all__ = ["VantageError", "SceneError", "PlanningError", "PlanningBudgetExceeded", "InfeasiblePath", "ExportError"]


class VantageError(Exception):
    """Base of every error Vantage raises on purpose.

    ``exit_code`` is what the command line exits with when this error ends a command.
    """

    exit_code = 1


class SceneError(VantageError, ValueError):
    """A scene (file, payload or arrays) is malformed.

    Parameters
    ----------
    field : str
        Dotted path of the offending field, e.g. ``"tether.anchor"``.
    message : str
        What is wrong with it, naming the value.
    """

    exit_code = 2

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


class PlanningError(VantageError):
    """A planner was asked something it cannot answer (unknown name, bad option)."""

    exit_code = 2


class PlanningBudgetExceeded(PlanningError):
    """A planning job would take, or took, more than its budget (labels or seconds);
    the message says which budget and its value."""


class InfeasiblePath(VantageError):
    """A path cannot be flown: it leaves the grid, enters a blocked cell, cuts a corner,
    revisits a cell or would pull the tether beyond its maximum length."""

    exit_code = 2


class ExportError(VantageError):
    """A plan cannot be written as asked (an unknown format, a file that cannot be
    written); the message names the file and the reason."""

    exit_code = 2
