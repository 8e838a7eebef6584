"""The mission state machine: which state may follow which, and nothing else.

The service decides *when* to move; this module only says whether a move is legal and
records it through a callback (the journal), so every transition is journaled and an
illegal one is a bug that raises at once. docs/mission.md has the diagram.
"""

from __future__ import annotations

from collections.abc import Callable

__all__ = ["STATES", "TRANSITIONS", "AIRBORNE_STATES", "MissionMachine", "IllegalTransition"]

STATES = (
    "idle", "planning", "awaiting_approval", "executing", "holding", "returning", "landing", "done", "failed",
)

#: state -> states it may move to
TRANSITIONS: dict[str, frozenset[str]] = {
    "idle": frozenset({"planning", "failed"}),
    "planning": frozenset({"awaiting_approval", "executing", "idle", "holding", "failed", "landing", "returning"}),
    "awaiting_approval": frozenset({"executing", "planning", "idle", "holding", "landing", "returning", "failed"}),
    "executing": frozenset({"holding", "planning", "returning", "landing", "failed"}),
    "holding": frozenset({"idle", "planning", "awaiting_approval", "executing", "returning", "landing", "failed"}),
    "returning": frozenset({"landing", "holding", "failed"}),
    "landing": frozenset({"done", "failed", "holding"}),
    "done": frozenset({"planning", "idle", "failed"}),
    "failed": frozenset({"planning", "idle", "holding", "landing", "returning"}),
}

#: States in which the vehicle may be in the air.
AIRBORNE_STATES = frozenset({"executing", "holding", "returning", "landing"})


class IllegalTransition(RuntimeError):
    """A transition the table does not allow (a bug in the service)."""


class MissionMachine:
    """The current state, moved only along :data:`TRANSITIONS`.

    Parameters
    ----------
    on_transition : callable
        ``on_transition(old, new, reason)``, called after each move (the journal).
    state : str
        Where to start (``idle``, or what a restart resumes in).
    """

    def __init__(self, on_transition: Callable[[str, str, str], None], state: str = "idle"):
        if state not in STATES:
            raise ValueError(f"unknown state {state!r}")
        self.state = state
        self.reason = ""
        self._on_transition = on_transition

    def resume(self, new: str, reason: str) -> None:
        """Start a restarted service in ``new`` whatever the journal's last state was
        (journaled like any transition; only for start-up)."""
        old, self.state, self.reason = self.state, new, reason
        self._on_transition(old, new, reason)

    def can(self, new: str) -> bool:
        return new in TRANSITIONS[self.state]

    def move(self, new: str, reason: str = "") -> None:
        """Move to ``new`` (a no-op when already there with the same reason)."""
        if new not in STATES:
            raise IllegalTransition(f"unknown state {new!r}")
        if new == self.state:
            if reason != self.reason:
                self.reason = reason
                self._on_transition(self.state, new, reason)
            return
        if new not in TRANSITIONS[self.state]:
            raise IllegalTransition(f"{self.state} -> {new} is not a legal transition ({reason})")
        old, self.state, self.reason = self.state, new, reason
        self._on_transition(old, new, reason)


def mermaid() -> str:
    """The transition table as a Mermaid state diagram (docs/mission.md quotes it)."""
    lines = ["stateDiagram-v2", "    [*] --> idle"]
    for src in STATES:
        for dst in sorted(TRANSITIONS[src], key=STATES.index):
            lines.append(f"    {src} --> {dst}")
    lines.append("    done --> [*]")
    return "\n".join(lines)
