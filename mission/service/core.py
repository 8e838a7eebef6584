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
import functools
import hashlib
import logging
import math
import multiprocessing
import time
import uuid

import numpy as np

from planner.errors import SceneError, VantageError

from .. import protocol as P
from ..config import ServiceConfig, parse_policy, zenoh_config_json
from ..journal import Journal
from ..machine import AIRBORNE_STATES, STATES, MissionMachine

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


def plan_job(scene_data: dict, algorithm: str, max_cells: int, *, greedy: bool = True,
             time_limit: float | None = None, max_labels: int | None = None):
    """Plan a scene given as ``vantage.scene/1`` data (runs in the worker).

    Parameters
    ----------
    time_limit : float, optional
        The planning budget, seconds. ``exact`` gets what is left of it after the
        viewpoint quality (less a margin) and returns its best plan so far when it runs
        out (``stats.stopped``); the greedy comparison is skipped when the plan took more
        than half of it. The service stops any job that is still running at the limit.
    max_labels : int, optional
        The label budget of ``approx`` (:func:`planner.approx.check_label_budget`).

    Returns
    -------
    (Plan, Plan or None)
        The plan, and with ``greedy`` the minimum-risk path to the single best viewpoint
        on the same problem (:func:`planner.greedy_plan`, the operator's comparison);
        None when there is none (no reward anywhere, unreachable, or not asked).

    Raises
    ------
    PlanningBudgetExceeded
        When the search is over the label budget.
    """
    from planner import PlanningError, Problem, greedy_plan, plan_scene, scene_from_dict
    from planner.errors import PlanningBudgetExceeded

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
    options = {}
    if algorithm == "exact" and time_limit is not None:
        _ = scene.viewpoint_quality  # part of the budget: the search gets what is left
        left = time_limit * (1 - _BUDGET_MARGIN) - (time.perf_counter() - t0)
        options["time_limit"] = max(0.0, left)
    elif algorithm in ("approx", "approx-python") and max_labels is not None:
        options["max_labels"] = max_labels
    plan = plan_scene(scene, algorithm, problem=problem, **options)
    plan.evaluation = None  # not needed across the border, and heavy to pickle
    elapsed = plan.stats["service_planning_s"] = time.perf_counter() - t0
    plan.stats["viewpoint_quality"] = "cached" if quality is not None else "computed"
    if time_limit is not None:
        plan.stats["budget_s"] = time_limit
        if plan.stats.get("stopped") == "time_limit":
            plan.stats["cut"] = f"over the planning budget of {time_limit:g} s: the best plan so far"
    comparison = None
    if greedy and time_limit is not None and elapsed > time_limit / 2:
        plan.stats["greedy"] = f"skipped: the plan took {elapsed:.1f} s of the {time_limit:g} s budget"
        greedy = False
    if greedy:
        t1 = time.perf_counter()
        try:
            comparison = greedy_plan(problem)
        except PlanningBudgetExceeded:
            raise
        except PlanningError:  # e.g. the best viewpoint is beyond the tether: no comparison
            comparison = None
        if comparison is not None:
            comparison.evaluation = None
        plan.stats["greedy_s"] = time.perf_counter() - t1
    return plan, comparison


#: Share of the planning budget kept back for what follows the search (the greedy
#: comparison's check, returning the plan), so that a planner that stops by itself
#: returns before the service stops the job.
_BUDGET_MARGIN = 0.1
#: Seconds the service waits past the planning budget before it stops the job.
_BUDGET_GRACE_S = 2.0


def _warm_up(algorithm: str) -> bool:
    """Plan a tiny scene once, so that compiled planners are compiled before the first map."""
    tiny = {"format": "vantage.scene/1", "resolution": 1.0, "occupancy": ["...", ".#.", "..."], "start": [0, 0],
            "connectivity": 8, "rewards": [[0, 0, 0], [0, 0, 0], [0, 0, 1]]}
    plan_job(tiny, algorithm, 100)
    # the line-of-sight kernel is compiled on the first POI otherwise (seconds, in a job's budget)
    plan_job(dict(tiny, rewards=None, poi={"position": [2.0, 2.0]}), algorithm, 100, greedy=False)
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

    def move(self, cell, limit: int | None = None) -> bool:
        """The vehicle is now in ``cell``; cells outside the grid or blocked are skipped
        (the tether stays as it was at the last free cell, as in the simulator).

        Only the part of the line inside the grid is walked, so the work is bounded by the
        grid whatever ``cell`` says (a position 400 km away, a resolution of 1e-300 m);
        with ``limit``, at most that many cells per call. Returns whether the walk got to
        the end (False: the rest is walked by the next calls)."""
        cell = tuple(int(c) for c in cell)
        line = _cells_between(self.cell, cell, self.scene.shape, limit)
        for nxt in line:
            if nxt == self.cell or self.scene.grid.is_blocked(nxt):
                continue
            self.stack = self.model.step(self.stack, self.model.index(self.cell), self.model.index(nxt))
            self.cell = nxt
        return limit is None or len(line) < limit

    def contact_points(self) -> list[list[float]]:
        """The contact points, anchor side first, as map ENU positions (metres)."""
        return [[float(v) for v in self.scene.cell_to_world(self.model.cell(u))] for u in self.stack[1:]]

    def length(self) -> float:
        """Taut length from the anchor through the contacts to the vehicle's cell, metres."""
        return float(self.model.length(self.stack, self.model.index(self.cell)))


