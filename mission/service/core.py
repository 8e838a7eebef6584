"""The mission service: Zenoh scene in, replanning on change, approval, flight out.

One asyncio loop owns all state. Zenoh callbacks (their own threads) hand bytes to the
loop with ``call_soon_threadsafe``; command queries wait for the loop's answer.
Planning runs in a worker (process or thread) and only the latest request's result is
used. Every decision is journaled (:mod:`mission.journal`) before it is published on
``events``. docs/mission.md describes the behaviour, docs/protocol.md the wire.

This module wires the rooms of :mod:`mission.service` together: the life cycle, the
journal and the publications, the inputs, and the restart.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time

from .. import protocol as P
from ..config import ServiceConfig, open_zenoh_session, parse_policy
from ..journal import Journal
from ..machine import AIRBORNE_STATES, STATES, MissionMachine
from ..security import access_control, check_exposure
from .commands import CommandsMixin
from .flight import FlightMixin
from .home import Home, HomeClaim, HomeWatch
from .link import LinkMixin
from .planning import PlanningMixin, PlanningWorker
from .resume import read_back
from .safety import SafetyMixin, TetherTrack
from .scene import _SCENE_TOPICS, SceneInputs, SceneState

__all__ = ["MissionService"]

log = logging.getLogger("mission.service")

#: Journal entries logged at WARNING (the rest at INFO): what an operator reading
#: ``journalctl -u vantage -p warning`` should see.
WARNING_KINDS = frozenset({"rejected", "safety_hold", "vehicle_error", "planning_failed", "plan_refused",
                           "low_battery", "flight_error", "monitor_error", "resume_warning", "journal_empty",
                           "planner_restarted", "approval_withheld", "plan_discarded", "link_down",
                           "home_conflict"})


def _home_moved(old, new, scene) -> str:
    """Why the sources now contradict the home a flight uses ('' if they do not)."""
    if not new.located:
        return new.problem
    tolerance = float(scene.resolution) if scene is not None else 0.0
    d = float(math.dist(old.enu[:2], new.enu[:2]))
    if d > tolerance + 1e-9:
        return (f"{new.claim.describe()} is {d:.2f} m from the home in force {old.claim.describe()}, "
                f"more than a cell ({tolerance:g} m)")
    return ""


def entry_line(entry: dict) -> str:
    """One line for a journal entry: ``#SEQ KIND`` and what it says, at most ~300 characters."""
    kind, d = entry["kind"], entry.get("data")
    if kind == "state" and isinstance(d, dict):
        text = f"{d.get('from')} -> {d.get('to')}" + (f": {d['reason']}" if d.get("reason") else "")
    elif kind == "plan" and isinstance(d, dict) and "path" in d:
        text = (f"{d.get('id')}: {len(d['path'])} cells, utility {d.get('utility', float('nan')):.4g}, "
                f"risk {d.get('risk', float('nan')):.4g}, {d.get('algorithm')}")
    else:
        text = json.dumps(d, separators=(",", ":"), default=str)
    if len(text) > 300:
        text = text[:297] + "..."
    return f"#{entry.get('seq')} {kind} {text}"


def log_entry(entry: dict) -> None:
    state_failed = entry["kind"] == "state" and isinstance(entry.get("data"), dict) and \
        entry["data"].get("to") == "failed"
    level = logging.WARNING if entry["kind"] in WARNING_KINDS or state_failed else logging.INFO
    if log.isEnabledFor(level):
        log.log(level, "%s", entry_line(entry))


