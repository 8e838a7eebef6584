"""``vantage sim`` (the simulated vehicle), ``vantage fly`` (plan a scene and fly it) and
``vantage vehicle hold|land|return|keygen`` (finish a flight by hand, straight over
MAVLink; ``vantage command`` asks the mission service instead)."""

from __future__ import annotations

import argparse
import math
import sys

from mission.scenes import load_scene

__all__ = ["register", "fly_scene", "finish_flight", "DEFAULT_FLY_URL"]

#: Where ``vantage fly`` and ``vantage vehicle`` listen without ``--url``: the offboard
#: API port of PX4 SITL (and of ``vantage sim``'s default), loopback only.
DEFAULT_FLY_URL = "udpin://127.0.0.1:14540"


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
    f.add_argument("--url", default=DEFAULT_FLY_URL,
                   help=f"MAVSDK connection URL (default {DEFAULT_FLY_URL}: listens for a vehicle that "
                   "sends there, as PX4 SITL and `vantage sim` do by default)")
    _signing_argument(f)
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

    v = sub.add_parser(
        "vehicle",
        help="finish a flight by hand: hold, land or return the vehicle over MAVLink",
        description="Command the vehicle at URL straight over MAVLink (MAVSDK, system 245), without "
        "the mission service (that is `vantage command`): hold, land or return. Each exits 0 once "
        "the vehicle acknowledged and reached the state (hold: in hold mode; land and return: on the "
        "ground and disarmed), else non-zero with one line on stderr. `keygen PATH` writes a MAVLink "
        "signing key.",
    )
    vsub = v.add_subparsers(dest="action", metavar="ACTION", parser_class=sub._parser_class)
    vsub.required = True
    helps = {
        "hold": "hold position where the vehicle is (exits once in hold mode)",
        "land": "land where the vehicle is (exits once on the ground and disarmed)",
        "return": "the autopilot's return to home and landing (exits once landed and disarmed)",
    }
    for action, text in helps.items():
        a = vsub.add_parser(action, help=text, description=text[0].upper() + text[1:] + ".")
        a.add_argument("--url", default=DEFAULT_FLY_URL,
                       help=f"MAVSDK connection URL of the vehicle (default {DEFAULT_FLY_URL})")
        a.add_argument("--timeout", type=_positive, default=10.0, metavar="S",
                       help="seconds to wait for the vehicle to answer (default 10)")
        a.add_argument("--wait", type=_positive, default=120.0, metavar="S",
                       help="seconds to wait for the vehicle to reach the state (default 120)")
        _signing_argument(a)
        a.set_defaults(func=_vehicle_action)
    k = vsub.add_parser("keygen", help="write a new MAVLink 2 signing key to PATH",
                        description="Write a new random 32-byte MAVLink 2 signing key to PATH (64 hex digits, "
                        "readable by its owner only; an existing file is kept). Give the same file to "
                        "`vantage sim --signing-key` and `vantage fly|vehicle --signing-key`.")
    k.add_argument("path", metavar="PATH")
    k.set_defaults(func=_keygen)


def _signing_argument(parser) -> None:
    parser.add_argument("--signing-key", metavar="PATH",
                        help="sign MAVLink 2 with the key in PATH (64 hex digits, `vantage vehicle keygen`) "
                        "and accept only packets signed with it")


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


def _key(args):
    if not getattr(args, "signing_key", None):
        return None
    from vehicle.signing import load_key

    return load_key(args.signing_key)


def _keygen(args) -> int:
    from vehicle.signing import write_key

    write_key(args.path)
    print(f"wrote a MAVLink signing key to {args.path}")
    return 0


def _vehicle_action(args) -> int:
    import asyncio

    from vehicle.urls import check_url

    check_url(args.url)
    return asyncio.run(finish_flight(args.action, args.url, timeout=args.timeout, wait=args.wait,
                                     signing_key=_key(args)))


def _where(t, frame: str = "m from home (ENU)") -> str:
    """Where telemetry ``t`` puts the vehicle; ``frame`` names the link's frame (a link
    made without ``home_enu`` reports ENU from home; `fly`'s, the map)."""
    if t.position_enu is None:
        return "position unknown"
    x, y, z = t.position_enu
    return f"at ({x:.2f}, {y:.2f}, {z:.2f}) {frame}"


async def finish_flight(action: str, url: str, *, timeout: float = 10.0, wait: float = 120.0,
                        signing_key: bytes | None = None, out=print) -> int:
    """``vantage vehicle hold|land|return``: command the vehicle at ``url`` and wait up to
    ``wait`` seconds until it is in hold (``hold``), or on the ground and disarmed
    (``land``, ``return``). Returns 0; raises a :class:`~vehicle.errors.VehicleError`
    when the vehicle refuses, does not answer or does not get there."""
    from vehicle.errors import CommandTimeout
    from vehicle.link import VehicleLink

    async with VehicleLink(signing_key=signing_key) as link:
        await link.connect(url, timeout=timeout)
        t = await link.wait_state(timeout)
        if action == "hold":
            await link.hold()  # acknowledged, then reported
            await link.wait_until("hold", lambda: link.telemetry.mode == "hold", min(wait, 10.0), "in hold mode")
            t = link.telemetry
            state = "in the air" if t.in_air else "on the ground"
            state = ("armed, " if t.armed else "disarmed, ") + state
            out(f"holding: {state}, {_where(t)}", flush=True)
            return 0
        if not t.in_air:
            if t.armed:
                await link.disarm()
            out(f"on the ground and disarmed, {_where(link.telemetry)}", flush=True)
            return 0
        if action == "land":
            await link.land(wait=True, timeout=wait)
        else:
            await link.return_to_launch()
            await link.wait_until("return", lambda: not link.telemetry.in_air, wait, "landed after the return")
        # PX4 disarms by itself a few seconds after touching down (COM_DISARM_LAND)
        try:
            await link.wait_until(action, lambda: not link.telemetry.armed, 8.0, "disarmed")
        except CommandTimeout:
            await link.disarm()
        out(f"{'landed' if action == 'land' else 'returned and landed'}; disarmed, {_where(link.telemetry)}",
            flush=True)
    return 0


