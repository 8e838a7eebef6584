"""The restart: reading the journal back (:func:`read_back`).

What the service finds (the last scene, the plans and their states, the path flown since
a take-off without a landing) is returned as a :class:`Resumed`;
:meth:`MissionService._resume` makes it the service's state and resumes in a safe state.

An entry that cannot be parsed or re-validated (an older version journaled an infinite
reward, a blob was lost in a recovery...) is skipped with a ``resume_warning`` naming it:
a bad entry must never stop the service from starting, which under systemd would be a
restart loop with the vehicle maybe in the air.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from planner.errors import VantageError

from .. import protocol as P
from .scene import build_base, derive_scene


@dataclasses.dataclass
class Resumed:
    """What the journal holds of the service's state at its last stop."""

    map_fields: dict | None = None
    map_hash: str | None = None
    poi: object = None
    rewards: np.ndarray | None = None
    base: object = None  #: the map's Scene (built once here; None without a map)
    plans: dict[str, dict] = dataclasses.field(default_factory=dict)  #: id -> plan payload, state as journaled
    plan_objects: dict[str, object] = dataclasses.field(default_factory=dict)
    flown: list[tuple[float, float, float]] = dataclasses.field(default_factory=list)  #: the way out
    track: list[tuple[float, float, float]] = dataclasses.field(default_factory=list)  #: every point flown, in order
    landed: bool = True  #: no take-off since the last landing (or none at all)


def read_back(journal, record) -> Resumed:
    """Read the service's state back from ``journal``; ``record(kind, data)`` journals a
    ``resume_warning`` for each entry skipped."""
    found = Resumed()
    _read_scene(journal, record, found)
    _read_plans(journal, record, found)
    _read_flown(journal, record, found)
    return found


def _skip(record, entry, what: str, error) -> None:
    if type(error) is KeyError:  # a blob (or a field) the journal does not have
        reason = f"{error.args[0]!r} is missing from the journal"
    elif isinstance(error, (VantageError, KeyError)):
        reason = str(error)
    else:
        reason = f"{type(error).__name__}: {error}"
    record("resume_warning", {"seq": entry["seq"], "kind": entry["kind"], "skipped": what,
                              "reason": entry.get("error") or reason})


def _data_of(entry) -> dict:
    if not isinstance(entry["data"], dict):
        raise ValueError("the entry's data is not a JSON object")
    return entry["data"]


def _read_scene(journal, record, found: Resumed) -> None:
    """The last ``scene`` entry, its map and rewards from their blobs: what was accepted
    then must still be a scene now, or the service starts with no scene."""
    scene = journal.last("scene")
    if scene is None:
        return
    try:
        d = _data_of(scene)
        map_fields = journal.blob(d["map"]) if d.get("map") else None
        rewards = np.array(journal.blob(d["rewards"]), dtype=np.float64) if d.get("rewards") else None
        poi = P.poi_from_payload(d["poi"]) if d.get("poi") else None
        if rewards is not None and not np.isfinite(rewards).all():
            raise ValueError("the rewards hold a non-finite number")
        base = None
        if map_fields is not None:  # what was accepted then must still be a scene now
            base = build_base(map_fields)
            derive_scene(base, map_fields, poi=poi, rewards=rewards, max_cells=10**9)
    except Exception as e:  # whatever is wrong with it: start without a scene
        _skip(record, scene, "the last scene: the service starts with no scene", e)
        return
    found.map_fields, found.map_hash, found.base = map_fields, d.get("map"), base
    found.rewards, found.poi = rewards, poi


def _read_plans(journal, record, found: Resumed) -> None:
    """Every plan this version can still publish and fly, in its last journaled state."""
    for e in journal.entries("plan"):
        try:
            msg = P.upgrade_plan({k: v for k, v in _data_of(e).items() if k != "planning_s"})
            plan = P.plan_from_payload(msg)[0]
        except Exception as err:  # not a plan this version can publish or fly
            _skip(record, e, f"plan {e['data'].get('id') if isinstance(e['data'], dict) else '?'}", err)
            continue
        found.plans[msg["id"]] = msg
        found.plan_objects[msg["id"]] = plan
    for e in journal.entries("plan_state"):
        d = e["data"] if isinstance(e["data"], dict) else {}
        if d.get("id") in found.plans and d.get("state") in P.PLAN_STATES:
            found.plans[d["id"]]["state"] = d["state"]


def _read_flown(journal, record, found: Resumed) -> None:
    """Whether the vehicle landed after its last take-off and, if not, the path it flew
    since (after a landing the flown path no longer matters: see docs/mission.md)."""
    takeoff = journal.last("takeoff")
    if takeoff is None:
        return
    found.landed = any(isinstance(e["data"], dict) and e["data"].get("to") in ("done", "idle")
                       for e in journal.entries("state", since=takeoff["seq"]))
    if found.landed:
        return
    for e in journal.entries("progress", since=takeoff["seq"]):
        try:
            point = tuple(float(v) for v in _data_of(e)["position"])
            if len(point) != 3 or not all(math.isfinite(v) for v in point):
                raise ValueError(f"position {point} is not three finite numbers")
        except Exception as err:  # a waypoint the return path cannot use
            _skip(record, e, "a flown waypoint", err)
            continue
        if e["data"].get("returning"):
            from .link import returned_to

            returned_to(found.flown, found.track, point)
        else:
            found.flown.append(point)
            found.track.append(point)
