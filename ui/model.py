"""What the console knows: the latest of every topic, decoded and checked, and nothing
about where it came from.

:class:`ConsoleModel` is fed ``(topic, payload)`` pairs by :meth:`ConsoleModel.apply`,
from the Zenoh client (ui/client.py) or directly by tests, and answers the questions the
widgets ask (which plan is on screen, where is the vehicle, how old is each topic). The
clock is injectable so that ages are deterministic in tests and snapshots.

Payloads are checked with the service's own schemas (:mod:`mission.protocol`): a message
the console cannot decode is logged as a refused message, never shown as data.

Example
-------
>>> m = ConsoleModel(clock=lambda: 0.0)
>>> m.apply("poi", b'{"format": "vantage.poi/1", "position": [1.0, 2.0]}')
True
>>> m.poi.position
(1.0, 2.0)
"""

from __future__ import annotations

import itertools
import json
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from mission import protocol

__all__ = ["ConsoleModel", "LogLine", "TOPICS", "OUTPUT_TOPICS", "SNAPSHOTS", "STALE_AFTER", "best_viewpoint_path"]

#: Topics the console subscribes to, under the vehicle prefix: the service's outputs,
#: the scene in force as the service republishes it (not the raw inputs, which may be
#: refused), and the external pose (the service does not republish it).
OUTPUT_TOPICS = ("scene", "plan", "state", "events")
TOPICS = ("pose",) + OUTPUT_TOPICS
#: Queryables asked once on connect, so that a console attaching late sees the scene and
#: the plan awaiting approval (docs/protocol.md).
SNAPSHOTS = ("scene", "plans")
#: Seconds without a state message after which the console says the data is stale
#: (the service publishes state at a steady rate, 5 Hz by default).
STALE_AFTER = 2.0
#: Largest payload the console decodes, bytes (plans of big maps are large).
MAX_BYTES = 16_000_000
_KIND = {"events": "event", "scene": "current_scene"}
#: Event kinds and words that make a log line stand out.
_FAULT_WORDS = ("fault", "fail", "error", "collision", "crash", "refused", "rejected", "lost", "down", "stale")


@dataclass
class LogLine:
    """One line of the events log."""

    time: float
    kind: str
    text: str
    level: str = "info"  # info, warn (rejected input, refused command), fault

    def matches(self, needle: str) -> bool:
        return not needle or needle.lower() in f"{self.kind} {self.text}".lower()


