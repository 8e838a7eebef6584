"""Planning: the job that runs in the worker, the worker and its budget, and the
service's planning loop.

:func:`plan_job` runs in the worker (a process by default) and keeps the POI's viewpoint
quality between jobs. :class:`PlanningWorker` owns the worker and bounds every job by
the planning budget, replacing a worker that ran over it. :class:`PlanningMixin` is the
service's part: requests coalesce (the latest wins), each ends as a plan proposed (and
maybe approved by policy) or as ``planning_failed`` with its reason.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import dataclasses
import functools
import hashlib
import json
import logging
import math
import multiprocessing
import os
import shutil
import tempfile
import threading
import time
import uuid

import numpy as np

from planner.errors import SceneError, VantageError

from .. import protocol as P

log = logging.getLogger("mission.service")

#: The POI's viewpoint quality per cell for the last few (map, POI, reward tunables),
#: kept in the worker between jobs. Its line-of-sight test is about 2/3 of planning a
#: 100x100 map, and a replan on the same map and POI (the vehicle left its plan, a
#: ``replan`` command, a restart, a tether change) needs the same values again. A new map
#: or POI misses: nothing about the previous map is reused for it.
_QUALITY_CACHE: collections.OrderedDict[str, np.ndarray] = collections.OrderedDict()
_QUALITY_CACHE_SIZE = 4
#: Share of the planning budget kept back for what follows the search (the greedy
#: comparison's check, returning the plan), so that a planner that stops by itself
#: returns before the service stops the job.
_BUDGET_MARGIN = 0.1
#: How often an improving exact search reports its progress to the service (seconds).
_PROGRESS_EVERY_S = 0.5
#: Seconds the service waits past the planning budget before it stops the job.
_BUDGET_GRACE_S = 2.0
#: How long a stopped improvement may take to notice before its worker is replaced (seconds).
_STOP_GRACE_S = 0.25

#: How long a proposal waits, unreplaced, before the improvement starts on it (seconds).
_IMPROVE_SETTLE_S = 0.3


async def _unless_stopped(stop: StopFlag, future) -> bool:
    """Wait for ``future`` unless ``stop`` is set first (looked at every 50 ms: a worker
    process sets it as a file); whether it was not."""
    while not future.done():
        if stop.is_set():
            return False
        await asyncio.wait({future}, timeout=0.05)
    return not stop.is_set()


async def _settle(stop: StopFlag, seconds: float) -> bool:
    """Wait ``seconds`` unless ``stop`` is set first; whether it was not."""
    sleep = asyncio.ensure_future(asyncio.sleep(seconds))
    try:
        return await _unless_stopped(stop, sleep)
    finally:
        sleep.cancel()


def _quality_key(scene) -> str | None:
    """What the POI-derived viewpoint quality depends on, hashed; None when the scene
    gives its rewards (or has no POI)."""
    if scene.rewards is not None or scene.poi is None:
        return None
    h = hashlib.sha256(np.ascontiguousarray(scene.blocked, dtype=bool).tobytes())
    h.update(repr((scene.blocked.shape, float(scene.resolution), tuple(scene.origin_array.tolist()),
                   float(scene.altitude), scene.poi, scene.reward_config)).encode())
    return h.hexdigest()


def _with_cached_quality(scene):
    """``scene`` with its viewpoint quality from the cache when it is there (and whether
    it was), else as it is, its quality cached for the next job."""
    key = _quality_key(scene)
    quality = _QUALITY_CACHE.get(key) if key is not None else None
    if quality is not None:
        _QUALITY_CACHE.move_to_end(key)
        return dataclasses.replace(scene, rewards=quality), True  # the same values, without the line of sight
    if key is not None:
        _QUALITY_CACHE[key] = scene.viewpoint_quality
        while len(_QUALITY_CACHE) > _QUALITY_CACHE_SIZE:
            _QUALITY_CACHE.popitem(last=False)
    return scene, False


class StopFlag:
    """A stop signal that a worker process sees as well as a thread: a file that exists
    once set (``exact`` checks ``is_set()`` at every node). Picklable: a path."""

    def __init__(self, directory: str):
        fd, self.path = tempfile.mkstemp(dir=directory, prefix="stop-")
        os.close(fd)
        os.unlink(self.path)
        self.why: str | None = None  # who stopped it (the service's side only)
        self._set = False  # seen by a worker thread (the same object) even once the file is gone

    def set(self, why: str | None = None) -> None:
        if why is not None:
            self.why = why
        self._set = True
        with open(self.path, "w"):
            pass

    def is_set(self) -> bool:
        return self._set or os.path.exists(self.path)

    def discard(self) -> None:
        with contextlib.suppress(OSError):
            os.unlink(self.path)


class ProgressFile:
    """The improving search's latest progress (incumbent, bound, gap), for the service to
    read while the job runs: a worker process cannot call back, so the planner's progress
    callback (this object) replaces a small JSON file and :meth:`read` takes the last one.
    Picklable: a path."""

    def __init__(self, directory: str):
        fd, self.path = tempfile.mkstemp(dir=directory, prefix="progress-", suffix=".json")
        os.close(fd)
        os.unlink(self.path)

    def __call__(self, report: dict) -> None:
        tmp = self.path + ".tmp"
        with open(tmp, "w") as f:
            json.dump({k: v for k, v in report.items() if isinstance(v, (int, float))}, f)
        os.replace(tmp, self.path)  # a reader sees the old report or the new one, never half

    def read(self) -> dict | None:
        """The last report, or None (none yet, or unreadable)."""
        try:
            with open(self.path) as f:
                return json.load(f)
        except (OSError, ValueError):
            return None

    def discard(self) -> None:
        for path in (self.path, self.path + ".tmp"):
            with contextlib.suppress(OSError):
                os.unlink(path)


def plan_job(scene_data: dict, algorithm: str, max_cells: int, *, greedy: bool = True,
             time_limit: float | None = None, max_labels: int | None = None, stop=None, progress=None):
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
    stop : StopFlag, optional
        ``exact`` returns its best plan so far once it is set (``stats.stopped``).
    progress : ProgressFile, optional
        ``exact`` reports its incumbent, bound and gap to it twice a second.

    Returns
    -------
    (Plan, Plan or None)
        The plan, and with ``greedy`` the minimum-risk path to the single best viewpoint
        on the same problem (:func:`planner.greedy_plan`, the operator's comparison);
        None when there is none (no reward anywhere, unreachable, or not asked).
        ``(None, None)`` when ``stop`` was set before the search began.

    Raises
    ------
    PlanningBudgetExceeded
        When the search is over the label budget.
    """
    from planner import Problem, plan_scene, scene_from_dict

    t0 = time.perf_counter()
    scene, cached = _with_cached_quality(scene_from_dict(scene_data, max_cells=max_cells))
    if stop is not None and stop.is_set():  # (stopped while this job waited or built its scene)
        return None, None
    problem = Problem(scene)
    options = {}
    if algorithm == "exact" and time_limit is not None:
        _ = scene.viewpoint_quality  # part of the budget: the search gets what is left
        if stop is not None and stop.is_set():
            return None, None
        left = time_limit * (1 - _BUDGET_MARGIN) - (time.perf_counter() - t0)
        options["time_limit"] = max(0.0, left)
    elif algorithm in ("approx", "approx-python") and max_labels is not None:
        options["max_labels"] = max_labels
    if algorithm == "exact" and stop is not None:
        options["stop"] = stop
    if algorithm == "exact" and progress is not None:
        options.update(progress=progress, progress_every=_PROGRESS_EVERY_S)
    plan = plan_scene(scene, algorithm, problem=problem, **options)
    plan.evaluation = None  # not needed across the border, and heavy to pickle
    elapsed = plan.stats["service_planning_s"] = time.perf_counter() - t0
    plan.stats["viewpoint_quality"] = "cached" if cached else "computed"
    if time_limit is not None:
        plan.stats["budget_s"] = time_limit
        if plan.stats.get("stopped") == "time_limit":
            plan.stats["cut"] = f"over the planning budget of {time_limit:g} s: the best plan so far"
    if greedy and time_limit is not None and elapsed > time_limit / 2:
        plan.stats["greedy"] = f"skipped: the plan took {elapsed:.1f} s of the {time_limit:g} s budget"
        greedy = False
    return plan, (_greedy_comparison(problem, plan) if greedy else None)


