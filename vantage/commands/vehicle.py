"""``vantage sim`` (the simulated vehicle) and ``vantage fly`` (plan a scene and fly it)."""

from __future__ import annotations

import argparse
import asyncio
import math
import sys

from mission.scenes import load_scene
from planner import plan_scene
from vehicle.flight import FlightHooks

__all__ = ["register", "fly_scene"]


def register(sub) -> None:
    from vehicle.sim import add_sim_arguments

    s = sub.add_parser(
        "sim",
        help="run the simulated PX4-like tethered vehicle on a MAVLink URL",
        description="Run a simulated PX4-like tethered multicopter that speaks MAVLink 2 "
        "on URL, flying in SCENE: a ground station (MAVSDK, QGroundControl, `vantage fly`) "
        "sees a PX4 quadrotor. It reports a collision, lands and disarms when it enters a "
        "blocked cell, and stops at the tether's maximum length. Runs until interrupted.",
    )
    s.add_argument("scene", metavar="SCENE", help="scene file, or a bundled scene name (see `vantage scenes`)")
    add_sim_arguments(s)
    s.set_defaults(func=_sim)

    f = sub.add_parser(
        "fly",
        help="plan a scene and fly the plan on a vehicle",
        description="Plan SCENE, then fly the plan on the vehicle at URL: arm, take off to the "
        "plan's altitude, fly the path with the camera on the point of interest, hold at its "
        "end for --hold seconds, come back along the flown path, land. Prints progress; exits "
        "0 only when all of it happened and the vehicle reported no collision.",
    )
    f.add_argument("scene", metavar="SCENE", help="scene file, or a bundled scene name")
    f.add_argument("--url", required=True,
                   help="MAVSDK connection URL: udpin://127.0.0.1:14540 listens for a vehicle that "
                   "sends there (PX4 SITL, `vantage sim --url udpout://127.0.0.1:14540`)")
    f.add_argument("--hold", type=_non_negative, default=5.0, metavar="S",
                   help="seconds to hold at the end of the path (default 5)")
    f.add_argument("--algorithm", "-a", default="approx", help="planner (default: approx)")
    f.add_argument("--speed", type=_positive, default=0.5, metavar="M/S",
                   help="speed limit along the path, metres per second (default 0.5)")
    f.add_argument("--acceptance", type=_positive, metavar="M",
                   help="waypoint acceptance radius, metres (default: 0.3 cells, at most 0.1 m)")
    f.add_argument("--timeout", type=_positive, default=10.0, metavar="S",
                   help="seconds to wait for the vehicle to answer and to be ready (default 10)")
    f.add_argument("--home", type=_xyz, metavar="X,Y,Z",
                   help="map ENU position (metres) of the vehicle's home, the origin of its local "
                   "NED frame (default: the scene's start cell on the ground)")
    f.set_defaults(func=_fly)


def _positive(text: str) -> float:
    v = _number(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return v


def _non_negative(text: str) -> float:
    v = _number(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return v


def _number(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return v


def _xyz(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in metres, got {text!r}")
    return tuple(_number(p) for p in parts)


def _sim(args) -> int:
    from vehicle.sim import run_cli

    return run_cli(load_scene(args.scene), args)


def _fly(args) -> int:
    from vehicle.urls import check_url

    check_url(args.url)  # before planning: a typo should not cost a plan
    scene = load_scene(args.scene)
    plan = plan_scene(scene, algorithm=args.algorithm)
    print(f"plan: {len(plan.cells)} cells, utility {plan.utility:.4g} (reward {plan.reward:.4g}, "
          f"risk {plan.risk:.4g}), {plan.algorithm}", flush=True)
    return asyncio.run(fly_scene(scene, plan, args.url, hold=args.hold, speed=args.speed,
                                 acceptance=args.acceptance, timeout=args.timeout, home=args.home))


async def fly_scene(scene, plan, url: str, *, hold: float = 5.0, speed: float = 0.5, acceptance=None,
                    timeout: float = 10.0, home=None, out=print) -> int:
    """Fly ``plan`` of ``scene`` on the vehicle at ``url``: take off, fly the path, hold
    ``hold`` seconds, return along the flown path, land. Before arming, the whole route
    from the vehicle's measured position through every waypoint is checked against the
    scene (:func:`planner.route.route_problem`). Returns 0; raises a
    :class:`~vehicle.errors.VehicleError` for any failure (a refused route and a
    collision included)."""
    from planner.route import route_problem
    from vehicle.errors import Collision, VehicleError
    from vehicle.flight import Flight
    from vehicle.frames import scene_home_enu, scene_path_enu, scene_poi_enu
    from vehicle.link import LinkDown, LinkUp, Progress, StatusMessage, VehicleLink

    home = tuple(home) if home is not None else scene_home_enu(scene)
    path = scene_path_enu(plan.points, scene)
    radius = acceptance if acceptance is not None else min(0.1, 0.3 * scene.resolution)

    def show(event) -> None:
        if isinstance(event, Progress):
            x, y, z = event.position_enu
            out(f"waypoint {event.index}/{event.total} reached at ({x:.2f}, {y:.2f}, {z:.2f})", flush=True)
        elif isinstance(event, (LinkDown, LinkUp)):
            out(event.text, flush=True)
        elif isinstance(event, StatusMessage) and event.severity not in ("INFO", "DEBUG"):
            out(f"vehicle: {event.text}", flush=True)

    async with VehicleLink(home_enu=home, on_event=show) as link:
        await link.connect(url, timeout=timeout)
        out(f"connected to {url}", flush=True)
        await link.wait_ready(timeout)
        # before any setpoint: the whole route from where the vehicle says it is
        here = link.telemetry.position_enu
        problem = route_problem(scene, [here, *path], altitude=float(path[0][2]) if scene.ndim == 2 else None)
        if problem:
            raise VehicleError("route check", f"{problem}; not flown")
        flight = Flight(link, speed=speed, acceptance_radius=radius, home_enu=home, hooks=_Printed(out))
        try:
            await flight.out_and_back(path, poi_enu=scene_poi_enu(scene), hold_seconds=hold)
        except Exception:
            t = link.telemetry
            if link.link_alive and t.in_air and t.mode not in ("land", "return_to_launch"):
                print("vantage fly: flight failed; landing where the vehicle is", file=sys.stderr)
                try:
                    await link.land(wait=False)
                except Exception as e:  # the original failure is the one to report
                    print(f"vantage fly: landing failed too: {e}", file=sys.stderr)
            raise
        await link.disarm()
        if link.collisions_reported:
            raise Collision("fly", f"the vehicle reported: {'; '.join(link.collisions_reported)}")
        out("landed and disarmed; no collision", flush=True)
    return 0


class _Printed(FlightHooks):
    """The flight's steps as ``vantage fly`` prints them."""

    def __init__(self, out):
        self.out = out

    def took_off(self, altitude: float) -> bool:
        self.out(f"took off to {altitude:.2f} m", flush=True)
        return True

    def at_viewpoint(self, hold_seconds: float) -> None:
        self.out(f"path flown; holding {hold_seconds:g} s", flush=True)

    def note(self, text: str) -> None:
        self.out(f"vehicle: {text}", flush=True)

    def returned(self, how: str) -> None:
        self.out("returned along the flown path" if how == "path" else "returned with the autopilot's RTL",
                 flush=True)
