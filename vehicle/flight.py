"""The one flight choreography: take off, fly the path, hold at the viewpoint, return
along the flown path, land.

Pure sequencing over a :class:`~vehicle.link.VehicleLink` (or anything with its public
methods: ``wait_ready``, ``arm``, ``takeoff``, ``fly``, ``hold``, ``land``,
``return_to_launch``, ``telemetry``). Every step raises the
:mod:`vehicle.errors` type that names it; what a caller must record or decide on the
way (print a line, journal an entry, move a state machine, check a route) it does in
its :class:`FlightHooks`. ``vantage fly`` flies :meth:`Flight.out_and_back` whole; the
mission service flies :meth:`Flight.out`, holds as its policy says, and ends with
:meth:`Flight.back` (which a ``land``/``return`` command or a low battery also starts).

Example
-------
::

    flight = Flight(link, speed=0.5, acceptance_radius=0.1)
    await flight.out_and_back(path_enu, poi_enu=poi, hold_seconds=5.0)
"""

from __future__ import annotations

import numpy as np

from .errors import Collision, CommandDenied, CommandTimeout, FlightAborted, LinkLost, NotReady

__all__ = ["Flight", "FlightHooks", "return_route", "RETURN_LABEL"]

#: The step a failed return names (and the label of its setpoint stream).
RETURN_LABEL = "return along the flown path"


def return_route(flown, here=None, *, acceptance_radius: float, home_enu=None) -> np.ndarray:
    """The way back along ``flown`` (map ENU points reached, in order), in reverse.

    A tethered vehicle must unwind its contact points the way it came: a straight line
    home could snag the tether. The first point back is skipped when the vehicle
    (``here``) is already within ``acceptance_radius`` metres of it (and it is not the
    only one); with ``home_enu`` the route ends above home, at the last point's height.

    Raises
    ------
    FlightAborted
        ``flown`` is empty: there is no way back to follow.
    """
    back = [tuple(float(v) for v in p) for p in reversed(list(flown))]
    if not back:
        raise FlightAborted("return", "no flown path to return along")
    if here is not None and len(back) > 1 and np.allclose(back[0], here, atol=acceptance_radius):
        back = back[1:]
    if home_enu is not None:
        back.append((float(home_enu[0]), float(home_enu[1]), back[-1][2]))
    return np.array(back, dtype=np.float64)


class FlightHooks:
    """What the caller records and decides during a :class:`Flight`. Every method does
    nothing (and lets the flight go on) unless overridden."""

    def taking_off(self, altitude: float) -> None:
        """Armed; the take-off to ``altitude`` metres above home is about to be sent."""

    def took_off(self, altitude: float) -> bool:
        """At altitude. Returns whether the flight may go on (e.g. the route checked again
        from where the vehicle is after the climb)."""
        return True

    def at_viewpoint(self, hold_seconds: float) -> None:
        """The path is flown; the hold of ``hold_seconds`` at the viewpoint begins."""

    def check_return(self, route: np.ndarray) -> str:
        """Why flying ``route`` (the way back) is unsafe ('' if it is not)."""
        return ""

    def return_refused(self, problem: str) -> bool:
        """The way back failed :meth:`check_return`. Returns True to land where the
        vehicle is instead, False to stop here (neither return nor land)."""
        return False

    def returning(self) -> None:
        """The way back is about to be flown."""

    def note(self, text: str) -> None:
        """A warning for the operator (e.g. the return fell back to the autopilot's)."""

    def returned(self, how: str) -> None:
        """Back: ``how`` is ``"path"`` (along the flown path) or ``"autopilot"`` (its RTL)."""

    def landing(self, returned: bool) -> None:
        """The landing is about to be commanded; ``returned``: after a return."""


