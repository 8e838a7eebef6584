"""Every tunable of the risk model and the viewpoint reward, in one typed place.

Each field carries its default, its unit and a one-line meaning in ``metadata``; the
scene parser, ``docs/risk-model.md`` and the CLI help are checked against this module
(``tests/test_docs.py``). Lengths whose default scales with the grid are stored as
``None`` and resolved against the scene's resolution by :meth:`RiskConfig.resolved`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

__all__ = ["RiskConfig", "RewardConfig", "COMBINATIONS", "describe"]

COMBINATIONS = ("weighted", "probabilistic", "fuzzy")


def _resolved(config, resolution: float):
    updates = {}
    for f in dataclasses.fields(config):
        scale = f.metadata.get("scale")
        if scale is not None and getattr(config, f.name) is None:
            value = scale * resolution
            cap = f.metadata.get("cap")
            updates[f.name] = value if cap is None else min(value, cap)
    return dataclasses.replace(config, **updates)


def _f(default, unit, doc, scale=None, cap=None):
    """A field; ``scale``: its default is ``scale x resolution`` (at most ``cap``)."""
    return field(default=default, metadata={"unit": unit, "doc": doc, "scale": scale, "cap": cap})


@dataclass(frozen=True)
class RiskConfig:
    """Weights and thresholds of the explicit risk model (see docs/risk-model.md)."""

    combination: str = _f("weighted", "-", "how state and path risk combine: weighted | probabilistic | fuzzy")
    # state elements
    w_prox: float = _f(2.0, "-", "weight of proximity in the state risk")
    w_vis: float = _f(1.0, "-", "weight of visibility in the state risk")
    d_min: float | None = _f(None, "m", "distance to the nearest obstacle at which proximity risk is 1", 0.5)
    d_safe: float | None = _f(None, "m", "distance from which proximity risk is 0", 3.0)
    v_poor: float | None = _f(None, "m", "mean free view length at which visibility risk is 1", 1.0)
    v_good: float | None = _f(None, "m", "mean free view length from which visibility risk is 0 (ray cap)", 8.0)
    w_alt: float = _f(0.0, "-", "weight of altitude (closeness to the floor or ceiling) in the state risk; 0: off")
    # capped: a coarse grid's default must not break the 120 m limit of the explicit values
    alt_min: float | None = _f(None, "m", "clearance from the floor or the ceiling at which altitude risk is 1", 0.5,
                               cap=60.0)
    alt_safe: float | None = _f(None, "m", "clearance from the floor and the ceiling from which altitude risk is 0",
                                3.0, cap=120.0)
    # path elements
    turns_ref: float = _f(10.0, "turns", "number of turns at which turn risk saturates at 1")
    length_ref: float | None = _f(None, "m", "path length at which length risk saturates at 1", 40.0)
    contacts_ref: float = _f(3.0, "contacts", "number of tether contact points at which contact risk saturates at 1")
    w_turn: float = _f(1.0, "-", "weight of turns in the path risk")
    w_len: float = _f(1.0, "-", "weight of length in the path risk")
    w_tlen: float = _f(1.0, "-", "weight of tether length in the path risk (tethered scenes only)")
    w_tcp: float = _f(2.0, "-", "weight of tether contact points in the path risk (tethered scenes only)")
    # combination
    w_state: float = _f(1.0, "-", "weighted: weight w_S of the integrated state risk S")
    w_path: float = _f(5.0, "-", "weighted: weight w_P of the path risk r_path")
    risk_floor: float = _f(0.05, "-", "risk of doing nothing; keeps utility finite")
    state_hazard: float = _f(0.02, "1/cell", "probabilistic: failure probability per cell travelled at state risk 1")
    path_hazard: float = _f(0.3, "-", "probabilistic: failure probability at path risk 1, split by path weights")
    # fuzzy: membership functions of the path elements ("e is risky": 0 up to lo, 1 from hi)
    fuzzy_turns_lo: float = _f(1.0, "turns", "fuzzy: turns up to which the path is not tortuous at all")
    fuzzy_turns_hi: float = _f(8.0, "turns", "fuzzy: turns from which the path is fully tortuous")
    fuzzy_length_lo: float = _f(0.0, "m", "fuzzy: path length up to which length is no risk")
    fuzzy_length_hi: float | None = _f(None, "m", "fuzzy: path length from which length is fully risky", 40.0)
    fuzzy_tlen_lo: float = _f(0.25, "x max_length", "fuzzy: tether length up to which the tether is no risk")
    fuzzy_tlen_hi: float = _f(1.0, "x max_length", "fuzzy: tether length from which the tether is fully risky")
    fuzzy_tcp_lo: float = _f(0.0, "contacts", "fuzzy: contact points up to which contacts are no risk")
    fuzzy_tcp_hi: float = _f(2.0, "contacts", "fuzzy: contact points from which contacts are fully risky")
    # fuzzy: the rule base's input terms (low, medium, high peak at 0, mid, high)
    fuzzy_state_mid: float = _f(2.5, "risk-cells", "fuzzy: integrated state risk S at which S is 'medium'")
    fuzzy_state_high: float = _f(5.0, "risk-cells", "fuzzy: integrated state risk S at which S is 'high'")
    fuzzy_path_mid: float = _f(0.5, "-", "fuzzy: path risk P at which P is 'medium' (P is 'high' at 1)")
    # fuzzy: the output terms (Sugeno singletons), risk above risk_floor
    fuzzy_low: float = _f(2.5, "risk", "fuzzy: output 'low', above risk_floor")
    fuzzy_medium: float = _f(5.0, "risk", "fuzzy: output 'medium', above risk_floor")
    fuzzy_high: float = _f(8.0, "risk", "fuzzy: output 'high', above risk_floor")
    fuzzy_very_high: float = _f(12.0, "risk", "fuzzy: output 'very high', above risk_floor")

    def resolved(self, resolution: float) -> RiskConfig:
        """A copy with every resolution-scaled default filled in (metres)."""
        return _resolved(self, resolution)

    def validate(self) -> list[tuple[str, str]]:
        """Problems as ``(field, message)`` pairs; empty when the config is usable.
        Call on a :meth:`resolved` config."""
        problems = []
        if self.combination not in COMBINATIONS:
            problems.append(("combination", f"must be one of {', '.join(COMBINATIONS)}, got {self.combination!r}"))
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "combination":
                continue
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                problems.append((f.name, f"must be a finite number, got {value!r}"))
            elif value < 0:
                problems.append((f.name, f"must be >= 0, got {value!r}"))
        if problems:
            return problems
        for name in ("turns_ref", "length_ref", "contacts_ref", "risk_floor"):
            if getattr(self, name) <= 0:
                problems.append((name, f"must be > 0, got {getattr(self, name)!r}"))
        if self.d_safe <= self.d_min:
            problems.append(("d_safe", f"must be greater than d_min ({self.d_min}), got {self.d_safe}"))
        if self.v_good <= self.v_poor:
            problems.append(("v_good", f"must be greater than v_poor ({self.v_poor}), got {self.v_good}"))
        if self.alt_safe <= self.alt_min:
            problems.append(("alt_safe", f"must be greater than alt_min ({self.alt_min}), got {self.alt_safe}"))
        from .scene import MAX_ALTITUDE  # scene imports this module; by call time both are loaded

        for name in ("alt_min", "alt_safe"):
            if getattr(self, name) > MAX_ALTITUDE:
                problems.append((name, f"must be <= {MAX_ALTITUDE:g} m (the highest flight altitude), "
                                 f"got {getattr(self, name)!r}"))
        if self.w_prox + self.w_vis + self.w_alt <= 0:
            problems.append(("w_prox", "w_prox + w_vis + w_alt must be > 0"))
        for name in ("state_hazard", "path_hazard"):
            if getattr(self, name) >= 1:
                problems.append((name, f"must be < 1, got {getattr(self, name)!r}"))
        problems += self._fuzzy_problems()
        return problems

    def _fuzzy_problems(self) -> list[tuple[str, str]]:
        """The fuzzy fields' own checks (docs/risk-model.md, "fuzzy"); checked whatever the
        combination, so a scene is not valid for one and broken for another."""
        problems = []
        for element in ("turns", "length", "tlen", "tcp"):
            lo, hi = f"fuzzy_{element}_lo", f"fuzzy_{element}_hi"
            if getattr(self, hi) <= getattr(self, lo):
                problems.append((hi, f"must be greater than {lo} ({getattr(self, lo)}), got {getattr(self, hi)}"))
        if self.fuzzy_state_mid <= 0:
            problems.append(("fuzzy_state_mid", f"must be > 0, got {self.fuzzy_state_mid!r}"))
        elif self.fuzzy_state_high <= self.fuzzy_state_mid:
            problems.append(("fuzzy_state_high", f"must be greater than fuzzy_state_mid ({self.fuzzy_state_mid}), "
                             f"got {self.fuzzy_state_high}"))
        if not 0 < self.fuzzy_path_mid < 1:
            problems.append(("fuzzy_path_mid", f"must be in (0, 1), got {self.fuzzy_path_mid!r}"))
        # the output scale must be convex: each step at least the one below it (the proof
        # of monotonicity needs it; docs/risk-model.md)
        prev_name, prev, prev_step = "risk_floor", 0.0, 0.0
        for name in ("fuzzy_low", "fuzzy_medium", "fuzzy_high", "fuzzy_very_high"):
            value = getattr(self, name)
            step = value - prev
            if step < prev_step - 1e-9 * max(1.0, abs(value)):  # rounding is no violation
                problems.append((name, f"must be at least {prev + prev_step!r} (each output step at least the one "
                                 f"below it: {prev_name} + {prev_step!r}), got {value!r}"))
                break
            prev_name, prev, prev_step = name, value, step
        return problems


#: Default view-angle preference: (angle in degrees between the POI's facing and the
#: direction POI -> viewpoint, score). 90 degrees is a side view of the action.
DEFAULT_ANGLE_TABLE = ((0.0, 0.35), (45.0, 0.75), (90.0, 1.0), (135.0, 0.7), (180.0, 0.3))


@dataclass(frozen=True)
class RewardConfig:
    """Viewpoint quality from a point of interest (see docs/risk-model.md, "Reward")."""

    near: float | None = _f(None, "m", "preferred viewing band starts at this distance from the POI", 3.0)
    far: float | None = _f(None, "m", "preferred viewing band ends at this distance", 7.0)
    falloff: float | None = _f(None, "m", "quality falls linearly to 0 over this distance outside the band", 4.0)
    angle_table: tuple = _f(DEFAULT_ANGLE_TABLE, "deg, -", "view-angle preference against the POI facing")

    def resolved(self, resolution: float) -> RewardConfig:
        """A copy with every resolution-scaled default filled in (metres)."""
        return _resolved(self, resolution)


def describe(cls) -> list[tuple[str, object, str, str]]:
    """``(name, default, unit, doc)`` for every field, resolution-scaled defaults shown
    as ``"<k> x resolution"``."""
    rows = []
    for f in dataclasses.fields(cls):
        scale = f.metadata.get("scale")
        default = f"{scale:g} x resolution" if scale is not None else f.default
        if scale is not None and f.metadata.get("cap") is not None:
            default += f", at most {f.metadata['cap']:g}"
        rows.append((f.name, default, f.metadata.get("unit", ""), f.metadata.get("doc", "")))
    return rows
