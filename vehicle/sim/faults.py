"""Faults the simulated vehicle can be told to have, and the set active in one vehicle."""

from __future__ import annotations

import math
import random
import time
from dataclasses import dataclass

__all__ = ["FAULTS", "Fault", "parse_fault", "FaultState"]

#: Fault names and what their value means.
FAULTS = {
    "link-drop": "seconds (wall) during which nothing is sent or received",
    "packet-loss": "percent of packets lost in each direction",
    "refuse-arm": "pre-arm checks fail: SYS_STATUS unhealthy, arming DENIED",
    "low-battery": "battery percent to report, 0-100 (default 12; below 15 warns, below 7 in flight returns)",
    "position-loss": "no position estimate: position messages stop; in flight, land",
}


@dataclass(frozen=True)
class Fault:
    """One fault: ``name`` (see :data:`FAULTS`), its ``value`` and an optional ``delay``
    in wall seconds before it takes effect."""

    name: str
    value: float | None = None
    delay: float = 0.0


def parse_fault(text: str) -> Fault:
    """Parse ``NAME[=VALUE][@DELAY]``, e.g. ``link-drop=3@10`` (drop the link for 3 s,
    10 s after start) or ``packet-loss=20``.

    Raises
    ------
    ValueError
        For an unknown fault or a bad number, naming the text.
    """
    spec, _, delay_text = text.partition("@")
    name, _, value_text = spec.partition("=")
    name = name.strip()
    if name not in FAULTS:
        raise ValueError(f"unknown fault {name!r}; known: {', '.join(FAULTS)}")
    try:
        value = float(value_text) if value_text else None
        delay = float(delay_text) if delay_text else 0.0
    except ValueError:
        raise ValueError(f"fault {text!r}: value and delay must be numbers") from None
    if name in ("link-drop", "packet-loss") and value is None:
        raise ValueError(f"fault {name} needs a value: {name}=N ({FAULTS[name]})")
    if value is not None and (not math.isfinite(value) or value < 0):
        raise ValueError(f"fault {text!r}: value must be a finite number >= 0")
    if name in ("packet-loss", "low-battery") and value is not None and value > 100:
        raise ValueError(f"fault {text!r}: {name} is a percentage in [0, 100]")
    if not math.isfinite(delay) or delay < 0:
        raise ValueError(f"fault {text!r}: delay must be >= 0 seconds")
    return Fault(name, value, delay)


class FaultState:
    """The faults of one vehicle: the active ones (``name in faults``,
    ``faults.get(name)`` for the value), the link drop (until a wall time), the ones
    waiting for their delay, and the seeded random packet loss.

    Wall times are :func:`time.monotonic` seconds.
    """

    def __init__(self, seed: int = 0):
        self._active: dict[str, float | None] = {}
        self._link_drop_until = 0.0
        self._pending: list[tuple[float, Fault]] = []
        self._rng = random.Random(seed)

    def __contains__(self, name: str) -> bool:
        return name in self._active

    def get(self, name: str) -> float | None:
        return self._active.get(name)

    def apply(self, f: Fault, now: float) -> bool:
        """Switch ``f`` on at wall time ``now``, or schedule it after its delay.
        Returns whether it took effect now."""
        if f.delay > 0:
            self._pending.append((now + f.delay, Fault(f.name, f.value)))
            return False
        if f.name == "link-drop":
            self._link_drop_until = now + float(f.value)
        elif f.name == "low-battery":
            self._active[f.name] = 12.0 if f.value is None else float(f.value)
        else:
            self._active[f.name] = f.value
        return True

    def clear(self, name: str) -> None:
        """Switch a fault off, and forget it if it is waiting (``"all"``: every fault)."""
        names = list(FAULTS) if name == "all" else [name]
        for n in names:
            self._active.pop(n, None)
            if n == "link-drop":
                self._link_drop_until = 0.0
        self._pending = [(t, f) for t, f in self._pending if f.name not in names]

    def due(self, now: float) -> list[Fault]:
        """The waiting faults whose time has come (removed from the waiting list)."""
        due = [f for t, f in self._pending if t <= now]
        if due:
            self._pending = [(t, f) for t, f in self._pending if t > now]
        return due

    def names(self) -> list[str]:
        """The names of the faults active now, the link drop included."""
        names = list(self._active)
        if self.link_down():
            names.append("link-drop")
        return names

    def link_down(self) -> bool:
        return time.monotonic() < self._link_drop_until

    def drops_packet(self) -> bool:
        """Whether the next packet (either direction) is lost: the link is down, or the
        random packet loss takes it."""
        if self.link_down():
            return True
        p = self._active.get("packet-loss")
        return p is not None and self._rng.random() * 100 < p
