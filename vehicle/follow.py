"""Following a path of waypoints with a moving setpoint (a "carrot"): pure geometry,
no MAVSDK, no clock. :meth:`vehicle.link.VehicleLink.fly` streams what
:class:`Follower` computes.

The carrot moves along the straight segments of the route at up to a speed, slowing
down with a given deceleration to stop exactly on every turn (a vertex where the
route bends by more than about 2 degrees) and on the end, and leaves a turn only once
the vehicle is within the acceptance radius, so the vehicle follows the segments
instead of cutting corners. A waypoint counts as reached when the vehicle passed
within the acceptance radius of it. Positions are NED metres (any right-handed frame
works), speeds metres per second.
"""

from __future__ import annotations

import math

import numpy as np

from planner.geometry import point_segment_distance

__all__ = ["stop_vertices", "advance_carrot", "yaw_towards", "Follower"]


def stop_vertices(route: np.ndarray) -> set[int]:
    """Route vertices where the carrot must stop: turns of more than ~2 degrees and
    the end.

    >>> sorted(stop_vertices(np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [2, 1, 0]])))
    [2, 3]
    """
    stops = {len(route) - 1}
    for k in range(1, len(route) - 1):
        a = route[k] - route[k - 1]
        b = route[k + 1] - route[k]
        na, nb = np.linalg.norm(a), np.linalg.norm(b)
        if na < 1e-9 or nb < 1e-9 or float(a @ b) / (na * nb) < math.cos(math.radians(2)):
            stops.add(k)
    return stops


def advance_carrot(route, stops, carrot, v_c, seg, dt, speed, accel, radius, vehicle):
    """Move the carrot along the route for ``dt`` seconds.

    The carrot lies on segment ``route[seg] -> route[seg + 1]`` and moves at ``v_c``.
    It speeds up by ``accel`` to at most ``speed``, slows down to stop exactly on each
    stop vertex and leaves it only once ``vehicle`` is within ``radius``; it waits while
    the vehicle is more than ``max(4 * radius, 0.3)`` behind. Returns
    ``(carrot, speed, seg)``.
    """
    last = len(route) - 1
    if seg >= last:
        return route[last].copy(), 0.0, seg
    nxt = min(k for k in stops if k > seg)
    remaining = float(np.linalg.norm(route[seg + 1] - carrot)) + sum(
        float(np.linalg.norm(route[k + 1] - route[k])) for k in range(seg + 1, nxt)
    )
    if remaining < 1e-6:  # waiting on stop vertex seg + 1
        if nxt == last or float(np.linalg.norm(vehicle - carrot)) > radius:
            return route[seg + 1].copy(), 0.0, seg
        return advance_carrot(route, stops, route[seg + 1].copy(), 0.0, seg + 1, dt, speed, accel, radius, vehicle)
    target = min(speed, math.sqrt(2 * accel * remaining))
    if float(np.linalg.norm(vehicle - carrot)) > max(4 * radius, 0.3):
        target = 0.0  # the vehicle fell behind: let it catch up
    v_c = min(target, v_c + accel * dt)
    travel = min(v_c * dt, remaining)
    if remaining < 1e-3:
        travel = remaining
    while True:
        to_end = float(np.linalg.norm(route[seg + 1] - carrot))
        if travel < to_end or seg + 1 == nxt:
            if travel >= to_end:
                return route[seg + 1].copy(), v_c, seg
            return carrot + (route[seg + 1] - carrot) / to_end * travel, v_c, seg
        travel -= to_end
        carrot = route[seg + 1].copy()
        seg += 1


def yaw_towards(poi, p: np.ndarray, otherwise: float) -> float:
    """Yaw (degrees, NED: 0 north, 90 east) from ``p`` towards ``poi``; ``otherwise``
    when there is no ``poi`` or it is within 5 cm horizontally.

    >>> yaw_towards(np.array([0.0, 1, 0]), np.zeros(3), 0.0)
    90.0
    """
    if poi is not None:
        d = poi - p
        if math.hypot(d[0], d[1]) > 0.05:
            return math.degrees(math.atan2(d[1], d[0]))
    return otherwise


class Follower:
    """The state of one path-following flight: the carrot on ``route`` (``route[0]`` is
    where the vehicle started, ``route[k]`` waypoint ``k``) and the waypoints reached.

    Call :meth:`reached_since` with each new vehicle position, then :meth:`advance` for
    the next setpoint.
    """

    def __init__(self, route: np.ndarray, *, speed: float, acceleration: float, acceptance_radius: float):
        self.route = route
        self.stops = stop_vertices(route)
        self.speed = speed
        self.acceleration = acceleration
        self.radius = acceptance_radius
        self.carrot = route[0].copy()
        self.carrot_speed = 0.0
        self.seg = 0  # carrot on route[seg] -> route[seg + 1]
        #: Waypoints reached so far (waypoint ``k`` is ``route[k]``).
        self.reached = 0
        self._previous = route[0].copy()

    @property
    def total(self) -> int:
        """The number of waypoints."""
        return len(self.route) - 1

    def reached_since(self, vehicle: np.ndarray) -> range:
        """The waypoints (numbers ``k``, 1-based) reached since the last call, now that
        the vehicle is at ``vehicle``.

        A waypoint the carrot has passed is reached when the vehicle passed within the
        acceptance radius of it on its way from the previous position; reaching one
        counts every earlier one too (the vehicle followed past them).
        """
        seg, route = self.seg, self.route
        passed = min(seg + (1 if np.allclose(self.carrot, route[seg + 1]) else 0), self.total)
        new = range(0)
        for j in range(passed, self.reached, -1):
            if point_segment_distance(self._previous, vehicle, route[j]) <= self.radius:
                new = range(self.reached + 1, j + 1)
                self.reached = j
                break
        self._previous = vehicle
        return new

    def advance(self, dt: float, vehicle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Move the carrot on by ``dt`` seconds; return the setpoint ``(position,
        velocity)`` (the velocity along the carrot's segment)."""
        self.carrot, self.carrot_speed, self.seg = advance_carrot(
            self.route, self.stops, self.carrot, self.carrot_speed, self.seg,
            dt, self.speed, self.acceleration, self.radius, vehicle,
        )  # fmt: skip
        route = self.route
        direction = route[min(self.seg + 1, len(route) - 1)] - route[self.seg]
        norm = float(np.linalg.norm(direction))
        v = direction / norm * self.carrot_speed if norm > 1e-9 else np.zeros(3)
        return self.carrot, v
