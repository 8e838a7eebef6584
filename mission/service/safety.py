"""Safety: what may no longer be flown, and the watch over the vehicle in flight.

The pure checks: the modelled tether (:class:`TetherTrack`, and
:meth:`planner.tether.TetherModel.replay` along the flown path), the path being flown on
a changed scene (:func:`path_problem`), a route from where the
vehicle is (:func:`planner.route.route_problem`, through :meth:`SafetyMixin._route_problem`)
and an external pose's plausibility (:func:`pose_problem`). :class:`SafetyMixin` is the
service's part that acts on them: the safety hold, the watch loop (battery, deviation)
and where the vehicle is.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time

import numpy as np

from planner.errors import SceneError, VantageError
from planner.geometry import line_cells, point_polyline_distance

log = logging.getLogger("mission.service")

#: Most cells the modelled tether is stepped through per state message. A vehicle seen
#: five times a second moves a cell or two between two; a longer jump (a position far
#: off the map) is walked this many cells at a time, so no state message waits for it.
_TRACK_STEP_CELLS = 32
#: Smallest tolerance (metres) between an external pose and the vehicle's telemetry; the
#: default tolerance is the larger of this and two cells.
_POSE_TOLERANCE_MIN = 1.0
#: Metres an external pose may jump on top of ``vehicle.max_speed`` times the time since
#: the last accepted pose (localisation noise).
_POSE_JUMP_MARGIN = 0.5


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

        self.scene = scene
        self.model = TetherModel.for_scene(scene)
        self.cell = tuple(int(c) for c in route[0])
        given = scene.tether.contacts if self.cell == tuple(scene.start) else ()
        self.stack = self.model.replay([self.cell], given).stack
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
        line = line_cells(self.cell, cell, self.scene.shape, limit)
        for nxt in line:
            if nxt == self.cell or self.scene.grid.is_blocked(nxt):
                continue
            self.stack = self.model.step(self.stack, self.model.index(self.cell), self.model.index(nxt))
            self.cell = nxt
        return limit is None or len(line) < limit

    def contact_points(self) -> list[list[float]]:
        """The contact points, anchor side first, as map ENU positions (metres): in 2-D the
        obstacle corners the taut tether wraps."""
        return [[float(v) for v in p] for p in self.scene.cell_to_world(self.model.points(self.stack)[1:])]

    def length(self, height: float = 0.0) -> float:
        """Taut length from the anchor through the contacts to the vehicle's cell, metres.

        In a 2-D scene the anchor stands on the floor and the walls are vertical, so a
        vehicle ``height`` metres up needs ``hypot(length in the plane, height)``, as the
        simulator measures it; a 3-D scene's cells already carry the height."""
        planar = float(self.model.length(self.stack, self.model.index(self.cell)))
        return math.hypot(planar, height) if self.scene.ndim == 2 else planar


def path_problem(scene, flown_cells: list, cells: list) -> str:
    """Why the rest of a path (``cells``, after ``flown_cells``) is not safe on ``scene``
    ('' if it is): a blocked cell, or the tether replayed along it over its limit."""
    for c in cells:
        if scene.grid.is_blocked(c):
            return f"cell {list(c)} on the path being flown is blocked"
    if scene.tether is not None:
        from planner.tether import TetherModel

        try:
            replay = TetherModel.for_scene(scene).replay(_dedupe(flown_cells + cells))
        except (ValueError, IndexError):
            return "the tether's shape along the path is unknown on the new map"
        longest = replay.longest_home_bound  # in 3-D the provable bound with the way home, never the estimate
        if longest > scene.tether.max_length + 1e-9:
            return f"the tether would reach {longest:.2f} m, over its limit of {scene.tether.max_length:g} m"
    return ""


def pose_problem(position, measured, last, now: float, tolerance: float, max_speed: float) -> str:
    """Why an external pose is implausible ('' if it is not): it disagrees with the
    vehicle's own telemetry (``measured``, None without a live link) by more than
    ``tolerance`` metres, or it jumped further from the ``last`` accepted pose (``(position,
    monotonic time)`` or None) than the vehicle could have flown at ``max_speed`` m/s."""
    if measured is not None:
        d = _distance(position, measured)
        if d > tolerance:
            return (f"pose {_fmt_point(position)} is {d:.2f} m from the vehicle's own position "
                    f"{_fmt_point(measured)} (tolerance {tolerance:.2f} m)")
    if last is not None:
        d = _distance(position, last[0])
        dt = now - last[1]
        reach = max_speed * dt + _POSE_JUMP_MARGIN
        if d > reach:
            return (f"pose {_fmt_point(position)} jumped {d:.2f} m in {dt:.2f} s from the last accepted "
                    f"pose; the vehicle can move at most {reach:.2f} m (vehicle.max_speed "
                    f"{max_speed:g} m/s plus {_POSE_JUMP_MARGIN:g} m)")
    return ""