#: Most cells the modelled tether is stepped through per state message. A vehicle seen
#: five times a second moves a cell or two between two; a longer jump (a position far
#: off the map) is walked this many cells at a time, so no state message waits for it.
_TRACK_STEP_CELLS = 32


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
        self._ending: str | None = None  # "returning"/"landing": a return or landing was ordered
        self._resuming = False  # restarted, and the vehicle's telemetry not seen yet
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closers: list = []
        self.journal: Journal | None = None
        self.machine: MissionMachine | None = None
        self._tether_track: tuple[str, TetherTrack] | None = None  # (map hash, track)
        self._base: tuple[str, object] | None = None  # (map hash, the map's Scene): see _base_scene
        self._scene_inputs: asyncio.Queue | None = None  # map/poi/rewards waiting to be checked, in order
        self._scene_input_bytes = 0
        self._checker = None  # the thread that decodes and checks them
        self._warming = None  # a replaced planning worker's warm-up (see _replace_worker)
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
        # first, before anything else is opened: a damaged journal is a JournalError (one line)
        self.journal = Journal(cfg.journal.path, keep_scenes=cfg.journal.keep_scenes,
                               prune_every=cfg.journal.prune_every)
        self._closers.append(self.journal.close)
        if self.journal.was_empty:
            notice = f"the journal at {cfg.journal.path} was empty (0 bytes): its history is gone, it starts anew"
            log.warning("vantage serve: warning: %s", notice)
            self._record("journal_empty", {"path": cfg.journal.path, "reason": notice})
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
            self._resume(previous["data"].get("to", "idle") if isinstance(previous["data"], dict) else None)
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
                vehicle["tether_length_modelled"] = track.length()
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
                base = self._base_scene()
                if base.tether is None:
                    return None
                self._tether_track = (self.map_hash, TetherTrack(base, _dedupe(self._flown_cells(base))))
            track = self._tether_track[1]
            # a bounded step per state message: a vehicle far off the map (a map origin 400
            # km away, a resolution of 1e-300 m) costs what a vehicle on it does
            track.move(track.scene.world_to_cell(position[: track.scene.ndim]), limit=_TRACK_STEP_CELLS)
            return track
        except (ValueError, IndexError, OverflowError, SceneError):  # the tether's shape is unknown on this map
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

    def _reject(self, topic: str, error: P.ProtocolError, size: int, raw: bytes | None = None, **extra) -> None:
        """Count and journal a refused message; with ``raw``, the journal keeps the start of
        it (``preview``, at most :data:`protocol.PREVIEW_CHARS` characters), never all of it."""
        counts = self.rejected.setdefault(topic, {})
        counts[error.reason] = counts.get(error.reason, 0) + 1
        data = {"topic": topic, "reason": error.reason, "field": error.field, "message": error.message,
                "bytes": size, **extra}
        if raw is not None:
            data["preview"] = P.preview(raw)
        self._record("rejected", data)

    def on_input(self, topic: str, raw: bytes) -> None:
        """Handle one message from an input topic (on the loop). Never raises."""
        try:
            if topic in _SCENE_TOPICS:
                self._queue_scene_input(topic, raw)
                return
            limit = self.config.mission.max_bytes.get(topic)
            msg = P.decode_input(topic, raw, limit)
            if topic == "pose":
                position = P.pose_from_payload(msg)
                problem = self._pose_problem(position)
                if problem:  # the vehicle's own telemetry is the authority on where it is
                    raise P.ProtocolError("implausible", "$.position", problem)
                self.pose = (position, time.monotonic())
                return
        except P.ProtocolError as e:
            self._reject(topic, e, len(raw))
        except Exception as e:  # a bug must not stop the service; journal it
            log.exception("input %s", topic)
            self._reject(topic, P.ProtocolError("invalid", "$", f"internal error: {e!r}"), len(raw))

    def _queue_scene_input(self, topic: str, raw: bytes) -> None:
        """Queue a map, POI or rewards message for :meth:`_scene_input_loop` (on the loop)."""
        if self._scene_input_bytes + len(raw) > _SCENE_BACKLOG_BYTES:
            raise P.ProtocolError("busy", "$", f"{self._scene_input_bytes} bytes of earlier map, poi and rewards "
                                               f"messages are still being checked (limit {_SCENE_BACKLOG_BYTES})")
        if self._scene_inputs is None:
            self._scene_inputs = asyncio.Queue()
            self._tasks.append(asyncio.create_task(self._scene_input_loop(), name="scene-inputs"))
        self._scene_input_bytes += len(raw)
        self._scene_inputs.put_nowait((topic, raw))

    async def _scene_input_loop(self) -> None:
        """Check map, POI and rewards messages one at a time, in the order they arrived,
        in a thread (a 4 MB map takes about a second to decode and check), then make each
        good one the scene in force here on the loop. Nothing changes on a bad one."""
        if self._checker is None:
            checker = self._checker = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="vantage-inputs")
            self._closers.append(lambda: checker.shutdown(wait=False, cancel_futures=True))
        while True:
            topic, raw = await self._scene_inputs.get()
            try:
                update = await self._loop.run_in_executor(
                    self._checker, self._check_scene_input, topic, raw, self.map_fields,
                    self._base_scene() if self.map_fields is not None else None, self.poi, self.rewards)
                self._accept_scene(**update)
            except P.ProtocolError as e:
                self._reject(topic, e, len(raw))
            except Exception as e:  # a bug must not stop the service; journal it
                log.exception("input %s", topic)
                self._reject(topic, P.ProtocolError("invalid", "$", f"internal error: {e!r}"), len(raw))
            finally:
                self._scene_input_bytes -= len(raw)

    def _check_scene_input(self, topic: str, raw: bytes, map_fields, base, poi, rewards) -> dict:
        """Decode one map, POI or rewards message and check the scene it makes with the rest
        of the scene in force (given: this runs in the checker thread and reads nothing of
        the service's state). Returns the keyword arguments of :meth:`_accept_scene`.

        Raises
        ------
        ProtocolError
            Naming the field; a scene that does not fit together is ``invalid``.
        """
        msg = P.decode_input(topic, raw, self.config.mission.max_bytes.get(topic))
        update = {}
        if topic == "map":
            fields = P.map_from_payload(msg, max_cells=self.config.planner.max_cells)
            for key, value in (("risk", self.config.planner.risk), ("reward", self.config.planner.reward)):
                if value and key not in fields:
                    fields[key] = value
            try:
                base = P.scene_from_payload(fields, start=_map_start(fields), max_cells=10**9)
            except SceneError as e:
                raise P.ProtocolError("invalid", f"$.{e.field}", e.message) from None
            map_fields = fields
            update.update(map_fields=fields, base=base)
            if rewards is not None and np.shape(rewards) != base.shape:
                rewards = None  # the old rewards belong to another grid
                update["drop_rewards"] = True
            if poi is not None:
                try:
                    _derive_scene(base, map_fields, poi=poi, max_cells=self.config.planner.max_cells)
                except SceneError as e:
                    if not e.field.startswith("poi"):
                        raise P.ProtocolError("invalid", f"$.{e.field}", e.message) from None
                    # the POI in force belongs to another map (one far away, say): the new
                    # map is not refused for it, the POI is dropped and the journal says why
                    poi = None
                    update["drop_poi"] = f"the point of interest in force does not fit the new map: {e}"
        elif topic == "poi":
            poi = update["poi"] = P.poi_from_payload(msg)
        else:
            rewards = update["rewards"] = P.rewards_from_payload(msg)
        if base is not None:
            try:
                _derive_scene(base, map_fields, poi=poi, rewards=rewards, max_cells=self.config.planner.max_cells)
            except SceneError as e:
                raise P.ProtocolError("invalid", f"$.{e.field}", e.message) from None
        return update

    def _base_scene(self):
        """The map in force as a Scene (its own start, no POI or rewards), built once per
        map: the checks and conversions that need it share this one instead of parsing
        the map again (a 1000 x 1000 map takes about 0.3 s to parse). Do not modify it."""
        if self._base is None or self._base[0] != self.map_hash:
            fields = self.map_fields
            self._base = (self.map_hash, P.scene_from_payload(fields, start=_map_start(fields), max_cells=10**9))
        return self._base[1]

    def _accept_scene(self, map_fields=None, poi=None, rewards=None, *, base=None, drop_rewards=False,
                      drop_poi: str = "") -> None:
        """Make a checked update (:meth:`_check_scene_input`) the scene in force."""
        new_rewards = rewards if rewards is not None else (None if drop_rewards else self.rewards)
        changed = []
        if drop_poi and self.poi is not None:
            self._record("poi_dropped", {"reason": drop_poi, "poi": P.poi_to_payload(self.poi)})
            self.poi = None
            changed.append("poi")
        if map_fields is not None:
            digest = self.journal.put_blob("map", map_fields)
            if digest != self.map_hash:
                changed.append("map")
            self.map_fields, self.map_hash = map_fields, digest
            if base is not None:
                self._base = (digest, base)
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

        self.home_enu = scene_home_enu(self._base_scene())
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
        scene = self._base_scene()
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
        self._ending = None
        self._tasks.append(asyncio.create_task(self._ensure_hold(), name="hold"))
        self._move("holding", reason)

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
            try:
                self._check_battery()
                self._check_deviation()
            except Exception as e:  # the watch must go on
                log.exception("monitor")
                self._record("monitor_error", {"error": repr(e), "state": self.machine.state})

    def _check_battery(self) -> None:
        """Below ``mission.low_battery`` in the air: return along the flown path and land,
        whatever the approval policy (a hold or a new plan would only drain it)."""
        level = self._battery_low()
        if level is None or not self._may_be_airborne():
            return
        if self._ending or self.machine.state in ("returning", "landing"):
            return
        threshold = self.config.mission.low_battery
        reason = f"low battery: {100 * level:.0f} % < {100 * threshold:.0f} %"
        self._record("low_battery", {"battery": level, "threshold": threshold, "state": self.machine.state,
                                     "action": "return along the flown path and land"})
        self._drop_pending("low-battery")
        self._abort_current(reason)
        self.require_operator = True
        self._ending = "returning"
        self._start_flight(self._finish(land_only=False, reason=reason))

    def _check_deviation(self) -> None:
        """Leaving the plan being flown holds at once and replans from where the vehicle is."""
        if self.machine.state != "executing" or not self._link_alive() or self.map_fields is None:
            return
        pos = self._position()
        plan = self.plan_objects.get(self.current_plan_id)
        if pos is None or plan is None:
            return
        res = float(self.map_fields["resolution"])
        limit = self.config.vehicle.deviation_limit or 2 * res
        pts = np.asarray(plan.points)[:, :2]
        d = _polyline_distance(pts, np.asarray(pos[:2]))
        if d > limit and self.link.telemetry.in_air:
            self._safety_hold(f"the vehicle left its plan by {d:.2f} m (limit {limit:.2f} m)")
            self.request_plan("the vehicle left its plan")

    def _position(self):
        """Where the vehicle is: a fresh accepted external pose, unless the vehicle's own
        telemetry has since moved away from it by more than the pose tolerance; else the
        telemetry."""
        measured = self._measured_position()
        fresh = self.pose is not None and time.monotonic() - self.pose[1] < 2.0
        if fresh and (measured is None or _distance(self.pose[0], measured) <= self._pose_tolerance()):
            return self.pose[0]
        if self.link is not None and self.link.telemetry.position_enu is not None:
            return self.link.telemetry.position_enu
        return None

    def _measured_position(self):
        """The vehicle's own telemetry position while the link is alive, else None."""
        link = self.link
        if link is None or not link.link_alive:
            return None
        return link.telemetry.position_enu

    def _pose_tolerance(self) -> float:
        """Metres an external pose may differ from the telemetry (docs/protocol.md)."""
        if self.config.vehicle.pose_tolerance > 0:
            return self.config.vehicle.pose_tolerance
        res = float(self.map_fields["resolution"]) if self.map_fields is not None else 0.0
        return max(2 * res, _POSE_TOLERANCE_MIN)

    def _pose_problem(self, position) -> str:
        """Why an external pose is implausible ('' if it is not): it disagrees with the
        vehicle's own telemetry by more than the tolerance, or it jumped further from
        the last accepted pose than the vehicle could have flown since."""
        measured = self._measured_position()
        if measured is not None:
            d = _distance(position, measured)
            tolerance = self._pose_tolerance()
            if d > tolerance:
                return (f"pose {_fmt_point(position)} is {d:.2f} m from the vehicle's own position "
                        f"{_fmt_point(measured)} (tolerance {tolerance:.2f} m)")
        if self.pose is not None:
            d = _distance(position, self.pose[0])
            dt = time.monotonic() - self.pose[1]
            reach = self.config.vehicle.max_speed * dt + _POSE_JUMP_MARGIN
            if d > reach:
                return (f"pose {_fmt_point(position)} jumped {d:.2f} m in {dt:.2f} s from the last accepted "
                        f"pose; the vehicle can move at most {reach:.2f} m (vehicle.max_speed "
                        f"{self.config.vehicle.max_speed:g} m/s plus {_POSE_JUMP_MARGIN:g} m)")
        return ""

    # -- planning -------------------------------------------------------------------------------
    def _planning_scene(self):
        base = self._base_scene()
        start = list(base.start)
        contacts = None
        pos = self._position()
        # wherever the vehicle is, in the air or landed away from home (a `land` command):
        # a plan from the map's start would fly it there in a straight line first
        if pos is not None:
            cell = base.world_to_cell(pos[: base.ndim])
            if all(0 <= c < n for c, n in zip(cell, base.shape)) and not base.grid.is_blocked(cell):
                start = list(cell)
            if base.tether is not None:
                contacts = self._contacts(base, start)
        return _derive_scene(base, self.map_fields, start=start, poi=self.poi, rewards=self.rewards,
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
            revision = None
            # Whatever goes wrong in here (a scene that cannot be built, an overflow, a bug)
            # ends as `planning_failed` with its reason and a consistent state, never as a
            # planning task that died without a trace with the mission left in `planning`.
            try:
                scene = self._planning_scene()
                revision = P.scene_revision(scene)
                self.revision = revision
                if self.machine.state in ("idle", "awaiting_approval", "holding", "done", "failed"):
                    self.machine.move("planning", reason)
                self._record("planning", {"scene_revision": revision, "reason": reason, "start": list(scene.start)})
                t0 = time.perf_counter()
                plan, greedy = await self._plan_within_budget(scene_to_dict(scene))
                if seq != self._plan_seq:
                    self._record("plan_discarded", {"scene_revision": revision, "reason": "a newer scene arrived"})
                    continue
                self._on_plan(plan, revision, time.perf_counter() - t0, greedy)
                return
            except asyncio.CancelledError:
                raise
            except Exception as e:
                if seq != self._plan_seq:  # a newer request came meanwhile: plan that one
                    self._record("plan_discarded", {"scene_revision": revision,
                                                    "reason": f"a newer scene arrived (this one failed: {e!r})"})
                    continue
                if isinstance(e, SceneError):
                    why = f"cannot plan: {e}"
                else:
                    log.exception("planning")
                    why = f"planning failed: {e!r}"
                self._planning_failed(revision, why)
                return

    def _planning_failed(self, revision: str | None, reason: str) -> None:
        """Journal a failed planning job and leave `planning` for a consistent state. A plan
        still awaiting approval stays approvable only if it was planned on the very scene
        (and start) that failed now; otherwise it is superseded: it belongs to an older map."""
        try:
            self._record("planning_failed", {"scene_revision": revision, "reason": reason})
            log.warning("%s", reason)
            pending = self.pending_plan_id
            if pending is not None and (revision is None or self.plans[pending]["scene_revision"] != revision):
                self.pending_plan_id = None
                self._set_plan_state(pending, "superseded", f"the scene changed and could not be planned: {reason}")
            if self.machine.state == "planning":
                if self.pending_plan_id is not None:
                    self.machine.move("awaiting_approval",
                                      f"{reason}; plan {self.pending_plan_id} still awaits approval")
                else:
                    self.machine.move("holding" if self._airborne() else "idle", reason)
            elif self.machine.state == "awaiting_approval" and self.pending_plan_id is None:
                self.machine.move("holding" if self._airborne() else "idle", reason)
            else:
                self._publish_state()
        except Exception:  # the last resort: never let a failure report kill the planning task
            log.exception("reporting a planning failure")

    async def _plan_within_budget(self, scene_data: dict):
        """:func:`plan_job` in the worker, bounded by the planning budget
        (``planner.time_limit``, ``planner.max_labels``). A job still running at the limit
        (plus a short grace) is stopped: a worker process is killed and replaced (warmed
        up before the next job); a worker thread cannot be stopped, so it is abandoned to
        finish in the background and a fresh thread takes the next job.

        Raises
        ------
        PlanningBudgetExceeded
            Over the time budget (or from the job: over the label budget).
        """
        from planner.errors import PlanningBudgetExceeded

        cfg = self.config.planner
        if self._warming is not None:  # a replaced worker: warm before the clock starts
            warming, self._warming = self._warming, None
            with contextlib.suppress(Exception):
                await warming
        job = functools.partial(plan_job, scene_data, cfg.algorithm, cfg.max_cells, time_limit=cfg.time_limit,
                                max_labels=cfg.max_labels)
        future = self._loop.run_in_executor(self._executor, job)
        try:
            return await asyncio.wait_for(future, cfg.time_limit + _BUDGET_GRACE_S)
        except TimeoutError:
            self._replace_worker()
            raise PlanningBudgetExceeded(f"over the planning budget of {cfg.time_limit:g} s (planner.time_limit): "
                                         "the planning job was stopped") from None

    def _replace_worker(self) -> None:
        """Stop the planning worker (a job ran over its budget) and start a new one."""
        old = self._executor
        if isinstance(old, concurrent.futures.ProcessPoolExecutor):
            for process in list((getattr(old, "_processes", None) or {}).values()):
                with contextlib.suppress(Exception):
                    process.kill()
            new = concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
        else:
            new = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="vantage-planner")
        old.shutdown(wait=False, cancel_futures=True)
        self._executor = new
        self._closers.append(lambda: new.shutdown(wait=False, cancel_futures=True))
        self._warming = self._loop.run_in_executor(new, _warm_up, self.config.planner.algorithm)
        self._record("planner_restarted", {"reason": "a planning job ran over its budget",
                                           "worker": self.config.planner.worker})

    def _airborne(self) -> bool:
        """The vehicle says it is in the air (the link's telemetry is settled)."""
        return self.link is not None and self.link.telemetry.in_air

    def _may_be_airborne(self) -> bool:
        """In the air by its own word or by its altitude above home: the safety side, for
        deciding whether a restarted service must hold and ask."""
        return self._airborne() or (self.link is not None and _above_home(self.link.telemetry, self.home_enu))

    def _on_plan(self, plan, revision: str, elapsed: float, greedy=None) -> None:
        plan_id = uuid.uuid4().hex[:10]
        msg = P.plan_to_payload(plan, plan_id=plan_id, scene_revision=revision, time=time.time(), greedy=greedy)
        # Nothing non-finite is journaled or published: the journal could not be read back
        # and the wire refuses it. The greedy comparison is only informative: drop it; a
        # non-finite plan is a failed planning job.
        bad = P.first_non_finite(msg)
        if bad is not None and bad[0].startswith("$.greedy"):
            msg.pop("greedy")
            bad = P.first_non_finite(msg)
        if bad is not None:
            self._planning_failed(revision, f"planning failed: the plan's {bad[0][2:]} is {bad[1]!r}, not a finite "
                                            "number; it is not proposed")
            return
        if self.pending_plan_id is not None:
            old, self.pending_plan_id = self.pending_plan_id, None
            self._set_plan_state(old, "superseded", f"replaced by {plan_id}")
        self.plans[plan_id] = msg
        self.plan_objects[plan_id] = plan
        self._record("plan", {**msg, "planning_s": float(elapsed)})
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
            # Every query gets a reply, whatever it holds and whatever happens on the loop.
            try:
                raw = query.payload.to_bytes() if query.payload is not None else b""
                fut = asyncio.run_coroutine_threadsafe(self.command(name, raw, str(query.parameters)), self._loop)
                reply = fut.result(_COMMAND_REPLY_S)
            except concurrent.futures.TimeoutError:
                reply = P.reply_to_payload(name, False, self.machine.state,
                                           f"service busy: no answer within {_COMMAND_REPLY_S:g} s; "
                                           "the command may still take effect (see events)")
            except Exception as e:
                reply = P.reply_to_payload(name, False, self.machine.state, f"service error: {e!r}")
            try:
                payload = P.encode(reply)
            except (TypeError, ValueError) as e:
                payload = P.encode(P.reply_to_payload(name, False, self.machine.state, f"service error: {e!r}"))
            query.reply(query.key_expr, payload)

        return handler

    async def command(self, name: str, raw: bytes = b"", parameters: str = "") -> dict:
        """Run one command and return its reply payload (journaled both ways). Never
        raises: a malformed command is refused (journaled as ``rejected`` with a preview of
        the payload, counted, and answered)."""
        try:
            cmd = P.command_from_payload(name, raw, parameters)
        except P.ProtocolError as e:
            return self._refuse_command(name, e, raw)
        except Exception as e:  # a bug must not leave a query unanswered; journal it
            log.exception("command %s", name)
            return self._refuse_command(name, P.ProtocolError("invalid", "$", f"internal error: {e!r}"), raw)
        self._record("command", cmd)
        try:
            ok, reason = self._do_command(cmd)
        except Exception as e:
            log.exception("command %s", name)
            ok, reason = False, f"service error: {e!r}"
        reply = P.reply_to_payload(name, ok, self.machine.state, reason, cmd.get("plan_id"))
        self._record("reply", reply)
        return reply

    def _refuse_command(self, name: str, error: P.ProtocolError, raw: bytes) -> dict:
        self._reject("command", error, len(raw), raw, command=name)
        reply = P.reply_to_payload(name, False, self.machine.state, str(error))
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
        """Run a command; ``(True, '')`` when it took effect, else ``(False, why)``.
        docs/mission.md ("Commands in each state") has the table this implements."""
        name = cmd["command"]
        state = self.machine.state
        if name in ("approve", "reject"):
            problem = self._check_pending(cmd.get("plan_id"))
            if problem:
                return False, problem
            if state in ("returning", "landing"):
                return False, f"the mission is {state}"
            if name == "approve":
                problem = self._approve(cmd["plan_id"], by=cmd.get("console") or "operator")
                return not problem, problem
            self.pending_plan_id = None
            self._set_plan_state(cmd["plan_id"], "rejected", "rejected by the operator")
            if state in ("awaiting_approval", "planning"):
                self.machine.move("holding" if self._airborne() else "idle", "plan rejected")
            return True, ""
        if name == "replan":
            if self.map_fields is None:
                return False, "no map yet"
            if state in ("returning", "landing") or self._ending:
                return False, f"the mission is {self._ending or state}"
            self.request_plan("replan command")
            return True, ""
        if name == "hold":
            if not self._link_alive():
                return False, "no vehicle link"
            if not self._airborne():
                return False, "the vehicle is not in the air"
            self._safety_hold("hold command")
            return True, ""
        if name in ("land", "return", "abort"):
            ending = self._ending or (state if state in ("returning", "landing") else None)
            if ending == "landing":
                return False, "already landing"
            if ending == "returning" and name != "land":
                return False, "already returning (land to land where the vehicle is)"
            active = self._vehicle_active()
            if not self._link_alive() and (name != "abort" or active or state in AIRBORNE_STATES):
                return False, "no vehicle link"
            if not active:
                if name != "abort":
                    return False, "the vehicle is not in the air"
                self._drop_pending(name)
                if state not in ("idle", "done"):
                    self._to_safe_state("abort command on the ground")
                return True, ""
            self._drop_pending(name)
            self._abort_current(f"interrupted by the {name} command")
            # armed but not yet in the air (taking off): nothing was flown; land at once
            land_only = name == "land" or not self._may_be_airborne()
            self._ending = "landing" if land_only else "returning"
            self._start_flight(self._finish(land_only=land_only, reason=f"{name} command"))
            return True, ""
        return False, f"unknown command {name}"

    def _drop_pending(self, by: str) -> None:
        if self.pending_plan_id is not None:  # say so on `plan`, or a console shows it proposed forever
            dropped, self.pending_plan_id = self.pending_plan_id, None
            self._set_plan_state(dropped, "rejected", f"dropped by the {by} command")

    def _link_alive(self) -> bool:
        return self.link is not None and self.link.link_alive

    def _vehicle_active(self) -> bool:
        """The vehicle may be flying or about to: in the air (or above home), or a flight
        task (take-off, path, hold at the viewpoint, return) running. Armed on the ground
        after a landing is not flying (the autopilot disarms by itself)."""
        task = self._flight_task
        running = task is not None and not task.done()
        return running or self._may_be_airborne()

    def _move(self, new: str, reason: str) -> None:
        """Move to ``new``, through ``failed`` when the table has no direct move (e.g. a
        vehicle in the air again after ``done``)."""
        m = self.machine
        if m.state != new and not m.can(new) and m.can("failed"):
            m.move("failed", reason)
        m.move(new, reason)

    def _battery_low(self) -> float | None:
        """The battery fraction when the link reports it below ``mission.low_battery``."""
        threshold = self.config.mission.low_battery
        if threshold <= 0 or not self._link_alive():
            return None
        level = self.link.telemetry.battery
        return level if level is not None and level < threshold else None

    def _flight_blocker(self) -> str:
        """Why a plan cannot be flown now ('' if it can): the state, the link, the battery."""
        state = self.machine.state
        if self._ending or state in ("returning", "landing"):
            return f"the mission is {self._ending or state}"
        if state != "executing" and not self.machine.can("executing"):
            return f"the mission is {state}; replan first"
        if self.link is None and not self._connecting:
            return "no vehicle link"
        if self.link is not None and not self.link.link_alive:
            return "no vehicle link"
        level = self._battery_low()
        if level is not None:
            return (f"battery at {100 * level:.0f} %, below the low-battery threshold of "
                    f"{100 * self.config.mission.low_battery:.0f} %")
        return ""

    def _abort_current(self, reason: str) -> None:
        """The plan being flown will not reach its end: say so on ``plan`` (``aborted``),
        or every console shows it approved for ever."""
        plan_id = self.current_plan_id
        if plan_id is not None and self.plans.get(plan_id, {}).get("state") == "approved":
            self._set_plan_state(plan_id, "aborted", reason)

    def _approve(self, plan_id: str, by: str) -> str:
        """Approve and fly ``plan_id``; returns '' or why it cannot be flown now (then the
        plan stays pending and, approved by policy, waits for the operator)."""
        problem = self._flight_blocker()
        if problem:
            if by == "policy":
                self.require_operator = True
                self._record("approval_withheld", {"plan_id": plan_id, "reason": problem})
                if self.machine.state in ("planning", "holding"):
                    self.machine.move("awaiting_approval", f"plan {plan_id} needs approval: {problem}")
                else:
                    self._publish_state()
            return problem
        self.pending_plan_id = None
        if self.current_plan_id and self.plans[self.current_plan_id]["state"] == "approved":
            self._set_plan_state(self.current_plan_id, "superseded", f"replaced by {plan_id}")
        self.current_plan_id = plan_id
        self.require_operator = False
        self._set_plan_state(plan_id, "approved", f"approved by {by}")
        self.progress = (0, len(self.plan_objects[plan_id].cells))
        self._start_flight(self._fly(plan_id))
        return ""

    # -- flight -------------------------------------------------------------------------------
    def _start_flight(self, coro) -> None:
        previous = self._flight_task

        async def run():
            try:
                if previous is not None and not previous.done():
                    previous.cancel()
                    with contextlib.suppress(BaseException):
                        await previous
            except BaseException:
                coro.close()  # replaced before it started
                raise
            try:
                await coro
            except asyncio.CancelledError:
                raise
            except Exception as e:  # a bug must never leave the mission wedged in silence
                log.exception("flight task")
                self._record("flight_error", {"error": repr(e), "state": self.machine.state,
                                              "plan_id": self.current_plan_id})
                self._abort_current(f"flight error: {e!r}")
                self._to_safe_state(f"flight error: {e!r}")
            finally:
                if self._flight_task is asyncio.current_task():
                    self._ending = None

        self._flight_task = asyncio.create_task(run(), name="flight")

    def _to_safe_state(self, reason: str) -> None:
        """Move to a state that matches the vehicle: holding (and hold) when it may be in
        the air, else idle; through ``failed`` when the table allows no direct move."""
        try:
            airborne = self._may_be_airborne()
            target = "holding" if airborne else "idle"
            m = self.machine
            if m.state != target and not m.can(target) and m.can("failed"):
                m.move("failed", reason)
            if m.state == target or m.can(target):
                m.move(target, reason)
            if airborne:
                self._tasks.append(asyncio.create_task(self._ensure_hold(), name="hold"))
        except Exception:  # the last line of defence must not raise
            log.exception("safe state")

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
        if isinstance(event, LinkDown):
            # whatever answers when the link returns (the same vehicle or another), the
            # next plan waits for the operator; commands that need a vehicle are refused
            self.require_operator = True
            data["next_plan"] = "waits for the operator's approval"
        if isinstance(event, StatusMessage):
            data["severity"] = event.severity
        self._record(kind, data)

    def _flight_params(self):
        res = float(self.map_fields["resolution"])
        radius = self.config.vehicle.acceptance or min(0.1, 0.3 * res)
        return self.config.vehicle.speed, radius

    def _route_problem(self, scene, here, path_enu) -> str:
        """Why flying from ``here`` (the vehicle's measured map ENU position) through
        ``path_enu`` is unsafe on ``scene`` (the scene in force, from the map's start):
        :func:`planner.route.route_problem` with the tether's contacts from the flown path."""
        from planner.route import route_problem

        contacts = None
        if scene.tether is not None:
            contacts = self._contacts(scene, scene.world_to_cell(np.asarray(here)[: scene.ndim]))
        altitude = float(path_enu[0][2]) if scene.ndim == 2 and len(path_enu) else None
        return route_problem(scene, [here, *path_enu], contacts=contacts, altitude=altitude)

    def _refuse_route(self, plan_id: str | None, reason: str, route: str = "plan") -> None:
        """A route failed the check before any setpoint: journal it, reject the plan, hold
        (or stay on the ground) and ask the operator for the next plan."""
        self._record("plan_refused", {"plan_id": plan_id, "route": route, "reason": reason})
        if plan_id is not None and self.plans.get(plan_id, {}).get("state") in ("approved", "proposed"):
            self._set_plan_state(plan_id, "rejected", reason)
        self.require_operator = True  # a plan made from the same start could fail the same way
        self._to_safe_state(f"{route} refused: {reason}")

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
            self._refuse_route(plan_id, reason)
            self.request_plan(reason)
            return
        deadline = time.monotonic() + self.config.vehicle.connect_timeout + _SETTLE_S
        while self.link is None:  # approved while the first connection settles
            if time.monotonic() > deadline:
                self._refuse_route(plan_id, "no vehicle link")
                return
            await asyncio.sleep(0.1)
        link = self.link
        path = scene_path_enu(plan.points, scene)
        here = link.telemetry.position_enu
        if not link.link_alive or here is None:
            self._refuse_route(plan_id, "no vehicle link" if not link.link_alive else "the vehicle reports no position")
            return
        problem = self._route_problem(scene, here, path)
        if problem:  # the first leg, from where the vehicle really is, included
            self._refuse_route(plan_id, f"route of plan {plan_id} from the vehicle's measured position: {problem}")
            self.request_plan("the approved route was refused")
            return
        if self.machine.state != "executing" and not self.machine.can("executing"):
            self._refuse_route(plan_id, f"the mission is {self.machine.state}")
            return
        self.machine.move("executing", f"flying plan {plan_id}")
        try:
            if not self._airborne():
                # self.flown is kept: empty after a return home, else (landed elsewhere) it
                # is where the tether lies, for the tether checks and a later `return`
                await link.wait_ready(self.config.vehicle.connect_timeout)
                await link.arm()
                altitude = float(path[0][2] - self.home_enu[2])
                self._record("takeoff", {"altitude": altitude})
                await link.takeoff(altitude)
                here = link.telemetry.position_enu
                problem = self._route_problem(scene, here, path) if here is not None else "no position"
                if problem:  # drifted during the take-off
                    self._abort_current(problem)
                    self._refuse_route(plan_id, f"route of plan {plan_id} after the take-off: {problem}")
                    return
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
            self.require_operator = True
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
            self._ending = "returning"
            await self._finish(land_only=False, reason=f"held {hold:g} s at the viewpoint")

    async def _finish(self, *, land_only: bool, reason: str) -> None:
        """Return along the flown path (unless ``land_only``; the route checked first,
        as any other), land, done."""
        from vehicle.errors import LinkLost

        link = self.link
        speed, radius = self._flight_params()
        try:
            if link is None or not link.link_alive:
                raise LinkLost("land" if land_only else "return", "no vehicle link")
            if not land_only and self.flown:
                back = list(reversed(self.flown))
                here = link.telemetry.position_enu
                if here is not None and len(back) > 1 and np.allclose(back[0], here, atol=radius):
                    back = back[1:]
                home = self.home_enu
                back.append((home[0], home[1], back[-1][2]))
                scene = P.scene_from_payload(self.map_fields, start=_map_start(self.map_fields), max_cells=10**9)
                problem = (self._route_problem(scene, here, np.array(back)) if here is not None
                           else "the vehicle reports no position")
                if problem and self._battery_low() is None:
                    self._refuse_route(None, f"return along the flown path: {problem}", route="return")
                    return
                if problem:  # no safe way back and little battery left: land where it is
                    self._record("plan_refused", {"plan_id": None, "route": "return", "reason": problem})
                    land_only, reason = True, f"{reason}; the return was refused ({problem})"
                else:
                    self._move("returning", reason)
                    await link.fly(np.array(back), speed=speed, acceptance_radius=radius, acceleration=speed,
                                   record=False, label="return along the flown path")
            self._move("landing", reason if land_only else "returned")
            self._ending = "landing"
            await link.land()
            self.flown.clear()
            self.machine.move("done", "landed")
        except asyncio.CancelledError:
            raise
        except VantageError as e:
            self._record("vehicle_error", {"step": getattr(e, "step", "finish"), "error": str(e)})
            if self.machine.can("failed"):
                self.machine.move("failed", str(e))
            else:
                self._to_safe_state(str(e))

    # -- restart ------------------------------------------------------------------------------
    def _resume(self, previous_state: str | None) -> None:
        """Read the journal back: scene, plans, flown path; resume in a safe state.

        An entry that cannot be parsed or re-validated (an older version journaled an
        infinite reward, a blob was lost in a recovery...) is skipped with a
        ``resume_warning`` naming it: a bad entry must never stop the service from
        starting, which under systemd would be a restart loop with the vehicle maybe
        in the air.
        """
        j = self.journal

        def skip(entry, what: str, error) -> None:
            if type(error) is KeyError:  # a blob (or a field) the journal does not have
                reason = f"{error.args[0]!r} is missing from the journal"
            elif isinstance(error, (VantageError, KeyError)):
                reason = str(error)
            else:
                reason = f"{type(error).__name__}: {error}"
            self._record("resume_warning", {"seq": entry["seq"], "kind": entry["kind"], "skipped": what,
                                            "reason": entry.get("error") or reason})

        def data_of(entry) -> dict:
            if not isinstance(entry["data"], dict):
                raise ValueError("the entry's data is not a JSON object")
            return entry["data"]

        scene = j.last("scene")
        base = None
        if scene is not None:
            try:
                d = data_of(scene)
                map_fields = j.blob(d["map"]) if d.get("map") else None
                rewards = np.array(j.blob(d["rewards"]), dtype=np.float64) if d.get("rewards") else None
                poi = P.poi_from_payload(d["poi"]) if d.get("poi") else None
                if rewards is not None and not np.isfinite(rewards).all():
                    raise ValueError("the rewards hold a non-finite number")
                if map_fields is not None:  # what was accepted then must still be a scene now
                    base = P.scene_from_payload(map_fields, start=_map_start(map_fields), poi=poi, rewards=rewards,
                                                max_cells=10**9)
                self.map_fields, self.map_hash, self.rewards, self.poi = map_fields, d.get("map"), rewards, poi
            except Exception as e:  # whatever is wrong with it: start without a scene
                skip(scene, "the last scene: the service starts with no scene", e)
                base = None
        for e in j.entries("plan"):
            try:
                msg = {k: v for k, v in data_of(e).items() if k != "planning_s"}
                plan = P.plan_from_payload(msg)[0]
            except Exception as err:  # not a plan this version can publish or fly
                skip(e, f"plan {e['data'].get('id') if isinstance(e['data'], dict) else '?'}", err)
                continue
            self.plans[msg["id"]] = msg
            self.plan_objects[msg["id"]] = plan
        for e in j.entries("plan_state"):
            d = e["data"] if isinstance(e["data"], dict) else {}
            if d.get("id") in self.plans and d.get("state") in P.PLAN_STATES:
                self.plans[d["id"]]["state"] = d["state"]
        takeoff = j.last("takeoff")
        landed = True
        if takeoff is not None:
            landed = any(isinstance(e["data"], dict) and e["data"].get("to") in ("done", "idle")
                         for e in j.entries("state", since=takeoff["seq"]))
            if not landed:  # after a landing the flown path no longer matters (see docs/mission.md)
                for e in j.entries("progress", since=takeoff["seq"]):
                    try:
                        point = tuple(float(v) for v in data_of(e)["position"])
                        if len(point) != 3 or not all(math.isfinite(v) for v in point):
                            raise ValueError(f"position {point} is not three finite numbers")
                    except Exception as err:  # a waypoint the return path cannot use
                        skip(e, "a flown waypoint", err)
                        continue
                    self.flown.append(point)
        for plan_id, msg in self.plans.items():
            if msg["state"] == "approved":
                self.current_plan_id = plan_id
            if msg["state"] == "proposed":
                self._set_plan_state(plan_id, "superseded", "the service restarted")
        if self.home_enu is None and base is not None:
            from vehicle.frames import scene_home_enu

            self.home_enu = scene_home_enu(base)
        if previous_state not in STATES:
            self._record("resume_warning", {"seq": None, "kind": "state", "skipped": "the last state",
                                            "reason": f"unknown state {previous_state!r}: resuming as if airborne"})
            previous_state = "holding"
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


