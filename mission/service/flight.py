"""The flight as the service runs it: the checks before any setpoint, the state machine,
the journal and the safe state whenever a flight ends unexpectedly, around the one
choreography (:class:`vehicle.flight.Flight`: take-off, the path, the hold at the
viewpoint, the return along the flown path, the landing) that ``vantage fly`` flies too.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

from planner.errors import VantageError
from vehicle.flight import Flight, FlightHooks

from .link import _SETTLE_S, _above_home, _wait_until

#: Longest a landing waits for the position to come down to the ground before ``done``, s.
_LANDED_POSITION_S = 2.0

log = logging.getLogger("mission.service")


class FlightMixin:
    """The service's flight task (part of :class:`~mission.service.MissionService`)."""

    def _start_flight(self, coro) -> None:
        """Run ``coro`` as the flight task, after the one it replaces has stopped; any
        unexpected exception is journaled ``flight_error`` and ends in a safe state."""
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

    def _flight_params(self):
        """Speed (m/s) and waypoint acceptance radius (m). Also with no map in force (a
        restart that could not read the journaled scene back): a landing needs no map."""
        radius = self.config.vehicle.acceptance
        if not radius:
            radius = 0.1 if self.scene.map_fields is None else min(0.1, 0.3 * float(self.scene.base.resolution))
        return self.config.vehicle.speed, radius

    def _flight(self, link, hooks: FlightHooks) -> Flight:
        """The choreography on ``link`` at the configured speed and acceptance radius."""
        speed, radius = self._flight_params()
        return Flight(link, speed=speed, acceptance_radius=radius, home_enu=self.home_enu, hooks=hooks)

    def _refuse_route(self, plan_id: str | None, reason: str, route: str = "plan") -> None:
        """A route failed the check before any setpoint: journal it, reject the plan, hold
        (or stay on the ground) and ask the operator for the next plan."""
        self._record("plan_refused", {"plan_id": plan_id, "route": route, "reason": reason})
        if plan_id is not None and self.plans.get(plan_id, {}).get("state") in ("approved", "proposed"):
            self._set_plan_state(plan_id, "rejected", reason)
        self.require_operator = True  # a plan made from the same start could fail the same way
        self._to_safe_state(f"{route} refused: {reason}")

    async def _fly(self, plan_id: str) -> None:
        """Fly the approved plan ``plan_id``: the checks before any setpoint, take-off when
        on the ground, the path, the hold at the viewpoint and, after
        ``mission.hold_seconds``, the return and the landing (:meth:`_finish`)."""
        from vehicle.frames import scene_path_enu

        plan = self.plan_objects[plan_id]
        home = self.home.cell  # located: approval needs it
        scene = self.scene.derive(start=home, poi=self.scene.poi, anchor=home, max_cells=10**9)
        blocked = [list(c) for c in plan.cells if scene.grid.is_blocked(c)]
        if blocked:
            # Defence in depth: approving a superseded plan is refused and a map change under
            # a flight holds at once, but whatever the path to here, no path through a
            # blocked cell is ever sent to the vehicle.
            reason = f"plan {plan_id} crosses blocked cell(s) {blocked[:3]} on the scene in force; not flown"
            self._refuse_route(plan_id, reason)
            self.request_plan(reason)
            return
        link = await self._link_for_flight(plan_id)
        if link is None:
            return
        path = scene_path_enu(plan.points, scene)
        if not self._route_may_be_flown(plan_id, link, scene, path):
            return
        self.machine.move("executing", f"flying plan {plan_id}")
        if not await self._fly_path(plan_id, link, scene, path):
            return
        self._set_plan_state(plan_id, "flown")
        self.machine.move("holding", "at the viewpoint")
        hold = self.config.mission.hold_seconds
        if hold > 0:
            await asyncio.sleep(hold)
            self._ending = "returning"
            await self._finish(land_only=False, reason=f"held {hold:g} s at the viewpoint")

    async def _link_for_flight(self, plan_id: str):
        """The vehicle link, waiting for it when the plan was approved while the first
        connection settles; None (and the plan refused) when none comes."""
        # approved while the first connection settles
        if not await _wait_until(lambda: self.link is not None, self.config.vehicle.connect_timeout + _SETTLE_S,
                                 every=0.1):
            self._refuse_route(plan_id, "no vehicle link")
            return None
        return self.link

    def _route_may_be_flown(self, plan_id: str, link, scene, path) -> bool:
        """The check before the take-off: the link, the whole route from the vehicle's
        measured position (the first leg included), the state. Refuses the plan if not."""
        self._update_home()  # a vehicle that connected since the plan may say where it is
        if self._home_conflict or not self.home.located or \
                self.plans[plan_id].get("home") != [float(v) for v in self.home.enu]:
            why = self._home_conflict or self.home.problem or "the vehicle's home changed since the plan was made"
            self._refuse_route(plan_id, f"plan {plan_id} is from another home: {why}")
            return False
        here = link.telemetry.position_enu
        if not link.link_alive or here is None:
            self._refuse_route(plan_id, "no vehicle link" if not link.link_alive else "the vehicle reports no position")
            return False
        problem = self._route_problem(scene, here, path)
        if problem:  # the first leg, from where the vehicle really is, included
            self._refuse_route(plan_id, f"route of plan {plan_id} from the vehicle's measured position: {problem}")
            self.request_plan("the approved route was refused")
            return False
        if self.machine.state != "executing" and not self.machine.can("executing"):
            self._refuse_route(plan_id, f"the mission is {self.machine.state}")
            return False
        return True

    async def _fly_path(self, plan_id: str, link, scene, path) -> bool:
        """Take off when on the ground (the route checked again at altitude), then fly the
        path to the viewpoint. Returns whether it got there; a vehicle error is journaled
        and moves the mission to ``failed`` (``holding`` when the link was lost)."""
        from vehicle.errors import Collision, LinkLost
        from vehicle.frames import scene_poi_enu

        flight = self._flight(link, _Outbound(self, link, plan_id, scene, path))
        try:
            # self.flown is kept: empty after a return home, else (landed elsewhere) it
            # is where the tether lies, for the tether checks and a later `return`
            return await flight.out(path, poi_enu=scene_poi_enu(scene), airborne=self._airborne(),
                                    ready_timeout=self.config.vehicle.connect_timeout)
        except asyncio.CancelledError:
            raise
        except Collision as e:
            self._record("vehicle_error", {"step": e.step, "error": str(e)})
            self._abort_current(f"flight failed: {e}")
            self.machine.move("failed", str(e))
        except LinkLost as e:
            self._record("vehicle_error", {"step": e.step, "error": str(e)})
            self._abort_current(f"link lost: {e.reason}")
            self.require_operator = True
            self.machine.move("holding", f"link lost: {e.reason}")
        except (VantageError, ValueError) as e:
            self._record("vehicle_error", {"step": getattr(e, "step", "fly"), "error": str(e)})
            self._abort_current(f"flight failed: {e}")
            self.machine.move("failed", str(e))
        return False

    async def _finish(self, *, land_only: bool, reason: str) -> None:
        """Return along the flown path (unless ``land_only``; the route checked first,
        as any other), land, done."""
        from vehicle.errors import LinkLost

        link = self.link
        try:
            if link is None or not link.link_alive:
                raise LinkLost("land" if land_only else "return", "no vehicle link")
            ending = _Ending(self, link, land_only, reason)
            if not await self._flight(link, ending).back(self.flown, self.home_enu, land_only=land_only):
                return  # the return was refused: holding, asking for the next plan
            self.flown.clear()
            self.track.clear()
            await self._position_settled(link)
            self.machine.move("done", "landed")
        except asyncio.CancelledError:
            raise
        except VantageError as e:
            self._record("vehicle_error", {"step": getattr(e, "step", "finish"), "error": str(e)})
            if self.machine.can("failed"):
                self.machine.move("failed", str(e))
            else:
                self._to_safe_state(str(e))

    async def _position_settled(self, link, timeout: float = _LANDED_POSITION_S) -> None:
        """After a landing: wait (at most ``timeout`` s) until the reported position is within
        the airborne height of home. The landed state and the position come in different
        messages at their own rates; ``done`` published on the landed state alone, with a
        position sample from the last tenths of a metre of the descent, let an ending command
        sent at once take the vehicle for airborne (``_may_be_airborne``). A vehicle landed on
        ground higher than home times out here and stays 'maybe airborne', the safe side."""
        await _wait_until(lambda: not _above_home(link.telemetry), timeout)