class MissionService(CommandsMixin, PlanningMixin, FlightMixin, SafetyMixin, LinkMixin):
    """The service. ``await service.run(stop_event)``; everything it opens is closed
    when ``run`` returns, in reverse order.

    Parameters
    ----------
    config : ServiceConfig
    link_factory : callable, optional
        ``link_factory(home_enu) -> VehicleLink``-like object (tests); default
        :class:`vehicle.link.VehicleLink`. ``home_enu`` is None while the home is not
        located; the link is placed later (``link.place``).
    home_option : sequence of float, optional
        ``vantage serve --start``: the vehicle's home, map ENU metres (:mod:`.home`).
    """

    def __init__(self, config: ServiceConfig, *, link_factory=None, insecure: bool = False, home_option=None):
        self.config = config
        self.insecure = insecure  # --insecure: listening beyond loopback with no security accepted
        self.security_mode = "off"
        self.prefix = config.prefix
        self._link_factory = link_factory
        self.policy = parse_policy(config.mission.approval)
        self.rejected: dict[str, dict[str, int]] = {t: {} for t in (*P.INPUT_TOPICS, "command")}
        self.scene = SceneState()  # the map, POI and rewards in force
        self.pose: tuple[tuple[float, ...], float] | None = None
        self.revision: str | None = None
        self.plans: dict[str, dict] = {}  # id -> plan payload (latest state)
        self.plan_objects: dict[str, object] = {}
        self.current_plan_id: str | None = None  # approved, being flown
        self.pending_plan_id: str | None = None  # proposed, awaiting approval
        self.progress = (0, 0)
        self.flown: list[tuple[float, float, float]] = []  # the way out, which the way home retraces
        self.track: list[tuple[float, float, float]] = []  # every point flown since home, back legs too: the tether's
        self.require_operator = False
        self.link = None
        self.homes = HomeWatch(config.vehicle.home, option=home_option)
        self.home: Home = self.homes.home  # the home in force (located or why not)
        self._home_conflict = ""  # a source that disagrees with the home a flight is using
        self._plan_seq = 0
        self._planning_task: asyncio.Task | None = None
        self._improvement = None  # (StopFlag, task): exact improving the proposal (planning.py)
        self._improving = None  # (plan_id, ProgressFile, start, utility) of the improvement running
        self._reaper = None  # replaces the improvement's worker when a stop is not heeded (planning.py)
        self._stopping = False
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
        self.worker = PlanningWorker(config, self._record, self._closers)
        self._scene_inputs = SceneInputs(self.scene, config, self._accept_scene, self._reject, self._tasks,
                                         self._closers)
        self.started = asyncio.Event()
        #: Called with every journal entry after it is journaled and published (on the loop).
        self.observers: list = []

    @property
    def home_enu(self) -> tuple[float, float, float] | None:
        """The vehicle's home in the map (ENU metres), None until it is located."""
        return self.home.enu

    @property
    def map_fields(self) -> dict | None:
        """The map in force as received (:attr:`SceneState.map_fields`); setting it
        replaces the map's Scene too."""
        return self.scene.map_fields

    @map_fields.setter
    def map_fields(self, fields: dict | None) -> None:
        self.scene.map_fields = fields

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
        cfg = self.config
        # first: a service open to the network with nobody authenticated is refused (one line)
        self.security_mode = check_exposure(cfg, insecure=self.insecure)
        # then, before anything else is opened: a damaged journal is a JournalError (one line)
        self.journal = Journal(cfg.journal.path, keep_scenes=cfg.journal.keep_scenes,
                               prune_every=cfg.journal.prune_every)
        self._closers.append(self.journal.close)
        if self.journal.was_empty:
            notice = f"the journal at {cfg.journal.path} was empty (0 bytes): its history is gone, it starts anew"
            self._record("journal_empty", {"path": cfg.journal.path, "reason": notice})
        previous = self.journal.last("state")
        self.machine = MissionMachine(self._on_transition, state="idle")
        await self.worker.start()
        self._open_zenoh()
        self._record("service_started", {"prefix": self.prefix, "approval": cfg.mission.approval,
                                         "algorithm": cfg.planner.algorithm, "journal": cfg.journal.path,
                                         "security": self.security_mode,
                                         "identities": cfg.security.identities})
        if previous is not None:
            self._resume(previous["data"].get("to", "idle") if isinstance(previous["data"], dict) else None)
            self._publish_scene()
            self._update_plans_answer()
        self._tasks.append(asyncio.create_task(self._state_loop(), name="state"))
        self._tasks.append(asyncio.create_task(self._monitor_loop(), name="monitor"))
        self._update_home()
        self._tasks.append(asyncio.create_task(self._connect_link(), name="link"))

    def _open_zenoh(self) -> None:
        """The Zenoh session, its publishers, subscribers, queryables and liveliness token."""
        import zenoh

        sec = self.config.security
        access = None
        if sec.enabled:
            access = access_control(self.prefix, sec.identities, mtls=sec.mtls, passwords=bool(sec.users))
        self.session = open_zenoh_session(self.config.zenoh, security=sec, access=access)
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
            # <p>cmd/<name>/<identity>: with security on, the access rules let each identity
            # query only its own keys, so the last chunk is who asked. Off, it is what the
            # sender says, and so is the plain <p>cmd/<name> (docs/security.md).
            identities = ["*"] if sec.enabled else [None, "*"]
            for identity in identities:
                q = self.session.declare_queryable(P.command_key(self.prefix, name, identity),
                                                   self._query_handler(name))
                self._closers.append(q.undeclare)
        for name in ("scene", "plans"):
            q = self.session.declare_queryable(self.prefix + name, self._snapshot_handler(name))
            self._closers.append(q.undeclare)
        token = self.session.liveliness().declare_token(self.prefix + "alive/service")
        self._closers.append(token.undeclare)

    async def _shutdown(self) -> None:
        self._stopping = True
        self._stop_improvement("the service stopped")
        improving = self._improvement[1] if self._improvement is not None else None
        for task in (self._flight_task, self._planning_task, improving, self._reaper, *self._tasks):
            if task is not None:
                task.cancel()
        for task in (self._flight_task, self._planning_task, improving, self._reaper, *self._tasks):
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
        log_entry(entry)
        for observe in self.observers:
            try:
                observe(entry)
            except Exception:  # an observer (sd_notify...) must not break the journal's caller
                log.exception("observer of %s", kind)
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
        s = self.scene
        self._scene_bytes = P.encode(P.current_scene_to_payload(s.map_fields, s.poi, s.rewards,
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
            "format": P.format_of("state"), "seq": self._state_seq, "time": time.time(),
            "state": self.machine.state, "reason": self.machine.reason, "plan_id": self.current_plan_id,
            "pending_plan_id": self.pending_plan_id, "scene_revision": self.revision,
            "planning": self._planning_task is not None and not self._planning_task.done(), "periodic": periodic,
            "progress": list(self.progress), "vehicle": vehicle, "rejected": self.rejected,
            "security": self.security_mode, "improving": self.improving_payload(),
            "home": dict(self.home.to_payload(), conflict=self._home_conflict or None),
        }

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

    def _move(self, new: str, reason: str) -> None:
        """Move to ``new``, through ``failed`` when the table has no direct move (e.g. a
        vehicle in the air again after ``done``)."""
        m = self.machine
        if m.state != new and not m.can(new) and m.can("failed"):
            m.move("failed", reason)
        m.move(new, reason)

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
                self._scene_inputs.put(topic, raw)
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

    def _accept_scene(self, **update) -> None:
        """Make a checked update the scene in force (:meth:`SceneState.commit`), then
        publish it, set home from the first map and replan if it matters."""
        changed = self.scene.commit(self.journal, self._record, **update)
        if not changed:
            return
        self._publish_scene()
        if "map" in changed:
            self._update_home(plan=False)  # the map may say where the vehicle is, or no longer
        self._scene_changed(", ".join(changed))

    # -- the home ------------------------------------------------------------------------------
    def _update_home(self, plan: bool = True) -> None:
        """Ask the sources again where the vehicle's home is (:class:`~.home.HomeWatch`).

        On the ground the home follows them: a new home places the link's frame, is
        journaled (``home``) and, with ``plan``, replans; a home lost (sources that
        disagree, or none left) stops planning with the reason in the state. In the air
        the vehicle's frame stays the one it took off in: a source that now disagrees with
        it by more than a cell is a ``home_conflict``, which holds a flight and stops
        planning until it is resolved."""
        base = self.scene.base if self.scene.map_fields is not None else None
        telemetry = self.link.telemetry if self.link is not None else None
        pose = (self.pose[0], time.monotonic() - self.pose[1]) if self.pose is not None else None
        active = self._vehicle_active()  # a flight's frame stays put, from approval to landing
        new = self.homes.observe(base, self.scene.map_fields, telemetry, pose, on_ground=not self._may_be_airborne())
        old = self.home
        if active and old.located:
            if self.link is not None and self.link.frame is None:
                self.link.place(old.enu)  # a link that connected while the flight waited for it
            conflict = _home_moved(old, new, base)
            if conflict and conflict != self._home_conflict:
                self._home_conflict = conflict
                self._record("home_conflict", {"home": old.to_payload(), "now": new.to_payload(), "reason": conflict})
                if self.machine.state == "executing":
                    self._safety_hold(f"home conflict: {conflict}")
                else:
                    self._publish_state()
            elif not conflict and self._home_conflict:
                self._home_conflict = ""
                self._record("home", dict(old.to_payload(), reason="the sources agree with the home again"))
            return
        self._home_conflict = ""
        self.home = new
        self._place_link()
        if new.enu == old.enu and new.problem == old.problem:
            return  # (the same home; what the sources said may read differently)
        self._record("home", new.to_payload())
        pending = self.pending_plan_id
        if pending is not None and self.plans[pending].get("home") != (list(new.enu) if new.enu else None):
            self.pending_plan_id = None
            self._stop_improvement(f"the home changed under plan {pending}")
            self._set_plan_state(pending, "superseded", "the vehicle's home changed: " +
                                 (f"now {new.claim.describe()}" if new.located else new.problem))
        if not new.located:
            self._await_home()
        elif plan and not self._resuming and self.scene.map_fields is not None and (
                self.scene.poi is not None or self.scene.rewards is not None):  # (restarted: once the vehicle is heard)
            if self.machine.state not in ("returning", "landing", "executing"):
                self.request_plan(f"home located: {new.claim.describe()}")
        else:
            self._publish_state()

    def _place_link(self) -> None:
        """Put the link's frame where the home in force is (on the ground only)."""
        link = self.link
        placed = None if link is None or link.frame is None else tuple(link.frame.home_enu)
        if link is not None and placed != self.home.enu:
            link.place(self.home.enu)

    def _await_home(self) -> None:
        """No home: nothing is planned, and the state says why."""
        reason = self.home.problem
        if self.machine.state in ("planning", "awaiting_approval", "done", "failed"):
            self._move("idle", reason)
        elif self.machine.state in ("idle", "holding"):
            self.machine.move(self.machine.state, reason)
        else:
            self._publish_state()

    def _scene_changed(self, what: str) -> None:
        if self.scene.map_fields is None:
            return
        state = self.machine.state
        if self._flight_task is not None and not self._flight_task.done() and state == "executing":
            problem = self._path_problem()
            if problem:
                self._safety_hold(f"{what} changed: {problem}")
        if self.scene.poi is None and self.scene.rewards is None:
            if state == "idle":
                self.machine.move("idle", "waiting for a point of interest or rewards")
            return
        if state in ("returning", "landing", "done", "failed"):
            return
        self.request_plan(f"{what} changed")

    # -- restart ------------------------------------------------------------------------------
    def _resume(self, previous_state: str | None) -> None:
        """Read the journal back (:func:`~mission.service.resume.read_back`): scene, plans,
        flown path; resume in a safe state (holding and asking when the vehicle may be
        in the air)."""
        found = read_back(self.journal, self._record)
        self.scene.set_map(found.map_fields, found.map_hash, found.base)
        self.scene.poi, self.scene.rewards = found.poi, found.rewards
        self.plans, self.plan_objects = found.plans, found.plan_objects
        self.flown.extend(found.flown)
        self.track.extend(found.track)
        for plan_id, msg in self.plans.items():
            if msg["state"] == "approved":
                self.current_plan_id = plan_id
            if msg["state"] == "proposed":
                self._set_plan_state(plan_id, "superseded", "the service restarted")
        last_home = self.journal.last("home")
        if last_home is not None and isinstance(last_home["data"], dict) and last_home["data"].get("enu"):
            try:
                self.homes.journal = HomeClaim("journal", tuple(float(v) for v in last_home["data"]["enu"]))
            except (TypeError, ValueError) as e:
                self._record("resume_warning", {"seq": last_home["seq"], "kind": "home", "skipped": "the home",
                                                "reason": str(e)})
        if previous_state not in STATES:
            self._record("resume_warning", {"seq": None, "kind": "state", "skipped": "the last state",
                                            "reason": f"unknown state {previous_state!r}: resuming as if airborne"})
            previous_state = "holding"
        # planning or awaiting approval mid-flight are airborne too: the journal's
        # take-off without a landing after it says so
        airborne = previous_state in AIRBORNE_STATES or not found.landed
        self._resuming = True
        self.require_operator = True
        self._record("resume", {"previous_state": previous_state, "entries": len(self.journal.entries()),
                                "flown_points": len(self.flown), "plan_id": self.current_plan_id,
                                "may_be_airborne": airborne})
        self.machine.state = previous_state
        if airborne:
            self.machine.resume("holding", "resumed after a restart: the vehicle may be airborne; hold and ask")
        else:
            self.machine.resume("idle", "resumed after a restart")