#: Smallest tolerance (metres) between an external pose and the vehicle's telemetry; the
#: default tolerance is the larger of this and two cells.
_POSE_TOLERANCE_MIN = 1.0
#: Metres an external pose may jump on top of ``vehicle.max_speed`` times the time since
#: the last accepted pose (localisation noise).
_POSE_JUMP_MARGIN = 0.5


def _distance(a, b) -> float:
    """Euclidean distance over the coordinates both points have, metres."""
    n = min(len(a), len(b))
    return float(np.linalg.norm(np.asarray(a[:n], dtype=np.float64) - np.asarray(b[:n], dtype=np.float64)))


def _fmt_point(p) -> str:
    return "(" + ", ".join(f"{float(v):.2f}" for v in p) + ")"


#: Seconds a command query waits for the loop's answer before it is told the service is busy.
_COMMAND_REPLY_S = 10.0
#: Seconds to wait after connecting for the vehicle's telemetry to be complete (two
#: heartbeats at PX4's 1 Hz, with a margin).
_SETTLE_S = 3.0
#: Metres above home from which a vehicle counts as possibly in the air, whatever its
#: in-air flag says.
_AIRBORNE_HEIGHT = 0.1


def _above_home(t, home_enu) -> bool:
    p = t.position_enu
    return p is not None and home_enu is not None and p[2] - home_enu[2] > _AIRBORNE_HEIGHT