@dataclass
class ConsoleModel:
    """The console's view of one vehicle's mission.

    Parameters
    ----------
    clock : callable
        Seconds (monotonic); ages are measured with it. Tests pass a frozen clock.
    console_id : str
        Sent with every command so that other consoles see who approved.
    """

    clock: Callable[[], float]
    console_id: str = "console"
    connected_as: str | None = None  # "alice (authenticated)": shown in the health bar
    map_fields: dict | None = None
    poi: object = None
    rewards: np.ndarray | None = None
    pose: dict | None = None
    state: dict | None = None
    plans: dict = field(default_factory=dict)
    latest_plan_id: str | None = None
    service_alive: bool | None = None
    seen: dict = field(default_factory=dict)
    log: deque = field(default_factory=lambda: deque(maxlen=1000))
    revision: int = 0
    scene_seq: int = -1
    _scene: object = None
    _scene_key: tuple | None = None
    _scene_inputs: int = 0

    # -- feeding ----------------------------------------------------------------------------

    def apply(self, topic: str, raw: bytes | str | dict) -> bool:
        """Take one message of ``topic`` (bytes as received, or an already parsed dict).

        Returns whether it was accepted; a refused message becomes a ``warn`` log line
        naming the topic and the reason.
        """
        if isinstance(raw, str):
            raw = raw.encode()
        kind = _KIND.get(topic, topic)
        try:
            if isinstance(raw, dict):
                msg = raw
                protocol.validate(msg, protocol.SCHEMAS[kind])
            else:
                msg = protocol.decode_input(kind, bytes(raw), max_bytes=MAX_BYTES)
            self._take(topic, msg)
        except protocol.ProtocolError as e:
            self.note("refused", f"{topic}: {e}", level="warn")
            return False
        except (KeyError, ValueError, TypeError) as e:
            self.note("refused", f"{topic}: {e}", level="warn")
            return False
        self.seen[topic] = self.clock()
        self.revision += 1
        return True

    def _take(self, topic: str, msg: dict) -> None:
        if topic == "map":
            self.map_fields = protocol.map_from_payload(msg)
            self._scene_inputs += 1
        elif topic == "poi":
            self.poi = protocol.poi_from_payload(msg)
            self._scene_inputs += 1
        elif topic == "rewards":
            self.rewards = protocol.rewards_from_payload(msg)
            self._scene_inputs += 1
        elif topic == "pose":
            self.pose = msg
        elif topic == "state":
            self.state = msg
        elif topic == "scene":
            if msg["seq"] < self.scene_seq:
                return  # an answer to the connect query overtaken by a newer publication
            self.map_fields, self.poi, self.rewards = protocol.current_scene_from_payload(msg)
            self.scene_seq = msg["seq"]
            self._scene_inputs += 1
            for key in ("map", "poi", "rewards"):
                if msg[key] is not None:
                    self.seen[key] = self.clock()
        elif topic == "plan":
            self._take_plan(msg)
        elif topic == "plans":
            plans = protocol.plans_from_payload(msg)
            for plan in plans:
                self._take_plan(plan)
            if plans:  # the connect query's answer is news of the plan topic too (the health bar's age)
                self.seen["plan"] = self.clock()
        elif topic == "events":
            self._take_event(msg)

    def _take_plan(self, msg: dict) -> None:
        known = self.plans.get(msg["id"])
        if known is not None and known.get("time", 0.0) > msg.get("time", 0.0):
            return  # the connect query's answer arrived after a newer state of this plan
        self.plans[msg["id"]] = msg
        if known is None:
            self.latest_plan_id = msg["id"]
        while len(self.plans) > 50:
            self.plans.pop(next(iter(self.plans)))

    def _take_event(self, msg: dict) -> None:
        kind, data = msg["kind"], msg["data"]
        text = " ".join(f"{k}={_short(v)}" for k, v in data.items())
        lowered = f"{kind} {text}".lower()
        level = "info"
        if any(w in lowered for w in _FAULT_WORDS) or data.get("ok") is False:
            level = "fault" if any(w in lowered for w in ("fault", "fail", "collision", "crash", "error")) else "warn"
        self.log.append(LogLine(float(msg["time"]), kind, text, level))

    def note(self, kind: str, text: str, level: str = "info") -> None:
        """A line of the console's own (a reply, a refusal) in the events log."""
        self.log.append(LogLine(self.clock(), kind, text, level))
        self.revision += 1

    def set_alive(self, alive: bool) -> None:
        """The service's liveliness token appeared (True) or went away (False)."""
        if alive != self.service_alive:
            self.note("service", "service is up" if alive else "service is gone", level="info" if alive else "fault")
        if not alive:
            self.scene_seq = -1  # a restarted service counts its scene messages from 1 again
        self.service_alive = alive
        self.revision += 1

    # -- questions --------------------------------------------------------------------------

    @property
    def scene(self):
        """The scene the map shows (map + POI + rewards), or None before a valid map.

        Built with the service's own conversion so cell and world coordinates agree.
        """
        if self.map_fields is None:
            return None
        home = self.home_cell()
        key = (self._scene_inputs, home)
        if self._scene_key != key:
            self._scene_key = key
            # the vehicle's home as the service located it (the tether's anchor when the map
            # names none); before the service says, the map's start; a map without one gets a
            # placeholder only because a scene needs a start: the console draws no anchor there
            start = self.map_fields.get("start") or protocol._first_free(self.map_fields)
            if home is not None and self._fits(home):
                start = list(home)
            try:
                self._scene = protocol.scene_from_payload(self.map_fields, start=start, poi=self.poi,
                                                          rewards=self.rewards)
            except protocol.VantageError as e:  # e.g. rewards of another shape than the map
                self.note("refused", f"rewards do not fit the map: {e}", level="warn")
                self._scene = protocol.scene_from_payload(self.map_fields, start=start, poi=self.poi)
        return self._scene

    def _fits(self, cell) -> bool:
        """Whether ``cell`` is a free cell of the map on screen (a home from a state that
        came before a new map may not be)."""
        try:
            protocol.scene_from_payload(self.map_fields, start=list(cell))
        except protocol.VantageError:
            return False
        return True

    def home_cell(self) -> tuple[int, ...] | None:
        """The vehicle's home cell as the service located it (``state.home.cell``), or None."""
        cell = ((self.state or {}).get("home") or {}).get("cell")
        return tuple(int(c) for c in cell) if cell else None

    @property
    def plan(self) -> dict | None:
        """The plan on screen: the one awaiting approval if any, else the latest."""
        pending = (self.state or {}).get("pending_plan_id")
        if pending and pending in self.plans:
            return self.plans[pending]
        return self.plans.get(self.latest_plan_id)

    @property
    def approved_plan(self) -> dict | None:
        """The plan being flown (the state's ``plan_id``), if the console has it."""
        pid = (self.state or {}).get("plan_id")
        return self.plans.get(pid) if pid else None

    @property
    def vehicle(self) -> dict:
        return (self.state or {}).get("vehicle") or {}

    def vehicle_position(self) -> tuple | None:
        """Vehicle ENU position, metres: from the state's vehicle snapshot, else the pose topic."""
        v = self.vehicle
        pos = v.get("position") or v.get("position_enu")
        if pos is None and self.pose is not None:
            pos = self.pose["position"]
        return tuple(float(c) for c in pos) if pos is not None else None

    def tether_contacts(self) -> list[tuple[int, ...]] | None:
        """Cells of the tether's contact points from the state's vehicle snapshot (the
        service's model along the vehicle's track, ``tether_contacts_modelled``), anchor
        side first; None when the snapshot has none (no tether, older service). A contact
        on an obstacle corner is drawn in a free cell at that corner."""
        points = self.vehicle.get("tether_contacts_modelled")
        scene = self.scene
        if points is None or scene is None:
            return None
        return [_free_cell_at(scene, p) for p in points]

    def vehicle_yaw(self) -> float | None:
        """Heading, radians counter-clockwise from East."""
        v = self.vehicle
        yaw = v.get("yaw", v.get("yaw_enu"))
        if yaw is None and self.pose is not None:
            yaw = self.pose.get("yaw")
        return float(yaw) if yaw is not None else None

    def age(self, topic: str) -> float | None:
        t = self.seen.get(topic)
        return None if t is None else max(0.0, self.clock() - t)

    def banner(self) -> str | None:
        """The warning the operator must see, or None when all is well."""
        if self.service_alive is False:
            return "SERVICE GONE: no liveliness token; commands will not be answered"
        age = self.age("state")
        if age is None:
            return "WAITING FOR THE SERVICE: no state received yet"
        if age > STALE_AFTER:
            return f"STALE: no state for {age:.0f} s; what is shown may be out of date"
        return None

    def log_lines(self, needle: str = "") -> list[LogLine]:
        return [line for line in self.log if line.matches(needle)]

    def greedy(self) -> dict | None:
        """The comparison path to the single best viewpoint: the plan's ``greedy`` field
        when the service sends it (docs/console.md, proposal), else a shortest path the
        console finds itself on the map (reward only; its risk needs the service)."""
        plan = self.plan
        if plan and isinstance(plan.get("greedy"), dict):
            return plan["greedy"]
        scene = self.scene
        if scene is None or plan is None:
            return None
        start = tuple(plan["path"][0])
        path = best_viewpoint_path(scene.blocked, scene.viewpoint_quality, start, scene.connectivity)
        if path is None:
            return None
        q = scene.viewpoint_quality
        # the paper's discounting: the last cell counts fully, earlier ones by gamma per step
        n = len(path) - 1
        reward = sum(float(q[c]) * scene.gamma ** (n - k) for k, c in enumerate(path))
        return {"path": [list(c) for c in path], "reward": reward, "risk": None}


