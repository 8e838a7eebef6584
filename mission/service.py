"""The mission service: Zenoh scene in, replanning on change, approval, flight out.

One asyncio loop owns all state. Zenoh callbacks (their own threads) hand bytes to the
loop with ``call_soon_threadsafe``; command queries wait for the loop's answer.
Planning runs in a worker (process or thread) and only the latest request's result is
used. Every decision is journaled (:mod:`mission.journal`) before it is published on
``events``. docs/mission.md describes the behaviour, docs/protocol.md the wire.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import dataclasses
import hashlib
import logging
import math
import multiprocessing
import time
import uuid

import numpy as np

from planner.errors import SceneError, VantageError

from . import protocol as P
from .config import ServiceConfig, parse_policy, zenoh_config_json
from .journal import Journal
from .machine import AIRBORNE_STATES, MissionMachine

__all__ = ["MissionService", "TetherTrack", "plan_job"]

log = logging.getLogger(__name__)


#: The POI's viewpoint quality per cell for the last few (map, POI, reward tunables),
#: kept in the worker between jobs. Its line-of-sight test is about 2/3 of planning a
#: 100x100 map, and a replan on the same map and POI (the vehicle left its plan, a
#: ``replan`` command, a restart, a tether change) needs the same values again. A new map
#: or POI misses: nothing about the previous map is reused for it.
_QUALITY_CACHE: collections.OrderedDict[str, np.ndarray] = collections.OrderedDict()
_QUALITY_CACHE_SIZE = 4


def _quality_key(scene) -> str | None:
    """What the POI-derived viewpoint quality depends on, hashed; None when the scene
    gives its rewards (or has no POI)."""
    if scene.rewards is not None or scene.poi is None:
        return None
    h = hashlib.sha256(np.ascontiguousarray(scene.blocked, dtype=bool).tobytes())
    h.update(repr((scene.blocked.shape, float(scene.resolution), tuple(scene.origin_array.tolist()),
                   float(scene.altitude), scene.poi, scene.reward_config)).encode())
    return h.hexdigest()


def plan_job(scene_data: dict, algorithm: str, max_cells: int, *, greedy: bool = True):
    """Plan a scene given as ``vantage.scene/1`` data (runs in the worker).

    Returns
    -------
    (Plan, Plan or None)
        The plan, and with ``greedy`` the minimum-risk path to the single best viewpoint
        on the same problem (:func:`planner.greedy_plan`, the operator's comparison);
        None when there is none (no reward anywhere, unreachable, or not asked).
    """
    from planner import PlanningError, Problem, greedy_plan, plan_scene, scene_from_dict

    t0 = time.perf_counter()
    scene = scene_from_dict(scene_data, max_cells=max_cells)
    key = _quality_key(scene)
    quality = _QUALITY_CACHE.get(key) if key is not None else None
    if quality is not None:
        _QUALITY_CACHE.move_to_end(key)
        scene = dataclasses.replace(scene, rewards=quality)  # the same values, without the line of sight
    elif key is not None:
        _QUALITY_CACHE[key] = scene.viewpoint_quality
        while len(_QUALITY_CACHE) > _QUALITY_CACHE_SIZE:
            _QUALITY_CACHE.popitem(last=False)
    problem = Problem(scene)
    plan = plan_scene(scene, algorithm, problem=problem)
    plan.evaluation = None  # not needed across the border, and heavy to pickle
    plan.stats["service_planning_s"] = time.perf_counter() - t0
    plan.stats["viewpoint_quality"] = "cached" if quality is not None else "computed"
    comparison = None
    if greedy:
        t1 = time.perf_counter()
        try:
            comparison = greedy_plan(problem)
        except PlanningError:  # e.g. the best viewpoint is beyond the tether: no comparison
            comparison = None
        if comparison is not None:
            comparison.evaluation = None
        plan.stats["greedy_s"] = time.perf_counter() - t1
    return plan, comparison


def _warm_up(algorithm: str) -> bool:
    """Plan a tiny scene once, so that compiled planners are compiled before the first map."""
    tiny = {"format": "vantage.scene/1", "resolution": 1.0, "occupancy": ["...", ".#.", "..."], "start": [0, 0],
            "connectivity": 8, "rewards": [[0, 0, 0], [0, 0, 0], [0, 0, 1]]}
    plan_job(tiny, algorithm, 100)
    return True


class TetherTrack:
    """Where the tether touches obstacles, as the service's model sees it: the taut-tether
    model (:mod:`planner.tether`, the one the planner and the simulator use) stepped along
    the cells the vehicle passes, from what the service knows of its track.

    Modelled, not measured: the vehicle reports only the count and the length
    (``TETH_CP``, ``TETH_LEN``). A vehicle seen every 0.2 s (the state rate) moves a cell
    or two at a time; the cells in between are filled in on a straight line.

    Parameters
    ----------
    scene : planner.scene.Scene
        The map in force (its ``tether`` must not be None).
    route : list of tuple of int
        Cells the vehicle went through so far, from its home; the last one is where it is.
    """

    def __init__(self, scene, route):
        from planner.tether import TetherModel

        t = scene.tether
        self.scene = scene
        self.model = TetherModel(scene.blocked, scene.resolution, tuple(t.anchor), float(t.max_length))
        self.cell = tuple(int(c) for c in route[0])
        given = [self.model.index(c) for c in t.contacts] if self.cell == tuple(scene.start) else []
        self.stack = self.model.initial(self.model.index(self.cell), given)
        for cell in route[1:]:
            self.move(cell)

    def move(self, cell) -> None:
        """The vehicle is now in ``cell``; cells outside the grid or blocked are skipped
        (the tether stays as it was at the last free cell, as in the simulator)."""
        cell = tuple(int(c) for c in cell)
        for nxt in _cells_between(self.cell, cell)[1:]:
            if not all(0 <= c < n for c, n in zip(nxt, self.scene.shape)) or self.scene.grid.is_blocked(nxt):
                continue
            self.stack = self.model.step(self.stack, self.model.index(self.cell), self.model.index(nxt))
            self.cell = nxt

    def contact_points(self) -> list[list[float]]:
        """The contact points, anchor side first, as map ENU positions (metres)."""
        return [[float(v) for v in self.scene.cell_to_world(self.model.cell(u))] for u in self.stack[1:]]

    def length(self, height: float = 0.0) -> float:
        """Taut length from the anchor through the contacts to the vehicle's cell, metres.

        In a 2-D scene the anchor stands on the floor and the walls are vertical, so a
        vehicle ``height`` metres up needs ``hypot(length in the plane, height)``, as the
        simulator measures it; a 3-D scene's cells already carry the height."""
        planar = float(self.model.length(self.stack, self.model.index(self.cell)))
        return math.hypot(planar, height) if self.scene.ndim == 2 else planar


class MissionService:
    """The service. ``await service.run(stop_event)``; everything it opens is closed
    when ``run`` returns, in reverse order.

    Parameters
    ----------
    config : ServiceConfig
    link_factory : callable, optional
        ``link_factory(home_enu) -> VehicleLink``-like object (tests); default
        :class:`vehicle.link.VehicleLink`.
    """

    def __init__(self, config: ServiceConfig, *, link_factory=None):
        self.config = config
        self.prefix = config.prefix
        self._link_factory = link_factory
        self.policy = parse_policy(config.mission.approval)
        self.rejected: dict[str, dict[str, int]] = {t: {} for t in (*P.INPUT_TOPICS, "command")}
        self.map_fields: dict | None = None
        self.map_hash: str | None = None
        self.poi = None
        self.rewards: np.ndarray | None = None
        self.pose: tuple[tuple[float, ...], float] | None = None
        self.revision: str | None = None
        self.plans: dict[str, dict] = {}  # id -> plan payload (latest state)
        self.plan_objects: dict[str, object] = {}
        self.current_plan_id: str | None = None  # approved, being flown
        self.pending_plan_id: str | None = None  # proposed, awaiting approval
        self.progress = (0, 0)
        self.flown: list[tuple[float, float, float]] = []
        self.require_operator = False
        self.link = None
        self.home_enu = tuple(config.vehicle.home) if config.vehicle.home else None
        self._plan_seq = 0
        self._planning_task: asyncio.Task | None = None
        self._flight_task: asyncio.Task | None = None
        self._tasks: list[asyncio.Task] = []
        self._state_seq = 0
        self._scene_seq = 0
        # What the `scene` and `plans` queryables answer, encoded on the loop whenever it
        # changes: Zenoh's threads only read these references, never the service's state.
        self._scene_bytes = P.encode(P.current_scene_to_payload(None, None, None, seq=0))
        self._plans_bytes = P.encode(P.plans_to_payload([]))
        self._connecting = False
        self._resuming = False  # restarted, and the vehicle's telemetry not seen yet
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closers: list = []
        self.journal: Journal | None = None
        self.machine: MissionMachine | None = None
        self._tether_track: tuple[str, TetherTrack] | None = None  # (map hash, track)
        self.started = asyncio.Event()

    # -- life cycle ---------------------------------------------------------------------------
    async def run(self, stop: asyncio.Event | None = None) -> None:
        stop = stop or asyncio.Event()
        self._loop = asyncio.get_running_loop()
        try:
            await self._start()
            self.started.set()
            await stop.wait()
        finally:
            await self._shutdown()

    async def _start(self) -> None:
        import zenoh

        cfg = self.config
        self.journal = Journal(cfg.journal.path)
        self._closers.append(self.journal.close)
        previous = self.journal.last("state")
        self.machine = MissionMachine(self._on_transition, state="idle")
        if cfg.planner.worker == "process":
            executor = concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
        else:
            executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="vantage-planner")
        await self._loop.run_in_executor(executor, _warm_up, cfg.planner.algorithm)
        self._executor = executor
        self._closers.append(lambda: executor.shutdown(wait=False, cancel_futures=True))
        self.session = zenoh.open(zenoh.Config.from_json5(zenoh_config_json(cfg.zenoh)))
        self._closers.append(self.session.close)
        # Plans, events and the scene must not be lost: block when the queue is full (put's
        # default is to drop). The 5 Hz state may drop a message; the next one replaces it.
        self._pub = {name: self.session.declare_publisher(
                         self.prefix + name,
                         congestion_control=zenoh.CongestionControl.DROP if name == "state"
                         else zenoh.CongestionControl.BLOCK)
                     for name in ("plan", "state", "events", "scene")}
        for pub in self._pub.values():
            self._closers.append(pub.undeclare)
        for topic in P.INPUT_TOPICS:
            sub = self.session.declare_subscriber(self.prefix + topic, self._sample_handler(topic))
            self._closers.append(sub.undeclare)
        for name in P.COMMANDS:
            q = self.session.declare_queryable(self.prefix + "cmd/" + name, self._query_handler(name))
            self._closers.append(q.undeclare)
        for name in ("scene", "plans"):
            q = self.session.declare_queryable(self.prefix + name, self._snapshot_handler(name))
            self._closers.append(q.undeclare)
        token = self.session.liveliness().declare_token(self.prefix + "alive/service")
        self._closers.append(token.undeclare)
        self._record("service_started", {"prefix": self.prefix, "approval": cfg.mission.approval,
                                         "algorithm": cfg.planner.algorithm, "journal": cfg.journal.path})
        if previous is not None:
            self._resume(previous["data"].get("to", "idle"))
            self._publish_scene()
            self._update_plans_answer()
        self._tasks.append(asyncio.create_task(self._state_loop(), name="state"))
        self._tasks.append(asyncio.create_task(self._monitor_loop(), name="monitor"))
        if self.home_enu is not None:
            self._tasks.append(asyncio.create_task(self._connect_link(), name="link"))

    async def _shutdown(self) -> None:
        for task in (self._flight_task, self._planning_task, *self._tasks):
            if task is not None:
                task.cancel()
        for task in (self._flight_task, self._planning_task, *self._tasks):
            if task is not None:
                with contextlib.suppress(BaseException):
                    await task
        if self.link is not None:
            with contextlib.suppress(Exception):
                await self.link.close()
        errors = []
        for close in reversed(self._closers):
            try:
                close()
            except Exception as e:  # gather, keep closing the rest
                errors.append(e)
        self._closers.clear()
        for e in errors:
            log.warning("shutdown: %s", e)

    # -- journal and publications -------------------------------------------------------------
    def _record(self, kind: str, data: dict) -> dict:
        entry = self.journal.append(kind, data)
        pub = getattr(self, "_pub", {}).get("events")
        if pub is not None:
            pub.put(P.encode({"format": "vantage.event/1", **entry}))
        return entry

    def _on_transition(self, old: str, new: str, reason: str) -> None:
        self._record("state", {"from": old, "to": new, "reason": reason, "plan_id": self.current_plan_id,
                               "pending_plan_id": self.pending_plan_id})
        self._publish_state()

    def _publish_plan(self, plan_id: str) -> None:
        self._update_plans_answer()
        self._pub["plan"].put(P.encode(self.plans[plan_id]))

    def _update_plans_answer(self) -> None:
        live = [msg for msg in self.plans.values() if msg["state"] in ("proposed", "approved")]
        self._plans_bytes = P.encode(P.plans_to_payload(live))

    def _publish_scene(self) -> None:
        """The scene in force on ``scene`` (and as the queryable's answer): peers do not
        route between two other peers, so a console hears the publisher of the map only
        through the service."""
        self._scene_seq += 1
        self._scene_bytes = P.encode(P.current_scene_to_payload(self.map_fields, self.poi, self.rewards,
                                                                seq=self._scene_seq, time=time.time()))
        pub = getattr(self, "_pub", {}).get("scene")
        if pub is not None:
            pub.put(self._scene_bytes)

    def _snapshot_handler(self, name: str):
        def handler(query) -> None:
            query.reply(self.prefix + name, self._scene_bytes if name == "scene" else self._plans_bytes)

        return handler

    def _set_plan_state(self, plan_id: str, state: str, reason: str = "") -> None:
        msg = dict(self.plans[plan_id], state=state, time=time.time())
        if reason:
            msg["reason"] = reason
        self.plans[plan_id] = msg
        self._record("plan_state", {"id": plan_id, "state": state, "reason": reason})
        self._publish_plan(plan_id)

    def state_payload(self, periodic: bool = False) -> dict:
        """The ``state`` message; ``periodic`` for the steady-rate ones (not a transition's)."""
        self._state_seq += 1
        vehicle = None
        if self.link is not None:
            t = self.link.telemetry
            vehicle = {
                "position": list(t.position_enu) if t.position_enu else None,
                "velocity": list(t.velocity_enu) if t.velocity_enu else None,
                "yaw": t.yaw_enu, "mode": t.mode, "armed": t.armed, "in_air": t.in_air, "battery": t.battery,
                "tether_length": t.tether_length, "tether_contacts": t.tether_contacts,
                "tether_at_limit": t.tether_at_limit, "link_alive": t.link_alive,
            }
            track = self._track_tether(t.position_enu)
            if track is not None:
                vehicle["tether_contacts_modelled"] = track.contact_points()
                vehicle["tether_length_modelled"] = track.length(max(float(t.position_enu[2]), 0.0))
        return {
            "format": "vantage.state/1", "seq": self._state_seq, "time": time.time(),
            "state": self.machine.state, "reason": self.machine.reason, "plan_id": self.current_plan_id,
            "pending_plan_id": self.pending_plan_id, "scene_revision": self.revision,
            "planning": self._planning_task is not None and not self._planning_task.done(), "periodic": periodic,
            "progress": list(self.progress), "vehicle": vehicle, "rejected": self.rejected,
        }

    def _track_tether(self, position) -> TetherTrack | None:
        """The modelled tether, moved to the vehicle's cell (None without a tethered map or
        a position). Rebuilt from the flown path when the map changes."""
        if self.map_fields is None or not self.map_fields.get("tether") or position is None:
            return None
        try:
            if self._tether_track is None or self._tether_track[0] != self.map_hash:
                base = P.scene_from_payload(self.map_fields, start=_map_start(self.map_fields), max_cells=10**9)
                if base.tether is None:
                    return None
                route = _dedupe(self._flown_cells(base) + [base.world_to_cell(position[: base.ndim])])
                self._tether_track = (self.map_hash, TetherTrack(base, route))
            track = self._tether_track[1]
            track.move(track.scene.world_to_cell(position[: track.scene.ndim]))
            return track
        except (ValueError, IndexError, SceneError):  # the tether's shape is unknown on this map
            self._tether_track = None
            return None
        except Exception:  # a bug here must not stop the state stream it decorates
            log.exception("tether track")
            self._tether_track = None
            return None

    def _publish_state(self, periodic: bool = False) -> None:
        pub = getattr(self, "_pub", {}).get("state")
        if pub is not None:
            pub.put(P.encode(self.state_payload(periodic)))

    async def _state_loop(self) -> None:
        period = 1.0 / self.config.mission.state_rate
        next_at = time.monotonic()
        while True:
            self._publish_state(periodic=True)
            next_at += period
            delay = next_at - time.monotonic()
            if delay < -period:  # fell behind (suspended): restart the grid, don't burst
                next_at = time.monotonic()
                delay = 0
            await asyncio.sleep(max(0.0, delay))

    # -- inputs -------------------------------------------------------------------------------
    def _sample_handler(self, topic: str):
        def handler(sample) -> None:
            raw = sample.payload.to_bytes()
            with contextlib.suppress(RuntimeError):  # the loop is closing
                self._loop.call_soon_threadsafe(self.on_input, topic, raw)

        return handler

    def _reject(self, topic: str, error: P.ProtocolError, size: int) -> None:
        counts = self.rejected.setdefault(topic, {})
        counts[error.reason] = counts.get(error.reason, 0) + 1
        self._record("rejected", {"topic": topic, "reason": error.reason, "field": error.field,
                                  "message": error.message, "bytes": size})

    def on_input(self, topic: str, raw: bytes) -> None:
        """Handle one message from an input topic (on the loop). Never raises."""
        try:
            limit = self.config.mission.max_bytes.get(topic)
            msg = P.decode_input(topic, raw, limit)
            if topic == "pose":
                self.pose = (P.pose_from_payload(msg), time.monotonic())
                return
            if topic == "map":
                fields = P.map_from_payload(msg, max_cells=self.config.planner.max_cells)
                for key, value in (("risk", self.config.planner.risk), ("reward", self.config.planner.reward)):
                    if value and key not in fields:
                        fields[key] = value
                self._accept_scene(map_fields=fields)
            elif topic == "poi":
                self._accept_scene(poi=P.poi_from_payload(msg))
            elif topic == "rewards":
                self._accept_scene(rewards=P.rewards_from_payload(msg))
        except P.ProtocolError as e:
            self._reject(topic, e, len(raw))
        except Exception as e:  # a bug must not stop the service; journal it
            log.exception("input %s", topic)
            self._reject(topic, P.ProtocolError("invalid", "$", f"internal error: {e!r}"), len(raw))

    def _accept_scene(self, map_fields=None, poi=None, rewards=None) -> None:
        new_map = map_fields if map_fields is not None else self.map_fields
        new_poi = poi if poi is not None else self.poi
        new_rewards = rewards if rewards is not None else self.rewards
        if new_map is not None:
            if rewards is None and new_rewards is not None and map_fields is not None:
                shape = np.shape(new_rewards)
                probe = P.scene_from_payload(new_map, start=_map_start(new_map), max_cells=10**9)
                if shape != probe.shape:
                    new_rewards = None  # the old rewards belong to another grid
            try:
                P.scene_from_payload(new_map, start=_map_start(new_map), poi=new_poi, rewards=new_rewards,
                                     max_cells=self.config.planner.max_cells)
            except SceneError as e:
                raise P.ProtocolError("invalid", f"$.{e.field}", e.message) from None
        changed = []
        if map_fields is not None:
            digest = self.journal.put_blob("map", map_fields)
            if digest != self.map_hash:
                changed.append("map")
            self.map_fields, self.map_hash = map_fields, digest
        if poi is not None:
            if poi != self.poi:
                changed.append("poi")
            self.poi = poi
        if rewards is not None or (new_rewards is None and self.rewards is not None):
            if rewards is not None:
                changed.append("rewards")
            self.rewards = new_rewards
        if not changed:
            return
        rewards_hash = self.journal.put_blob("rewards", self.rewards.tolist()) if self.rewards is not None else None
        self._record("scene", {
            "changed": changed, "map": self.map_hash, "rewards": rewards_hash,
            "poi": P.poi_to_payload(self.poi) if self.poi is not None else None,
        })
        self._publish_scene()
        if self.home_enu is None and self.map_fields is not None:
            self._set_home_from_map()
        self._scene_changed(", ".join(changed))

    def _set_home_from_map(self) -> None:
        from vehicle.frames import scene_home_enu

        scene = P.scene_from_payload(self.map_fields, start=_map_start(self.map_fields), max_cells=10**9)
        self.home_enu = scene_home_enu(scene)
        self._tasks.append(asyncio.create_task(self._connect_link(), name="link"))

    def _scene_changed(self, what: str) -> None:
        if self.map_fields is None:
            return
        state = self.machine.state
        if self._flight_task is not None and not self._flight_task.done() and state == "executing":
            problem = self._path_problem()
            if problem:
                self._safety_hold(f"{what} changed: {problem}")
        if self.poi is None and self.rewards is None:
            if state == "idle":
                self.machine.move("idle", "waiting for a point of interest or rewards")
            return
        if state in ("returning", "landing", "done", "failed"):
            return
        self.request_plan(f"{what} changed")

    # -- safety -------------------------------------------------------------------------------
    def _remaining_cells(self):
        plan = self.plan_objects.get(self.current_plan_id)
        if plan is None:
            return []
        reached = max(0, self.progress[0] - 1)
        return [tuple(c) for c in plan.cells[reached:]]

    def _path_problem(self) -> str:
        """Why the path being flown is no longer safe on the scene in force ('' if it is)."""
        from planner.tether import TetherModel

        cells = self._remaining_cells()
        if not cells:
            return ""
        scene = P.scene_from_payload(self.map_fields, start=_map_start(self.map_fields), max_cells=10**9)
        for c in cells:
            if scene.grid.is_blocked(c):
                return f"cell {list(c)} on the path being flown is blocked"
        if scene.tether is not None:
            t = scene.tether
            tm = TetherModel(scene.blocked, scene.resolution, tuple(t.anchor), float(t.max_length))
            flown_cells = self._flown_cells(scene)
            route = _dedupe(flown_cells + cells)
            try:
                stack = tm.initial(tm.index(route[0]))
                longest = tm.length(stack, tm.index(route[0]))
                for a, b in zip(route[:-1], route[1:]):
                    stack = tm.step(stack, tm.index(a), tm.index(b))
                    longest = max(longest, tm.length(stack, tm.index(b)))
            except (ValueError, IndexError):
                return "the tether's shape along the path is unknown on the new map"
            if longest > t.max_length + 1e-9:
                return f"the tether would reach {longest:.2f} m, over its limit of {t.max_length:g} m"
        return ""

    def _flown_cells(self, scene) -> list[tuple]:
        cells = [tuple(scene.start)]
        for p in self.flown:
            cells.append(scene.world_to_cell(p[: scene.ndim]))
        return cells

    def _safety_hold(self, reason: str) -> None:
        """Stop the flight now and hold, before any replan result."""
        self._record("safety_hold", {"reason": reason, "plan_id": self.current_plan_id,
                                     "progress": list(self.progress)})
        if self._flight_task is not None and not self._flight_task.done():
            self._flight_task.cancel()  # VehicleLink.fly freezes the setpoint and commands hold
        self._tasks.append(asyncio.create_task(self._ensure_hold(), name="hold"))
        self.machine.move("holding", reason)

    async def _ensure_hold(self) -> None:
        task = self._flight_task
        if task is not None:
            with contextlib.suppress(BaseException):
                await asyncio.wait_for(asyncio.shield(task), 3.0)
        link = self.link
        if link is not None and link.link_alive and self._may_be_airborne() and link.telemetry.mode != "hold":
            try:
                await link.hold()
            except VantageError as e:
                self._record("vehicle_error", {"step": "hold", "error": str(e)})

    async def _monitor_loop(self) -> None:
        """Watch the vehicle against its plan (10 Hz): leaving the plan holds and replans."""
        while True:
            await asyncio.sleep(0.1)
            if self.machine.state != "executing" or self.link is None or self.map_fields is None:
                continue
            pos = self._position()
            plan = self.plan_objects.get(self.current_plan_id)
            if pos is None or plan is None:
                continue
            res = float(self.map_fields["resolution"])
            limit = self.config.vehicle.deviation_limit or 2 * res
            pts = np.asarray(plan.points)[:, :2]
            d = _polyline_distance(pts, np.asarray(pos[:2]))
            if d > limit and self.link.telemetry.in_air:
                self._safety_hold(f"the vehicle left its plan by {d:.2f} m (limit {limit:.2f} m)")
                self.request_plan("the vehicle left its plan")

    def _position(self):
        if self.pose is not None and time.monotonic() - self.pose[1] < 2.0:
            return self.pose[0]
        if self.link is not None and self.link.telemetry.position_enu is not None:
            return self.link.telemetry.position_enu
        return None

    # -- planning -------------------------------------------------------------------------------
    def _planning_scene(self):
        start = _map_start(self.map_fields)
        contacts = None
        pos = self._position()
        base = P.scene_from_payload(self.map_fields, start=start, max_cells=10**9)
        # wherever the vehicle is, in the air or landed away from home (a `land` command):
        # a plan from the map's start would fly it there in a straight line first
        if pos is not None:
            cell = base.world_to_cell(pos[: base.ndim])
            if all(0 <= c < n for c, n in zip(cell, base.shape)) and not base.grid.is_blocked(cell):
                start = list(cell)
            if base.tether is not None:
                contacts = self._contacts(base, start)
        return P.scene_from_payload(self.map_fields, start=start, poi=self.poi, rewards=self.rewards,
                                    contacts=contacts, max_cells=self.config.planner.max_cells)

    def _contacts(self, base, start) -> list | None:
        from planner.tether import TetherModel

        t = base.tether
        tm = TetherModel(base.blocked, base.resolution, tuple(t.anchor), float(t.max_length))
        route = _dedupe(self._flown_cells(base) + [tuple(start)])
        try:
            stack = tm.initial(tm.index(route[0]))
            for a, b in zip(route[:-1], route[1:]):
                stack = tm.step(stack, tm.index(a), tm.index(b))
        except (ValueError, IndexError):
            return None
        return [tm.cell(v) for v in stack[1:]]

    def request_plan(self, reason: str) -> None:
        """Ask for a plan of the scene in force; requests coalesce, the latest wins."""
        self._plan_seq += 1
        self._plan_reason = reason
        if self._resuming and self.machine.state == "holding":
            return  # restarted in the air: plan from where the vehicle is, once the link says so
        if self._planning_task is None or self._planning_task.done():
            self._planning_task = asyncio.create_task(self._plan_loop(), name="planning")

    async def _plan_loop(self) -> None:
        from planner.scene import scene_to_dict

        while True:
            seq = self._plan_seq
            reason = self._plan_reason
            try:
                scene = self._planning_scene()
            except SceneError as e:
                self._record("planning_failed", {"reason": str(e)})
                if self.machine.state == "planning":
                    self.machine.move("holding" if self._airborne() else "idle", f"cannot plan: {e}")
                return
            revision = P.scene_revision(scene)
            self.revision = revision
            if self.machine.state in ("idle", "awaiting_approval", "holding", "done", "failed"):
                self.machine.move("planning", reason)
            self._record("planning", {"scene_revision": revision, "reason": reason, "start": list(scene.start)})
            t0 = time.perf_counter()
            try:
                plan, greedy = await self._loop.run_in_executor(
                    self._executor, plan_job, scene_to_dict(scene), self.config.planner.algorithm,
                    self.config.planner.max_cells)
            except asyncio.CancelledError:
                raise
            except Exception as e:
                self._record("planning_failed", {"scene_revision": revision, "reason": repr(e)})
                if self.machine.state == "planning":
                    self.machine.move("holding" if self._airborne() else "idle", f"planning failed: {e}")
                return
            if seq != self._plan_seq:
                self._record("plan_discarded", {"scene_revision": revision, "reason": "a newer scene arrived"})
                continue
            self._on_plan(plan, revision, time.perf_counter() - t0, greedy)
            return

    def _airborne(self) -> bool:
        """The vehicle says it is in the air (the link's telemetry is settled)."""
        return self.link is not None and self.link.telemetry.in_air

    def _may_be_airborne(self) -> bool:
        """In the air by its own word or by its altitude above home: the safety side, for
        deciding whether a restarted service must hold and ask."""
        return self._airborne() or (self.link is not None and _above_home(self.link.telemetry, self.home_enu))

    def _on_plan(self, plan, revision: str, elapsed: float, greedy=None) -> None:
        plan_id = uuid.uuid4().hex[:10]
        if self.pending_plan_id is not None:
            old, self.pending_plan_id = self.pending_plan_id, None
            self._set_plan_state(old, "superseded", f"replaced by {plan_id}")
        msg = P.plan_to_payload(plan, plan_id=plan_id, scene_revision=revision, time=time.time(), greedy=greedy)
        self.plans[plan_id] = msg
        self.plan_objects[plan_id] = plan
        self._record("plan", {**msg, "planning_s": elapsed})
        self._publish_plan(plan_id)
        self.pending_plan_id = plan_id
        kind, threshold = self.policy
        auto = kind == "auto" or (kind == "auto-below-risk" and plan.risk <= threshold)
        if auto and not self.require_operator:
            self._approve(plan_id, by="policy")
        elif self.machine.state in ("planning", "holding"):
            self.machine.move("awaiting_approval", f"plan {plan_id} needs approval")
        else:
            self._publish_state()

    # -- commands -----------------------------------------------------------------------------
    def _query_handler(self, name: str):
        def handler(query) -> None:
            raw = query.payload.to_bytes() if query.payload is not None else b""
            try:
                fut = asyncio.run_coroutine_threadsafe(self.command(name, raw, str(query.parameters)), self._loop)
                reply = fut.result(10.0)
            except Exception as e:
                reply = P.reply_to_payload(name, False, self.machine.state, f"service error: {e!r}")
            query.reply(query.key_expr, P.encode(reply))

        return handler

    async def command(self, name: str, raw: bytes = b"", parameters: str = "") -> dict:
        """Run one command and return its reply payload (journaled both ways)."""
        try:
            cmd = P.command_from_payload(name, raw, parameters)
        except P.ProtocolError as e:
            self._reject("command", e, len(raw))
            return P.reply_to_payload(name, False, self.machine.state, str(e))
        self._record("command", cmd)
        ok, reason = self._do_command(cmd)
        reply = P.reply_to_payload(name, ok, self.machine.state, reason, cmd.get("plan_id"))
        self._record("reply", reply)
        return reply

    def _check_pending(self, plan_id) -> str:
        if not plan_id:
            return "plan_id is required"
        if plan_id == self.pending_plan_id:
            return ""
        if plan_id not in self.plans:
            return f"unknown plan {plan_id}"
        state = self.plans[plan_id]["state"]
        newer = f"; the plan awaiting approval is {self.pending_plan_id}" if self.pending_plan_id else ""
        return f"stale plan {plan_id}: it is {state}{newer}"

    def _do_command(self, cmd: dict) -> tuple[bool, str]:
        name = cmd["command"]
        state = self.machine.state
        if name in ("approve", "reject"):
            problem = self._check_pending(cmd.get("plan_id"))
            if problem:
                return False, problem
            if state in ("returning", "landing"):
                return False, f"the mission is {state}"
            if name == "approve":
                self._approve(cmd["plan_id"], by=cmd.get("console") or "operator")
                return True, ""
            self.pending_plan_id = None
            self._set_plan_state(cmd["plan_id"], "rejected", "rejected by the operator")
            if state in ("awaiting_approval", "planning"):
                self.machine.move("holding" if self._airborne() else "idle", "plan rejected")
            return True, ""
        if name == "replan":
            if self.map_fields is None:
                return False, "no map yet"
            if state in ("returning", "landing"):
                return False, f"the mission is {state}"
            self.request_plan("replan command")
            return True, ""
        if name == "hold":
            if not self._airborne():
                return False, "the vehicle is not in the air"
            self._safety_hold("hold command")
            return True, ""
        if name in ("land", "return", "abort"):
            if self.pending_plan_id is not None:  # say so on `plan`, or a console shows it proposed forever
                dropped, self.pending_plan_id = self.pending_plan_id, None
                self._set_plan_state(dropped, "rejected", f"dropped by the {name} command")
            if not self._airborne():
                if state in ("awaiting_approval", "planning", "holding", "executing", "failed"):
                    self.machine.move("idle" if state != "executing" else "failed", f"{name} command on the ground")
                return (True, "") if name == "abort" else (False, "the vehicle is not in the air")
            self._abort_current(f"interrupted by the {name} command")
            self._start_flight(self._finish(land_only=name == "land", reason=f"{name} command"))
            return True, ""
        return False, f"unknown command {name}"

    def _abort_current(self, reason: str) -> None:
        """The plan being flown will not reach its end: say so on ``plan`` (``aborted``),
        or every console shows it approved for ever."""
        plan_id = self.current_plan_id
        if plan_id is not None and self.plans.get(plan_id, {}).get("state") == "approved":
            self._set_plan_state(plan_id, "aborted", reason)

    def _approve(self, plan_id: str, by: str) -> None:
        self.pending_plan_id = None
        if self.current_plan_id and self.plans[self.current_plan_id]["state"] == "approved":
            self._set_plan_state(self.current_plan_id, "superseded", f"replaced by {plan_id}")
        self.current_plan_id = plan_id
        self.require_operator = False
        self._set_plan_state(plan_id, "approved", f"approved by {by}")
        self.progress = (0, len(self.plan_objects[plan_id].cells))
        self._start_flight(self._fly(plan_id))

    # -- flight -------------------------------------------------------------------------------
    def _start_flight(self, coro) -> None:
        previous = self._flight_task

        async def run():
            if previous is not None and not previous.done():
                previous.cancel()
                with contextlib.suppress(BaseException):
                    await previous
            await coro

        self._flight_task = asyncio.create_task(run(), name="flight")

    async def _connect_link(self) -> None:
        """Connect to the vehicle (retrying until it answers), wait until its telemetry says
        what the vehicle is doing, and only then hand the link to the rest of the service.

        Right after :meth:`VehicleLink.connect` returns, only the position is known: armed
        and the flight mode come with the next HEARTBEAT (1 Hz), in-air with the next
        EXTENDED_SYS_STATE, and until then the snapshot shows their defaults (disarmed, on
        the ground, mode ``unknown``). Acting on those read an airborne vehicle as landed
        after a restart (no hold commanded) and refused the first flight ("take off
        first"), so nothing reads ``self.link`` before :meth:`_settle` returns.
        """
        if self.link is not None or self._connecting:
            return
        self._connecting = True
        try:
            link = await self._open_link()
            try:
                await self._settle(link)
            except BaseException:
                # Stopping while it settles: close it here, or MAVSDK is destroyed later
                # by the garbage collector on an arbitrary thread and aborts the process.
                await link.close()
                raise
            self.link = link
        finally:
            self._connecting = False
        t = link.telemetry
        self._record("vehicle_connected", {"url": self.config.vehicle.url, "home_enu": list(self.home_enu),
                                           "in_air": t.in_air, "armed": t.armed, "mode": t.mode,
                                           "may_be_airborne": self._may_be_airborne()})
        if self._resuming:
            self._resuming = False
            if self._may_be_airborne():
                if self.machine.state != "holding":
                    self.machine.move("holding", "resumed after a restart: the vehicle is in the air")
                self._tasks.append(asyncio.create_task(self._ensure_hold(), name="hold"))
            elif self.machine.state == "holding":
                self.machine.move("idle", "resumed after a restart: the vehicle is on the ground")
            if self.map_fields is not None and (self.poi is not None or self.rewards is not None):
                self.request_plan("resumed after a restart")

    async def _open_link(self):
        """A connected link; retries with a growing pause, journaling the first failure
        and the recovery (an absent vehicle must not flood the journal)."""
        pause, failed = 1.0, False
        while True:
            if self._link_factory is not None:
                link = self._link_factory(self.home_enu)
            else:
                from vehicle.link import VehicleLink

                link = VehicleLink(home_enu=self.home_enu, on_event=self._on_vehicle_event)
            try:
                await link.connect(self.config.vehicle.url, timeout=self.config.vehicle.connect_timeout)
                return link
            except BaseException as e:
                await link.close()  # also when cancelled: never leave MAVSDK to the GC
                if not isinstance(e, VantageError):
                    raise
                if not failed:
                    self._record("vehicle_error", {"step": "connect", "error": str(e),
                                                   "retry": "every few seconds until the vehicle answers"})
                failed = True
            await asyncio.sleep(pause)
            pause = min(2 * pause, 15.0)

    async def _settle(self, link) -> None:
        """Wait (a few seconds at most) until the link's snapshot describes the vehicle:
        a heartbeat arrived (mode known, so armed too) and, if the altitude says it is
        off the ground, the vehicle confirms being armed and in the air."""
        deadline = time.monotonic() + min(self.config.vehicle.connect_timeout, _SETTLE_S)
        while time.monotonic() < deadline:
            t = link.telemetry
            if t.mode != "unknown" and (not _above_home(t, self.home_enu) or (t.in_air and t.armed)):
                return
            await asyncio.sleep(0.05)
        t = link.telemetry
        self._record("vehicle_error", {"step": "telemetry", "error": (
            f"incomplete after {_SETTLE_S:g} s: mode {t.mode}, armed {t.armed}, in air {t.in_air}")})

    def _on_vehicle_event(self, event) -> None:
        from vehicle.link import LinkDown, LinkUp, ModeChange, Progress, StatusMessage

        if isinstance(event, Progress):
            if self.machine.state == "executing":
                self.progress = (event.index, event.total)
                self.flown.append(tuple(event.position_enu))
                self._record("progress", {"plan_id": self.current_plan_id, "index": event.index,
                                          "total": event.total, "position": list(event.position_enu)})
            return
        kind = {LinkDown: "link_down", LinkUp: "link_up", ModeChange: "mode", StatusMessage: "vehicle_status"}.get(
            type(event), "vehicle_event")
        data = {"text": event.text}
        if isinstance(event, StatusMessage):
            data["severity"] = event.severity
        self._record(kind, data)

    def _flight_params(self):
        res = float(self.map_fields["resolution"])
        radius = self.config.vehicle.acceptance or min(0.1, 0.3 * res)
        return self.config.vehicle.speed, radius

    async def _fly(self, plan_id: str) -> None:
        from vehicle.errors import Collision, LinkLost
        from vehicle.frames import scene_path_enu, scene_poi_enu

        plan = self.plan_objects[plan_id]
        scene = P.scene_from_payload(self.map_fields, start=_map_start(self.map_fields), poi=self.poi,
                                     max_cells=10**9)
        speed, radius = self._flight_params()
        blocked = [list(c) for c in plan.cells if scene.grid.is_blocked(c)]
        if blocked:
            # Defence in depth: approving a superseded plan is refused and a map change under
            # a flight holds at once, but whatever the path to here, no path through a
            # blocked cell is ever sent to the vehicle.
            reason = f"plan {plan_id} crosses blocked cell(s) {blocked[:3]} on the scene in force; not flown"
            self._record("plan_refused", {"plan_id": plan_id, "reason": reason})
            self._set_plan_state(plan_id, "rejected", reason)
            self.request_plan(reason)
            return
        self.machine.move("executing", f"flying plan {plan_id}")
        try:
            while self.link is None:
                await asyncio.sleep(0.1)
            link = self.link
            path = scene_path_enu(plan.points, scene)
            if not self._airborne():
                # self.flown is kept: empty after a return home, else (landed elsewhere) it
                # is where the tether lies, for the tether checks and a later `return`
                await link.wait_ready(self.config.vehicle.connect_timeout)
                await link.arm()
                altitude = float(path[0][2] - self.home_enu[2])
                self._record("takeoff", {"altitude": altitude})
                await link.takeoff(altitude)
            await link.fly(path, poi_enu=scene_poi_enu(scene), speed=speed, acceptance_radius=radius,
                           acceleration=speed)
        except asyncio.CancelledError:
            raise
        except Collision as e:
            self._record("vehicle_error", {"step": e.step, "error": str(e)})
            self._abort_current(f"flight failed: {e}")
            self.machine.move("failed", str(e))
            return
        except LinkLost as e:
            self._record("vehicle_error", {"step": e.step, "error": str(e)})
            self._abort_current(f"link lost: {e.reason}")
            self.machine.move("holding", f"link lost: {e.reason}")
            return
        except (VantageError, ValueError) as e:
            self._record("vehicle_error", {"step": getattr(e, "step", "fly"), "error": str(e)})
            self._abort_current(f"flight failed: {e}")
            self.machine.move("failed", str(e))
            return
        self._set_plan_state(plan_id, "flown")
        self.machine.move("holding", "at the viewpoint")
        hold = self.config.mission.hold_seconds
        if hold > 0:
            await asyncio.sleep(hold)
            await self._finish(land_only=False, reason=f"held {hold:g} s at the viewpoint")

    async def _finish(self, *, land_only: bool, reason: str) -> None:
        """Return along the flown path (unless ``land_only``), land, done."""
        link = self.link
        speed, radius = self._flight_params()
        try:
            if not land_only and self.flown:
                self.machine.move("returning", reason)
                back = list(reversed(self.flown))
                here = link.telemetry.position_enu
                if here is not None and len(back) > 1 and np.allclose(back[0], here, atol=radius):
                    back = back[1:]
                home = self.home_enu
                back.append((home[0], home[1], back[-1][2]))
                await link.fly(np.array(back), speed=speed, acceptance_radius=radius, acceleration=speed,
                               record=False, label="return along the flown path")
            self.machine.move("landing", reason if land_only else "returned")
            await link.land()
            self.flown.clear()
            self.machine.move("done", "landed")
        except asyncio.CancelledError:
            raise
        except VantageError as e:
            self._record("vehicle_error", {"step": getattr(e, "step", "finish"), "error": str(e)})
            self.machine.move("failed", str(e))

    # -- restart ------------------------------------------------------------------------------
    def _resume(self, previous_state: str) -> None:
        """Read the journal back: scene, plans, flown path; resume in a safe state."""
        j = self.journal
        scene = j.last("scene")
        if scene is not None:
            d = scene["data"]
            self.map_fields = j.blob(d["map"]) if d.get("map") else None
            self.map_hash = d.get("map")
            self.rewards = np.array(j.blob(d["rewards"])) if d.get("rewards") else None
            self.poi = P.poi_from_payload(d["poi"]) if d.get("poi") else None
        for e in j.entries("plan"):
            msg = {k: v for k, v in e["data"].items() if k != "planning_s"}
            self.plans[msg["id"]] = msg
            self.plan_objects[msg["id"]] = P.plan_from_payload(msg)[0]
        for e in j.entries("plan_state"):
            if e["data"]["id"] in self.plans:
                self.plans[e["data"]["id"]]["state"] = e["data"]["state"]
        takeoff = j.last("takeoff")
        landed = True
        if takeoff is not None:
            landed = any(e["data"].get("to") in ("done", "idle") for e in j.entries("state", since=takeoff["seq"]))
            if not landed:  # after a landing the flown path no longer matters (see docs/mission.md)
                for e in j.entries("progress", since=takeoff["seq"]):
                    self.flown.append(tuple(e["data"]["position"]))
        for plan_id, msg in self.plans.items():
            if msg["state"] == "approved":
                self.current_plan_id = plan_id
            if msg["state"] == "proposed":
                self._set_plan_state(plan_id, "superseded", "the service restarted")
        if self.home_enu is None and self.map_fields is not None:
            from vehicle.frames import scene_home_enu

            base = P.scene_from_payload(self.map_fields, start=_map_start(self.map_fields), max_cells=10**9)
            self.home_enu = scene_home_enu(base)
        # planning or awaiting approval mid-flight are airborne too: the journal's
        # take-off without a landing after it says so
        airborne = previous_state in AIRBORNE_STATES or not landed
        self._resuming = True
        self.require_operator = True
        self._record("resume", {"previous_state": previous_state, "entries": len(j.entries()),
                                "flown_points": len(self.flown), "plan_id": self.current_plan_id,
                                "may_be_airborne": airborne})
        self.machine.state = previous_state
        if airborne:
            self.machine.resume("holding", "resumed after a restart: the vehicle may be airborne; hold and ask")
        else:
            self.machine.resume("idle", "resumed after a restart")