#: Input topics that change the scene: checked off the loop, in the order they arrived.
_SCENE_TOPICS = ("map", "poi", "rewards")
#: Bytes of map, POI and rewards messages that may wait to be checked; more are refused
#: (``busy``): a flood must not fill the memory while the checker works through it.
_SCENE_BACKLOG_BYTES = 64_000_000


def _derive_scene(base, fields: dict, *, start=None, poi=None, rewards=None, contacts=None, max_cells: int):
    """The scene :func:`mission.protocol.scene_from_payload` builds from the map ``fields``
    with this start, POI, rewards and tether contacts, made from the map's ``base`` scene
    (:meth:`MissionService._base_scene`) without parsing the map again; checked the same way.

    Raises
    ------
    SceneError
        When they do not fit together (rewards of another shape, start blocked...).
    """
    start = tuple(int(c) for c in (base.start if start is None else start))
    tether = base.tether
    if tether is not None:
        # a map without an anchor has the tether tied at the vehicle's start (scene format)
        anchor = tether.anchor if (fields.get("tether") or {}).get("anchor") is not None else start
        tether = dataclasses.replace(tether, anchor=tuple(anchor), contacts=tether.contacts if contacts is None
                                     else tuple(tuple(int(v) for v in c) for c in contacts))
    values = None if rewards is None else np.asarray(rewards, dtype=np.float64)
    scene = dataclasses.replace(base, start=start, poi=poi, rewards=values, tether=tether)
    return scene.validate(max_cells=max_cells)