class Flight:
    """One flight's sequence on ``link``, at ``speed`` m/s (also the acceleration limit,
    m/s^2) with waypoints reached within ``acceptance_radius`` metres.

    Parameters
    ----------
    link : vehicle.link.VehicleLink
        Connected.
    speed, acceptance_radius : float
        Passed to :meth:`VehicleLink.fly <vehicle.link.VehicleLink.fly>`.
    home_enu : sequence of float, optional
        Map ENU home (metres): the take-off altitude is the path's first height above it.
    hooks : FlightHooks, optional
    """

    def __init__(self, link, *, speed: float, acceptance_radius: float, home_enu=None,
                 hooks: FlightHooks | None = None, acceleration: float | None = None):
        self.link = link
        self.speed = float(speed)
        self.acceleration = self.speed if acceleration is None else float(acceleration)
        self.acceptance_radius = float(acceptance_radius)
        self.home_enu = None if home_enu is None else tuple(float(v) for v in home_enu)
        self.hooks = hooks or FlightHooks()

    # -- the steps ------------------------------------------------------------------
    def altitude_for(self, path) -> float:
        """Metres above home of the path's first point: the take-off altitude."""
        home_z = self.home_enu[2] if self.home_enu is not None else self.link.frame.home_enu[2]
        return float(path[0][2] - home_z)

    async def take_off(self, altitude: float, *, ready_timeout: float | None = None) -> bool:
        """(Wait until ready, with ``ready_timeout``,) arm and climb to ``altitude`` metres
        above home. Returns :meth:`FlightHooks.took_off`: whether the flight may go on.

        Raises
        ------
        NotReady, CommandDenied, CommandTimeout, LinkLost, FlightAborted
        """
        if ready_timeout is not None:
            await self.link.wait_ready(ready_timeout)
        await self.link.arm()
        self.hooks.taking_off(altitude)
        await self.link.takeoff(altitude)
        return self.hooks.took_off(altitude)

    async def take_off_if_needed(self, altitude: float, *, airborne: bool,
                                 ready_timeout: float | None = None) -> bool:
        """:meth:`take_off` unless ``airborne``. Returns whether the flight may go on."""
        if airborne:
            return True
        return await self.take_off(altitude, ready_timeout=ready_timeout)

    async def fly_path(self, path, poi_enu=None):
        """Fly ``path`` (``(n, 3)`` map ENU metres), the camera on ``poi_enu``; returns the
        link's :class:`~vehicle.link.FlightResult`.

        Raises
        ------
        NotReady, LinkLost, Collision, FlightAborted, CommandDenied, CommandTimeout, ValueError
        """
        return await self.link.fly(path, poi_enu=poi_enu, speed=self.speed,
                                   acceptance_radius=self.acceptance_radius, acceleration=self.speed)

    async def hold(self, seconds: float) -> None:
        """Hold position ``seconds`` (the vehicle's hold mode, watched)."""
        await self.link.hold(seconds)

    def return_route(self, flown, home_enu=None) -> np.ndarray:
        """:func:`return_route` from where the vehicle is now."""
        return return_route(flown, self.link.telemetry.position_enu, acceptance_radius=self.acceptance_radius,
                            home_enu=home_enu)

    async def fly_back(self, route) -> None:
        """Fly the way back ``route`` (no progress recorded: it is not the plan)."""
        await self.link.fly(np.asarray(route, dtype=np.float64), speed=self.speed,
                            acceptance_radius=self.acceptance_radius, acceleration=self.acceleration,
                            record=False, label=RETURN_LABEL)

    async def return_along(self, flown, home_enu=None, *, fallback: bool = False) -> str | None:
        """Return along ``flown`` (to above ``home_enu`` when given), the route checked
        first by :meth:`FlightHooks.check_return`.

        Returns
        -------
        str or None
            ``"path"``; ``"autopilot"`` when ``fallback`` and the offboard return could
            not be flown (no flown path, the vehicle left offboard, a refused command:
            the autopilot's own return instead); ``"refused"`` when the route failed its
            check and :meth:`FlightHooks.return_refused` said land where it is; None
            when it said stop.

        Raises
        ------
        Collision, LinkLost
            Always raised, never hidden by the fallback.
        FlightAborted, CommandDenied, CommandTimeout, NotReady
            Without ``fallback``.
        """
        try:
            route = self.return_route(flown, home_enu)
            problem = self.hooks.check_return(route)
            if problem:
                return "refused" if self.hooks.return_refused(problem) else None
            self.hooks.returning()
            await self.fly_back(route)
            return "path"
        except (Collision, LinkLost):
            raise
        except (FlightAborted, CommandDenied, CommandTimeout, NotReady) as e:
            if not fallback:
                raise
            self.hooks.note(f"return along path failed ({e}); autopilot return")
            await self.link.return_to_launch()
            return "autopilot"

    async def land(self) -> None:
        """Land where the vehicle is and wait until it is on the ground."""
        await self.link.land()

    # -- the sequences ------------------------------------------------------------------
    async def out(self, path, *, poi_enu=None, airborne: bool = False, ready_timeout: float | None = None) -> bool:
        """Take off (unless ``airborne``) to the path's altitude, then fly ``path``.
        Returns False when :meth:`FlightHooks.took_off` stopped the flight."""
        if not await self.take_off_if_needed(self.altitude_for(path), airborne=airborne,
                                             ready_timeout=ready_timeout):
            return False
        await self.fly_path(path, poi_enu)
        return True

    async def back(self, flown, home_enu=None, *, fallback: bool = False, land_only: bool = False) -> bool:
        """Return along ``flown`` (unless ``land_only`` or there is nothing flown and no
        ``fallback``), then land. Returns False when the return was refused and the
        hooks said stop (nothing landed)."""
        how = None
        if not land_only and (len(flown) or fallback):
            how = await self.return_along(flown, home_enu, fallback=fallback)
            if how is None:
                return False
            if how != "refused":
                self.hooks.returned(how)
        self.hooks.landing(how in ("path", "autopilot"))
        await self.land()
        return True

    async def out_and_back(self, path, *, poi_enu=None, hold_seconds: float = 0.0, home_enu=None,
                           fallback: bool = True) -> bool:
        """The whole flight from the ground: :meth:`out`, :meth:`hold` ``hold_seconds``
        at the viewpoint, :meth:`back` along the path the link flew. Returns False when
        a hook stopped it."""
        if not await self.out(path, poi_enu=poi_enu):
            return False
        self.hooks.at_viewpoint(hold_seconds)
        await self.hold(hold_seconds)
        return await self.back(self.link.flown_path, home_enu, fallback=fallback)