def _greedy_comparison(problem, plan):
    """The greedy comparison of :func:`plan_job` (None when there is none); its time goes
    in ``plan.stats['greedy_s']``."""
    from planner import PlanningError, greedy_plan
    from planner.errors import PlanningBudgetExceeded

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
    return comparison


def _warm_up(algorithm: str, tethered: bool = False) -> bool:
    """Plan a tiny scene once, so that compiled planners are compiled before the first map."""
    tiny = {"format": "vantage.scene/1", "resolution": 1.0, "occupancy": ["...", ".#.", "..."], "start": [0, 0],
            "connectivity": 8, "rewards": [[0, 0, 0], [0, 0, 0], [0, 0, 1]]}
    from planner.reward import load_line_of_sight

    plan_job(tiny, algorithm, 100)
    if tethered:
        # the improvement's worker: the tethered searches are kernels of their own (loading one
        # takes a few tenths of a second, which a first tethered job would spend with its stop
        # unheeded). Not the planning worker's: the service listens after its warm-up, and on a
        # machine with no kernel cache this would compile them first (tens of seconds)
        plan_job({**tiny, "tether": {"max_length": 5.0}}, algorithm, 100)
    # the line-of-sight kernel is compiled on the first POI otherwise (seconds, in a job's budget)
    load_line_of_sight()
    return True