def _map_start(fields: dict) -> list[int]:
    return list(fields["start"]) if "start" in fields else P._first_free(fields)


def _cells_between(a, b, shape=None, limit: int | None = None) -> list[tuple[int, ...]]:
    """Cells on the straight line from cell ``a`` to cell ``b``, both included.

    With ``shape``, only the cells inside a grid of that shape: the line is clipped to the
    grid's box first, so the work is bounded by the grid (the dominant axis advances one
    cell per step), not by how far ``b`` is. With ``limit``, at most that many cells.
    """
    n = max(max(abs(int(q) - int(p)) for p, q in zip(a, b)), 1)
    k0, k1 = 0, n
    if shape is not None:
        lo, hi = 0.0, 1.0  # the part of the line in the box [-0.5, size - 0.5] on every axis
        for p, q, size in zip(a, b, shape):
            d = float(int(q) - int(p))
            if d == 0:
                if not -0.5 <= p <= size - 0.5:
                    return []
                continue
            t0, t1 = (-0.5 - p) / d, (size - 0.5 - p) / d
            lo, hi = max(lo, min(t0, t1)), min(hi, max(t0, t1))
        if lo > hi:
            return []
        k0, k1 = max(0, math.floor(lo * n) - 1), min(n, math.ceil(hi * n) + 1)
    out = []
    for k in range(k0, k1 + 1):
        c = tuple(int(round(p + (q - p) * k / n)) for p, q in zip(a, b))
        if shape is not None and not all(0 <= v < size for v, size in zip(c, shape)):
            continue
        if not out or out[-1] != c:
            out.append(c)
            if limit is not None and len(out) >= limit:
                break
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