class _Outbound(FlightHooks):
    """The service's part of the way out: the take-off journaled, the route checked
    again at altitude (the vehicle may have drifted while climbing)."""

    def __init__(self, service, link, plan_id: str, scene, path):
        self.service, self.link, self.plan_id, self.scene, self.path = service, link, plan_id, scene, path

    def taking_off(self, altitude: float) -> None:
        self.service._record("takeoff", {"altitude": altitude})

    def took_off(self, altitude: float) -> bool:
        s = self.service
        here = self.link.telemetry.position_enu
        problem = s._route_problem(self.scene, here, self.path) if here is not None else "no position"
        if problem:  # drifted during the take-off
            s._abort_current(problem)
            s._refuse_route(self.plan_id, f"route of plan {self.plan_id} after the take-off: {problem}")
            return False
        return True


class _Ending(FlightHooks):
    """The service's part of the way back: the return's route checked (refused, or on a
    low battery a landing where the vehicle is), the states ``returning``, ``landing``."""

    def __init__(self, service, link, land_only: bool, reason: str):
        self.service, self.link, self.land_only, self.reason = service, link, land_only, reason

    def check_return(self, route) -> str:
        s = self.service
        here = self.link.telemetry.position_enu
        if here is None:
            return "the vehicle reports no position"
        if s.scene.map_fields is None:
            return "no map in force to check the way back against (land where the vehicle is)"
        if not s.home.located:
            return f"no home to check the way back against: {s.home.problem}"
        return s._route_problem(s.scene.at_home(s.home.cell), here, route, returning=True)

    def return_refused(self, problem: str) -> bool:
        s = self.service
        if s._battery_low() is None:
            s._refuse_route(None, f"return along the flown path: {problem}", route="return")
            return False
        # no safe way back and little battery left: land where it is
        s._record("plan_refused", {"plan_id": None, "route": "return", "reason": problem})
        self.land_only, self.reason = True, f"{self.reason}; the return was refused ({problem})"
        return True

    def returning(self) -> None:
        self.service._move("returning", self.reason)

    def landing(self, returned: bool) -> None:
        self.service._move("landing", self.reason if self.land_only else "returned")
        self.service._ending = "landing"