def best_viewpoint_path(blocked: np.ndarray, quality: np.ndarray, start, connectivity: int):
    """Shortest free path (breadth first, no blocked corner cut) from ``start`` to the cell
    of highest viewpoint quality, as a list of cells; None when it cannot be reached."""
    start = tuple(int(c) for c in start)
    ndim = blocked.ndim
    free = ~blocked
    if not _inside(start, blocked.shape) or not free[start]:
        return None
    order = np.argsort(-quality, axis=None)
    goal = tuple(int(c) for c in np.unravel_index(order[0], quality.shape))
    moves = [m for m in np.ndindex(*(3,) * ndim)]
    moves = [tuple(c - 1 for c in m) for m in moves]
    limit = {4: 1, 6: 1, 8: 2, 18: 2, 26: 3}.get(connectivity, 1)
    moves = [m for m in moves if 0 < sum(abs(c) for c in m) <= limit]
    parent = {start: None}
    frontier = deque([start])
    while frontier:
        cell = frontier.popleft()
        if cell == goal:
            break
        for m in moves:
            nxt = tuple(a + b for a, b in zip(cell, m))
            if nxt in parent or not _inside(nxt, blocked.shape) or not free[nxt]:
                continue
            if sum(abs(c) for c in m) > 1 and not _corners_free(free, cell, m):
                continue
            parent[nxt] = cell
            frontier.append(nxt)
    if goal not in parent:
        return None
    path = [goal]
    while parent[path[-1]] is not None:
        path.append(parent[path[-1]])
    return path[::-1]


def _corners_free(free: np.ndarray, cell, move) -> bool:
    """Every cell a diagonal move passes between is free (outside counts as blocked)."""
    for mask in np.ndindex(*(2,) * len(move)):
        side = tuple(a + (b if keep else 0) for a, b, keep in zip(cell, move, mask))
        if not _inside(side, free.shape) or not free[side]:
            return False
    return True


def _inside(cell, shape) -> bool:
    return all(0 <= c < n for c, n in zip(cell, shape))


def _short(value, n: int = 40) -> str:
    text = value if isinstance(value, str) else json.dumps(value, default=str)
    if isinstance(value, float) and math.isfinite(value):
        text = f"{value:.4g}"
    return text if len(text) <= n else text[: n - 3] + "..."


def _free_cell_at(scene, point) -> tuple[int, ...]:
    """The cell containing a map point, or, for a point on cell boundaries (an obstacle
    corner the tether wraps), the first free cell of those touching it."""
    rel = [(float(v) - o) / scene.resolution for v, o in zip(point[: scene.ndim], scene.origin_array)]
    choices = [sorted({math.floor(r + 0.5 - 1e-6), math.floor(r + 0.5 + 1e-6)}) for r in rel]
    cells = [tuple(c) for c in itertools.product(*choices)]
    inside = [c for c in cells if all(0 <= v < n for v, n in zip(c, scene.shape))]
    free = [c for c in inside if not scene.grid.is_blocked(c)]
    return (free or inside or cells)[0]