#: Seconds to wait after connecting for the vehicle's telemetry to be complete (two
#: heartbeats at PX4's 1 Hz, with a margin).
_SETTLE_S = 3.0
#: Metres above home from which a vehicle counts as possibly in the air, whatever its
#: in-air flag says.
_AIRBORNE_HEIGHT = 0.1


def _above_home(t, home_enu) -> bool:
    p = t.position_enu
    return p is not None and home_enu is not None and p[2] - home_enu[2] > _AIRBORNE_HEIGHT


def _map_start(fields: dict) -> list[int]:
    return list(fields["start"]) if "start" in fields else P._first_free(fields)


def _cells_between(a, b) -> list[tuple[int, ...]]:
    """Cells on the straight line from cell ``a`` to cell ``b``, both included."""
    n = max(max(abs(int(q) - int(p)) for p, q in zip(a, b)), 1)
    out = []
    for k in range(n + 1):
        c = tuple(int(round(p + (q - p) * k / n)) for p, q in zip(a, b))
        if not out or out[-1] != c:
            out.append(c)
    return out


def _dedupe(cells):
    out = []
    for c in cells:
        c = tuple(int(v) for v in c)
        if not out or out[-1] != c:
            out.append(c)
    return out


def _polyline_distance(points: np.ndarray, p: np.ndarray) -> float:
    if len(points) == 1:
        return float(np.linalg.norm(points[0] - p))
    best = math.inf
    for a, b in zip(points[:-1], points[1:]):
        ab = b - a
        denom = float(ab @ ab)
        t = 0.0 if denom < 1e-12 else min(1.0, max(0.0, float((p - a) @ ab) / denom))
        best = min(best, float(np.linalg.norm(a + t * ab - p)))
    return best