def _fly(args) -> int:
    import asyncio

    from vehicle.urls import check_url

    check_url(args.url)  # before planning: a typo should not cost a plan
    key = _key(args)
    from planner import plan_scene

    scene = load_scene(args.scene)
    plan = plan_scene(scene, algorithm=args.algorithm)
    print(f"plan: {len(plan.cells)} cells, utility {plan.utility:.4g} (reward {plan.reward:.4g}, "
          f"risk {plan.risk:.4g}), {plan.algorithm}", flush=True)
    try:
        return asyncio.run(_interruptible(fly_scene(scene, plan, args.url, hold=args.hold, speed=args.speed,
                                                    acceptance=args.acceptance, timeout=args.timeout,
                                                    home=args.home, signing_key=key)))
    except asyncio.CancelledError:  # our Ctrl-C (below): the CLI's exit 130
        raise KeyboardInterrupt from None


async def _interruptible(coro):
    """Run ``coro`` with Ctrl-C cancelling it, and cancelling it again every 0.2 s until it
    ends: on Python 3.11 a cancellation that lands as an awaited call completes can be
    lost (asyncio.wait_for), and the flight would go on as if nothing was pressed."""
    import asyncio
    import signal

    loop = asyncio.get_running_loop()
    inner = asyncio.ensure_future(coro)

    from .common import INTERRUPT

    def cancel_until_done() -> None:
        if not inner.done() and not INTERRUPT.get("seen"):
            inner.cancel()
            loop.call_later(0.2, cancel_until_done)

    loop.add_signal_handler(signal.SIGINT, cancel_until_done)
    try:
        return await inner
    finally:
        loop.remove_signal_handler(signal.SIGINT)


async def _left_in(link, url: str) -> str:
    """After Ctrl-C: what state the vehicle is in, and how to finish the flight."""
    import asyncio

    if link.url is None or not link.connected:
        return "no vehicle was connected; nothing was commanded"
    # the interrupted flight froze its setpoint and commanded hold: let the mode settle
    deadline = asyncio.get_running_loop().time() + 2.0
    while link.telemetry.mode == "offboard" and asyncio.get_running_loop().time() < deadline:
        await asyncio.sleep(0.05)
    t = link.telemetry
    link_state = "" if link.link_alive else "the link is down; last known: "
    if not t.armed and not t.in_air:
        return f"{link_state}the vehicle is on the ground, disarmed (mode {t.mode}), {_where(t, 'map ENU')}"
    where = "in the air" if t.in_air else "on the ground"
    return (f"{link_state}the vehicle is left ARMED, {where}, in mode {t.mode}, {_where(t, 'map ENU')}; "
            f"land it with: vantage vehicle land --url {url}")


async def fly_scene(scene, plan, url: str, *, hold: float = 5.0, speed: float = 0.5, acceptance=None,
                    timeout: float = 10.0, home=None, signing_key: bytes | None = None, out=print) -> int:
    """Fly ``plan`` of ``scene`` on the vehicle at ``url``: take off, fly the path, hold
    ``hold`` seconds, return along the flown path, land. Before arming, the whole route
    from the vehicle's measured position through every waypoint is checked against the
    scene (:func:`planner.route.route_problem`). Returns 0; raises a
    :class:`~vehicle.errors.VehicleError` for any failure (a refused route and a
    collision included). On Ctrl-C it says on stderr what state the vehicle is left in and
    how to land it."""
    import asyncio

    from vehicle.frames import scene_home_enu, scene_path_enu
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

    async with VehicleLink(home_enu=home, on_event=show, signing_key=signing_key) as link:
        try:
            return await _fly_connected(link, scene, path, url, home=home, hold=hold, speed=speed,
                                        radius=radius, timeout=timeout, out=out)
        except asyncio.CancelledError:  # Ctrl-C: say what the vehicle is left doing
            from .common import INTERRUPT

            INTERRUPT["seen"] = True  # (_interruptible stops cancelling: let this be said)
            print(f"vantage fly: interrupted; {await _left_in(link, url)}", file=sys.stderr, flush=True)
            INTERRUPT["said"] = True
            raise


async def _fly_connected(link, scene, path, url, *, home, hold, speed, radius, timeout, out) -> int:
    from planner.route import route_problem
    from vehicle.errors import Collision, VehicleError
    from vehicle.flight import Flight
    from vehicle.frames import scene_poi_enu

    await link.connect(url, timeout=timeout)
    out(f"connected to {url}", flush=True)
    await link.wait_ready(timeout)
    # before any setpoint: the whole route from where the vehicle says it is
    here = link.telemetry.position_enu
    problem = route_problem(scene, [here, *path], altitude=float(path[0][2]) if scene.ndim == 2 else None)
    if problem:
        raise VehicleError("route check", f"{problem}; not flown")
    flight = Flight(link, speed=speed, acceptance_radius=radius, home_enu=home, hooks=_printed(out))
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


def _printed(out):
    """The flight's steps as ``vantage fly`` prints them (a :class:`~vehicle.flight.FlightHooks`;
    defined here so that importing this module loads no numpy)."""
    from vehicle.flight import FlightHooks

    class Printed(FlightHooks):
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

    return Printed(out)