#: The improvement's worker process runs at this niceness: it is background work, and on a
#: loaded machine the planning worker and the service come first (a thread cannot be niced).
_IMPROVER_NICE = 19


#: How often a worker process checks that the service that started it is still there (s).
_PARENT_POLL_S = 0.5


def _worker_init(nice: int, parent: int) -> None:
    """A worker process's start: its niceness, and a watch that ends it once ``parent``
    (the service) is gone. A pool worker holds both ends of its own job pipe, so it never
    sees the service die: killed (``kill -9``, the OOM killer) or leaving by ``os._exit``
    before the pool's thread told the worker to stop, the service would leave it idle
    for ever, one more at every restart of a ground station's unit."""
    if nice:
        with contextlib.suppress(OSError, AttributeError):
            os.nice(nice)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(_PARENT_POLL_S)
        os._exit(0)

    threading.Thread(target=watch, name="vantage-parent-watch", daemon=True).start()


def _new_executor(process: bool, nice: int = 0):
    if process:
        return concurrent.futures.ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                                      initializer=_worker_init, initargs=(nice, os.getpid()))
    return concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="vantage-planner")


def _retrieved(future) -> None:
    """Take a background future's exception (a warm-up in a worker killed meanwhile), so
    that asyncio does not report it as never retrieved; the next job shows any real fault."""
    if not future.cancelled():
        future.exception()


def _kill(executor) -> None:
    """Kill a process executor's worker now and shut the executor down (a thread
    executor's running job cannot be stopped: it is abandoned to finish)."""
    if isinstance(executor, concurrent.futures.ProcessPoolExecutor):
        for worker in list((getattr(executor, "_processes", None) or {}).values()):
            with contextlib.suppress(Exception):
                worker.kill()
    executor.shutdown(wait=False, cancel_futures=True)