class SafetyMixin:
    """The service's safety: the modelled tether, the safety hold, the watch loop and where
    the vehicle is (part of :class:`~mission.service.MissionService`)."""

    def _track_tether(self, position) -> TetherTrack | None:
        """The modelled tether, moved to the vehicle's cell (None without a tethered map or
        a position). Rebuilt from the flown path when the map changes."""
        if self.scene.map_fields is None or position is None or not self.home.located:
            return None
        try:
            key = (self.scene.map_hash, self.home.cell)
            if self._tether_track is None or self._tether_track[0] != key:
                base = self.scene.at_home(self.home.cell)
                if base.tether is None:
                    return None
                self._tether_track = (key, TetherTrack(base, _dedupe(self._flown_cells(base))))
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

    def _remaining_cells(self):
        plan = self.plan_objects.get(self.current_plan_id)
        if plan is None:
            return []
        reached = max(0, self.progress[0] - 1)
        return [tuple(c) for c in plan.cells[reached:]]

    def _path_problem(self) -> str:
        """Why the path being flown is no longer safe on the scene in force ('' if it is)."""
        cells = self._remaining_cells()
        if not cells or not self.home.located:
            return ""
        scene = self.scene.at_home(self.home.cell)
        return path_problem(scene, self._flown_cells(scene), cells)

    def _flown_cells(self, scene) -> list[tuple]:
        """The cells the vehicle flew through since home, in order, the way back's included
        (the tether's record), on ``scene`` (whose start is the vehicle's home)."""
        cells = [tuple(scene.start)]
        for p in self.track:
            cells.append(scene.world_to_cell(p[: scene.ndim]))
        return cells

    def _contacts(self, scene, start) -> dict | None:
        """The tether's shape with the vehicle at ``start``, replayed from home (``scene``'s
        start, the tether laid as the map says) along the flown path: the scene format's
        ``tether`` fields for a scene planned from ``start`` (``contacts``: a polyline laid
        like the tether, :attr:`planner.tether.TetherReplay.scene_contacts`;
        ``bound_contacts`` and ``reserve``, 3-D: the bounding curve flown so far, which the
        next leg's bound starts from so that no winding is ever forgotten, and the way home
        it owes), as keyword arguments; None when its shape is unknown there."""
        from planner.tether import TetherModel

        t = scene.tether
        try:
            replay = TetherModel.for_scene(scene).replay(_dedupe(self._flown_cells(scene) + [tuple(start)]),
                                                         t.contacts, bound_contacts=t.bound_polyline,
                                                         reserve=t.reserve)
        except (ValueError, IndexError):
            return None
        return {"contacts": list(replay.scene_contacts), "bound_contacts": list(replay.bound_contacts),
                "reserve": float(replay.reserve)}

    def _route_problem(self, scene, here, path_enu, *, returning: bool = False) -> str:
        """Why flying from ``here`` (the vehicle's measured map ENU position) through
        ``path_enu`` is unsafe on ``scene`` (the scene in force, from the vehicle's home):
        :func:`planner.route.route_problem` with the tether's shape from the flown path. An
        outbound route (``returning`` False) must leave the 3-D bound room for the way
        home along the flown path; the way home itself is held to its bound alone."""
        from planner.route import route_problem

        shape = {}
        if scene.tether is not None:
            shape = self._contacts(scene, scene.world_to_cell(np.asarray(here)[: scene.ndim])) or {}
        altitude = float(path_enu[0][2]) if scene.ndim == 2 and len(path_enu) else None
        return route_problem(scene, [here, *path_enu], altitude=altitude, returning=returning, **shape)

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
        tick = 0
        while True:
            await asyncio.sleep(0.1)
            tick += 1
            try:
                self._check_battery()
                self._check_deviation()
                if tick % 5 == 0:  # twice a second: a GPS fix or a pose may place the home now
                    self._update_home()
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

    def _battery_low(self) -> float | None:
        """The battery fraction when the link reports it below ``mission.low_battery``."""
        threshold = self.config.mission.low_battery
        if threshold <= 0 or not self._link_alive():
            return None
        level = self.link.telemetry.battery
        return level if level is not None and level < threshold else None

    def _check_deviation(self) -> None:
        """Leaving the plan being flown holds at once and replans from where the vehicle is."""
        if self.machine.state != "executing" or not self._link_alive() or self.scene.map_fields is None:
            return
        pos = self._position()
        plan = self.plan_objects.get(self.current_plan_id)
        if pos is None or plan is None:
            return
        res = float(self.scene.base.resolution)
        limit = self.config.vehicle.deviation_limit or 2 * res
        pts = np.asarray(plan.points)[:, :2]
        d = point_polyline_distance(pts, pos[:2])
        if d > limit and self.link.telemetry.in_air:
            self._safety_hold(f"the vehicle left its plan by {d:.2f} m (limit {limit:.2f} m)")
            self.request_plan("the vehicle left its plan")

    def _position_source(self) -> str:
        """Where :meth:`_position` takes the vehicle's position from: ``pose`` or
        ``telemetry`` (the vehicle's own, through its home)."""
        measured = self._measured_position()
        fresh = self.pose is not None and time.monotonic() - self.pose[1] < 2.0
        if fresh and (measured is None or _distance(self.pose[0], measured) <= self._pose_tolerance()):
            return "pose"
        return "telemetry"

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
        res = float(self.scene.base.resolution) if self.scene.map_fields is not None else 0.0
        return max(2 * res, _POSE_TOLERANCE_MIN)

    def _pose_problem(self, position) -> str:
        """Why an external pose is implausible ('' if it is not): :func:`pose_problem`
        against the telemetry and the last accepted pose."""
        return pose_problem(position, self._measured_position(), self.pose, time.monotonic(),
                            self._pose_tolerance(), self.config.vehicle.max_speed)


def _distance(a, b) -> float:
    """Euclidean distance over the coordinates both points have, metres."""
    n = min(len(a), len(b))
    return float(np.linalg.norm(np.asarray(a[:n], dtype=np.float64) - np.asarray(b[:n], dtype=np.float64)))


def _fmt_point(p) -> str:
    return "(" + ", ".join(f"{float(v):.2f}" for v in p) + ")"


def _dedupe(cells):
    out = []
    for c in cells:
        c = tuple(int(v) for v in c)
        if not out or out[-1] != c:
            out.append(c)
    return out