class PlanningWorker:
    """The planning worker (``planner.worker``: a process, or a thread) and the planning
    budget every job runs under (``planner.time_limit``, ``planner.max_labels``).

    Parameters
    ----------
    config : ServiceConfig
        Read at each job (its ``planner`` section).
    record : callable
        ``record(kind, data)``: the service's journal (``planner_restarted``).
    closers : list
        The service's closers, to which each worker's shutdown is added.
    """

    def __init__(self, config, record, closers: list):
        self.config = config
        self._record = record
        self._closers = closers
        self._executor = None
        self._warming = None  # a replaced worker's warm-up (see _replace)
        # The anytime improvement runs in a worker of its own (the same kind), so that a new
        # map never waits for it: it is told to stop and, if it has not within
        # _STOP_GRACE_S, its worker is killed and replaced (a process; a thread finishes
        # its node). Started by the first improvement, after the first plan: at the
        # service's start it would compete with the planning worker's warm-up (a cold
        # cache compiles there) for the CPU.
        self._improver = None
        self._improver_warming = None

    async def start(self) -> None:
        """Start the worker and warm it up (compiled planners compile here, not in a job)."""
        cfg = self.config.planner
        executor = _new_executor(cfg.worker == "process")
        from planner.cachedir import cache_state, kernels_cached

        cold = not kernels_cached()
        if cold:
            log.warning("compiling the planner's kernels for this machine before the first plan, once (about 10-20 "
                        "s); cache: %s. `vantage warmup` (e.g. the unit's ExecStartPre) does it ahead", cache_state())
        t0 = time.monotonic()
        await asyncio.get_running_loop().run_in_executor(executor, _warm_up, cfg.algorithm)
        if cold:
            log.warning("planner kernels ready after %.1f s", time.monotonic() - t0)
        self._executor = executor
        # at the service's end a job still running is not waited for, and the worker is
        # killed, not asked: a shutdown request is sent by the pool's own thread, which
        # `vantage serve`'s os._exit may end first
        self._closers.append(lambda: _kill(executor))
        self.stop_dir = tempfile.mkdtemp(prefix="vantage-stop-")
        self._closers.append(lambda: shutil.rmtree(self.stop_dir, ignore_errors=True))

    def _start_improver(self) -> None:
        new = _new_executor(self.config.planner.worker == "process", nice=_IMPROVER_NICE)
        self._improver = new
        self._closers.append(lambda: _kill(new))  # a job still running at the end is not waited for
        self._improver_warming = asyncio.get_running_loop().run_in_executor(
            new, functools.partial(_warm_up, "exact", tethered=True))
        self._improver_warming.add_done_callback(_retrieved)

    def replace_improver(self, why: str) -> None:
        """Kill the improvement's worker (a process; a thread cannot be killed and is left
        to finish its node), journaled ``planner_restarted``. The next improvement starts
        a fresh one: not now, when the plan that made us stop it is being computed."""
        old = self._improver
        if old is None:
            return
        _kill(old)
        self._improver = self._improver_warming = None
        self._record("planner_restarted", {"reason": why, "worker": self.config.planner.worker,
                                           "role": "improvement"})

    async def plan(self, scene_data: dict):
        """:func:`plan_job` in the worker, bounded by the planning budget. A job still
        running at the limit (plus a short grace) is stopped: a worker process is killed
        and replaced (warmed up before the next job); a worker thread cannot be stopped,
        so it is abandoned to finish in the background and a fresh thread takes the next job.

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
        future = asyncio.get_running_loop().run_in_executor(self._executor, job)
        try:
            return await asyncio.wait_for(future, cfg.time_limit + _BUDGET_GRACE_S)
        except TimeoutError:
            self._replace()
            raise PlanningBudgetExceeded(f"over the planning budget of {cfg.time_limit:g} s (planner.time_limit): "
                                         "the planning job was stopped") from None

    async def improve(self, scene_data: dict, stop: StopFlag, progress: ProgressFile | None = None):
        """The ``exact`` planner on ``scene_data`` in the worker within
        ``planner.improve_seconds`` (or until ``stop`` is set), reporting to ``progress``:
        its plan (no greedy comparison), or None when the job had to be stopped (its
        worker replaced)."""
        cfg = self.config.planner
        if self._improver is None:
            self._start_improver()
        warming = self._improver_warming
        if warming is not None:
            # a stop while the new worker warms up (seconds: imports, the kernels) ends this
            # improvement at once, and the warm-up goes on for the next one: waiting it out
            # would have the worker killed for not stopping, and every later one with it
            if not await _unless_stopped(stop, warming):
                return None
            with contextlib.suppress(Exception):  # a failed warm-up shows in the job itself
                warming.result()
            if self._improver_warming is warming:
                self._improver_warming = None
        if stop.is_set():
            return None
        job = functools.partial(plan_job, scene_data, "exact", cfg.max_cells, greedy=False,
                                time_limit=cfg.improve_seconds, stop=stop, progress=progress)
        future = asyncio.get_running_loop().run_in_executor(self._improver, job)
        try:
            plan, _ = await asyncio.wait_for(future, cfg.improve_seconds + _BUDGET_GRACE_S)
            return plan
        except TimeoutError:
            self.replace_improver("the improvement ran over planner.improve_seconds")
            return None

    def _replace(self) -> None:
        """Stop the planning worker (a job ran over its budget) and start a new one."""
        old = self._executor
        _kill(old)
        new = _new_executor(isinstance(old, concurrent.futures.ProcessPoolExecutor))
        self._executor = new
        self._closers.append(lambda: _kill(new))
        self._warming = asyncio.get_running_loop().run_in_executor(new, _warm_up, self.config.planner.algorithm)
        self._warming.add_done_callback(_retrieved)
        self._record("planner_restarted", {"reason": "a planning job ran over its budget",
                                           "worker": self.config.planner.worker})


class PlanningMixin:
    """The service's planning loop (part of :class:`~mission.service.MissionService`)."""

    def request_plan(self, reason: str) -> None:
        """Ask for a plan of the scene in force; requests coalesce, the latest wins."""
        self._plan_seq += 1
        self._plan_reason = reason
        self._stop_improvement(f"a new planning request ({reason})")
        if self._resuming and self.machine.state == "holding":
            return  # restarted in the air: plan from where the vehicle is, once the link says so
        if not self.home.located or self._home_conflict:
            self._await_home()  # never from a guessed home: the state says what is missing
            return
        if self._planning_task is None or self._planning_task.done():
            self._planning_task = asyncio.create_task(self._plan_loop(), name="planning")

    def _planning_scene(self):
        """The scene in force from where the vehicle is, its tether replayed to there, and
        where that start came from (``start_source``: ``telemetry`` or ``pose`` when the
        vehicle's position is known in the map, else the home's source)."""
        home = self.home
        base = self.scene.at_home(home.cell)
        start, source = list(home.cell), home.source
        shape = {}
        pos = self._position()
        # wherever the vehicle is, in the air or landed away from home (a `land` command):
        # a plan from the home would fly it there in a straight line first
        if pos is not None:
            cell = base.world_to_cell(pos[: base.ndim])
            if all(0 <= c < n for c, n in zip(cell, base.shape)) and not base.grid.is_blocked(cell):
                start, source = list(cell), self._position_source()
            if base.tether is not None:
                shape = self._contacts(base, start) or {}
        scene = self.scene.derive(start=start, poi=self.scene.poi, rewards=self.scene.rewards, anchor=home.cell,
                                  max_cells=self.config.planner.max_cells, **shape)
        return scene, source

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
                scene, start_source = self._planning_scene()
                revision = P.scene_revision(scene)
                self.revision = revision
                if self.machine.state in ("idle", "awaiting_approval", "holding", "done", "failed"):
                    self.machine.move("planning", reason)
                self._record("planning", {"scene_revision": revision, "reason": reason, "start": list(scene.start),
                                          "start_source": start_source})
                t0 = time.perf_counter()
                scene_data = scene_to_dict(scene)
                plan, greedy = await self.worker.plan(scene_data)
                if seq != self._plan_seq:
                    self._record("plan_discarded", {"scene_revision": revision, "reason": "a newer scene arrived"})
                    continue
                self._on_plan(plan, revision, time.perf_counter() - t0, greedy, scene_data=scene_data,
                              start_source=start_source)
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
                elif isinstance(e, VantageError):  # a named failure (over the budget...) says itself
                    why = f"planning failed: {e}"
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

    def _on_plan(self, plan, revision: str, elapsed: float, greedy=None, *, scene_data: dict | None = None,
                 improved: str | None = None, start_source: str | None = None) -> None:
        """A planning job's plan: checked finite, journaled, published, then approved by the
        policy or awaiting the operator. Awaiting the operator, with ``scene_data`` (the
        scene it was planned on), it is improved meanwhile (:meth:`_improve`); ``improved``
        is the reason of a plan that replaces its proposal so (the old one's and its own)."""
        plan_id = uuid.uuid4().hex[:10]
        if improved and self.pending_plan_id in self.plans:  # the proposal's start, improved
            start_source = self.plans[self.pending_plan_id].get("start_source")
        msg = P.plan_to_payload(plan, plan_id=plan_id, scene_revision=revision, time=time.time(), greedy=greedy,
                                reason=f"{improved} over {self.pending_plan_id}" if improved else None,
                                start_source=start_source or self.home.source, home_source=self.home.source,
                                home=self.home.enu)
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
            self._set_plan_state(old, "superseded", f"{improved}: replaced by {plan_id}" if improved
                                 else f"replaced by {plan_id}")
        self.plans[plan_id] = msg
        self.plan_objects[plan_id] = plan
        self._record("plan", {**msg, "planning_s": float(elapsed)})
        self._publish_plan(plan_id)
        self.pending_plan_id = plan_id
        kind, threshold = self.policy
        auto = kind == "auto" or (kind == "auto-below-risk" and plan.risk <= threshold)
        if auto and not self.require_operator:
            self._approve(plan_id, by="policy", policy=True)
        elif self.machine.state in ("planning", "holding"):
            self.machine.move("awaiting_approval", f"plan {plan_id} needs approval")
        else:
            self._publish_state()
        if scene_data is not None and self.pending_plan_id == plan_id and plan.algorithm != "exact":
            self._start_improvement(plan_id, plan, revision, greedy, scene_data)

    # -- the anytime improvement: exact on the proposal's scene while it awaits approval ----------

    def _start_improvement(self, plan_id: str, plan, revision: str, greedy, scene_data: dict) -> None:
        seconds = self.config.planner.improve_seconds
        if seconds <= 0 or not plan.cells:
            return
        cells = int(np.prod(self.scene.base.shape))
        limit = self.config.planner.improve_max_cells
        if cells > limit:
            self._record("plan_improvement", {"plan_id": plan_id, "scene_revision": revision, "outcome": "skipped",
                                              "reason": f"a map of {cells} cells, over planner.improve_max_cells "
                                                        f"({limit})"})
            return
        stop = StopFlag(self.worker.stop_dir)
        progress = ProgressFile(self.worker.stop_dir)
        self._improving = (plan_id, progress, time.monotonic(), float(plan.utility))
        self._improvement = (stop, asyncio.create_task(
            self._improve(plan_id, plan, revision, greedy, scene_data, stop, progress, self._plan_seq),
            name="improvement"))

    def improving_payload(self) -> dict | None:
        """The improvement running, for the state message (``improving``): the proposal it
        improves, the time spent and the budget, and the exact search's last report (its
        best utility, the proven upper bound and the gap between them); None when none runs."""
        running = self._improvement
        if self._improving is None or running is None or running[1].done():
            return None
        plan_id, progress, t0, proposal_utility = self._improving
        out = {"plan_id": plan_id, "elapsed_s": time.monotonic() - t0,
               "budget_s": float(self.config.planner.improve_seconds), "proposal_utility": proposal_utility,
               "utility": None, "upper_bound": None, "gap": None, "nodes": 0}
        report = progress.read()
        if report is not None:
            for key in ("utility", "upper_bound", "gap"):
                value = report.get(key)
                out[key] = float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None
            out["nodes"] = int(report.get("nodes", 0))
        return out

    def _stop_improvement(self, why: str) -> None:
        """Stop the improvement running (if any): its result is dropped, ``why`` journaled.
        Nothing waits for it (it has a worker of its own); if it has not stopped within
        :data:`_STOP_GRACE_S`, its worker is replaced, so it takes no CPU from what comes next."""
        running = self._improvement
        if running is not None and not running[1].done() and not running[0].is_set():
            running[0].set(why)
            self._reaper = asyncio.create_task(self._reap(running[1]), name="improvement-reaper")

    async def _reap(self, task) -> None:
        done, _ = await asyncio.wait({task}, timeout=_STOP_GRACE_S)
        if not done and not self._stopping:
            self.worker.replace_improver(f"the improvement did not stop within {_STOP_GRACE_S:g} s of being told")

    async def _improve(self, plan_id: str, old, revision: str, greedy, scene_data: dict, stop: StopFlag,
                       progress: ProgressFile, seq: int) -> None:
        """Run ``exact`` on the proposal's scene (``planner.improve_seconds``); its plan
        replaces the proposal, still pending on the same scene, when it is better and
        proven optimal or better by ``planner.improve_margin`` (relative utility).
        Journaled as ``plan_improvement`` whatever the outcome."""
        t0 = time.perf_counter()
        entry = {"plan_id": plan_id, "scene_revision": revision}
        try:
            # a proposal that a new map replaces at once (maps streaming in) is not worth the
            # CPU the next map's plan needs: the improvement starts once it has lasted a moment
            settled = await _settle(stop, _IMPROVE_SETTLE_S)
            plan = await self.worker.improve(scene_data, stop, progress) if settled else None
        except asyncio.CancelledError:
            raise
        except Exception as e:
            if self._stopping:  # the service is shutting down: it killed the worker (and closes the journal)
                return
            if stop.is_set():  # its worker was replaced after the stop (_reap)
                why = stop.why or "stopped"
                self._record("plan_improvement", {**entry, "outcome": "dropped", "improve_s": time.perf_counter() - t0,
                                                  "reason": f"{why}: its worker was replaced ({e!r})"})
                return
            log.exception("improving plan %s", plan_id)
            self._record("plan_improvement", {**entry, "outcome": "failed", "reason": repr(e)})
            return
        finally:
            stopped = stop.is_set()
            stop.discard()
            progress.discard()
            if self._improving is not None and self._improving[1] is progress:
                self._improving = None  # (a newer improvement may have started meanwhile: its own)
            if not self._stopping:
                self._publish_state()  # the console stops showing the search at once
        entry["improve_s"] = time.perf_counter() - t0
        if self._stopping:
            return
        if plan is None and stopped:
            why = stop.why or "stopped"
            self._record("plan_improvement", {**entry, "outcome": "dropped", "reason": f"{why}: before it started"})
            return
        if plan is None:
            self._record("plan_improvement", {**entry, "outcome": "failed", "reason": "over planner.improve_seconds: "
                                              "the job was stopped"})
            return
        gap = plan.stats.get("gap")
        proven = bool(plan.stats.get("proven"))
        entry.update(utility=float(plan.utility), proposal_utility=float(old.utility), proven=proven,
                     gap=float(gap) if gap is not None and np.isfinite(gap) else None)
        if stopped or self.pending_plan_id != plan_id or seq != self._plan_seq:
            why = stop.why or "the proposal is no longer pending"
            self._record("plan_improvement", {**entry, "outcome": "dropped", "reason": f"{why}: {plan_id} is "
                                              f"{self.plans.get(plan_id, {}).get('state', 'gone')}"})
            return
        margin = self.config.planner.improve_margin
        better = plan.utility > old.utility * (1 + 1e-9) and plan.utility > old.utility + 1e-12
        gain = plan.utility / old.utility - 1 if old.utility > 0 else float("inf")
        if not better or not (proven or gain >= margin):
            why = ("no better plan" if not better else
                   f"utility +{100 * gain:.1f}%, below planner.improve_margin {100 * margin:g}%, not proven optimal")
            self._record("plan_improvement", {**entry, "outcome": "kept", "reason": why})
            return
        how = "proven optimal" if proven else f"gap {100 * (gap or 0.0):.1f}%"
        reason = f"improved: utility +{100 * gain:.1f}%, {how}" if np.isfinite(gain) else f"improved: {how}"
        self._record("plan_improvement", {**entry, "outcome": "replaced", "reason": reason})
        self._on_plan(plan, revision, entry["improve_s"], greedy, improved=reason)
