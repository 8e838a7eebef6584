"""The simulator's command line: ``vantage sim`` and ``python -m vehicle.sim`` (the
options, the run in the foreground) and the stdin loop that injects faults at run time."""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import sys
import threading
import time
from typing import TYPE_CHECKING

from ..errors import UrlError
from .faults import FAULTS, Fault, parse_fault
from .params import DEFAULT_PARAMS

if TYPE_CHECKING:  # loaded by the functions that build a vehicle: `--help` needs neither
    from planner.scene import Scene

    from .core import SimVehicle

__all__ = ["DEFAULT_SIM_URLS", "add_sim_arguments", "sim_urls", "sim_from_args", "run_cli", "main"]

#: Where ``vantage sim`` talks without ``--url``: PX4 SITL's two links, loopback only
#: (the offboard API, where MAVSDK and ``vantage fly`` listen; a ground station such
#: as QGroundControl).
DEFAULT_SIM_URLS = ("udpout://127.0.0.1:14540", "udpout://127.0.0.1:14550")


def _sysid(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a system id 1..255, got {text!r}") from None
    if not 1 <= v <= 255:
        raise argparse.ArgumentTypeError(f"expected a system id 1..255, got {text!r}")
    return v


def key_set(args: argparse.Namespace) -> bool:
    return bool(getattr(args, "signing_key", None))


def _floats(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if len(values) not in (2, 3) or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected X,Y or X,Y,Z in metres, got {text!r}")
    return values


def _fault_arg(text: str) -> Fault:
    try:
        return parse_fault(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _param_arg(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep or name not in DEFAULT_PARAMS:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE with NAME one of {', '.join(DEFAULT_PARAMS)}")
    try:
        return name, float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"parameter {name}: {value!r} is not a number") from None


def add_sim_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the simulator's options (everything but the scene) to a parser."""
    fault_help = "; ".join(f"{k}: {v}" for k, v in FAULTS.items())
    parser.add_argument(
        "--url",
        action="append",
        metavar="URL",
        help="MAVLink URL of the vehicle side, repeatable (one link each: telemetry to all, "
        "answers on the link the request came in on): udpout://HOST:PORT sends to a ground "
        "station listening there (MAVSDK udpin://HOST:PORT, like PX4 SITL); udpin://HOST:PORT "
        "listens (the ground station uses udpout://); tcpin:// and tcpout:// also work. "
        f"Default, as PX4 SITL: {' and '.join(DEFAULT_SIM_URLS)} (the offboard API, a ground station)",
    )
    parser.add_argument("--sysid", type=int, default=1, metavar="N", help="MAVLink system id (default 1)")
    parser.add_argument(
        "--gcs-sysid",
        type=_sysid,
        metavar="N",
        help="accept commands, setpoints, mission uploads and parameter changes only from MAVLink "
        "system N (MAVSDK and `vantage fly` are 245); others may still read telemetry, parameters "
        "and missions, and their commands are DENIED. A guard against a second ground station, "
        "not authentication. Default: everyone",
    )
    parser.add_argument(
        "--signing-key",
        metavar="PATH",
        help="MAVLink 2 signing: PATH holds the 32-byte key as 64 hex digits "
        "(`vantage vehicle keygen PATH`); every packet is signed and unsigned ones are dropped",
    )
    parser.add_argument(
        "--start",
        type=_floats,
        metavar="X,Y[,Z]",
        help="start (home) position in map ENU metres, on the ground; default: the scene's start cell",
    )
    parser.add_argument(
        "--speedup",
        type=float,
        default=1.0,
        metavar="K",
        help="simulated seconds per wall second (default 1); the ground station sees a vehicle K times as fast",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the random packet loss (default 0)")
    parser.add_argument("--tlog", metavar="PATH", help="write a pymavlink .tlog of both directions to PATH")
    parser.add_argument(
        "--fault",
        type=_fault_arg,
        action="append",
        default=[],
        metavar="NAME[=V][@T]",
        help=f"fault active from the start, or T wall seconds after it; repeatable. {fault_help}. "
        "At run time type 'fault NAME[=V]', 'clear NAME|all' or 'status' on stdin",
    )
    parser.add_argument(
        "--param",
        type=_param_arg,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="override a vehicle parameter (repeatable): "
        + ", ".join(f"{k} ({v:g})" for k, v in DEFAULT_PARAMS.items()),
    )
    parser.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="stop after S wall seconds (default: run until interrupted or stdin says 'quit')",
    )


def sim_urls(args: argparse.Namespace) -> list[str]:
    """The ``--url`` values given, else :data:`DEFAULT_SIM_URLS`."""
    return list(args.url or DEFAULT_SIM_URLS)


def sim_from_args(scene: Scene, args: argparse.Namespace, echo=None) -> SimVehicle:
    """Build a :class:`SimVehicle` from parsed :func:`add_sim_arguments` options."""
    from .core import SimVehicle

    key = None
    if getattr(args, "signing_key", None):
        from ..signing import load_key

        key = load_key(args.signing_key)
    try:
        return SimVehicle(
            scene,
            sim_urls(args),
            system_id=args.sysid,
            start=args.start,
            speedup=args.speedup,
            seed=args.seed,
            tlog=args.tlog,
            faults=args.fault,
            params=dict(args.param),
            echo=echo,
            gcs_sysid=args.gcs_sysid,
            signing_key=key,
        )
    except ValueError as e:
        raise UrlError("sim", str(e)) from None


def _stdin_lines(sim: SimVehicle):
    try:
        fd = sys.stdin.fileno()
    except (AttributeError, OSError, ValueError):
        return
    pending = b""
    while not sim.stopping:
        try:
            ready, _, _ = select.select([fd], [], [], 0.2)
            if not ready:
                continue
            chunk = os.read(fd, 4096)
        except OSError:
            return
        if not chunk:
            return
        pending += chunk
        while b"\n" in pending:
            line, pending = pending.split(b"\n", 1)
            yield line.decode(errors="replace")


def state_to_dict(sim: SimVehicle) -> dict:
    """The whole :class:`~vehicle.sim.core.SimState` of ``sim`` and its link counters, as
    JSON-ready data (the ``state`` command's answer; :class:`~vehicle.sim.process.SimProcess`
    reads it back)."""
    from dataclasses import asdict

    s = asdict(sim.state())
    port = sim._port
    s.update(home_enu=list(sim.home_enu), counters={"packets_received": port.packets_received,
                                                     "packets_unsigned": port.packets_unsigned,
                                                     "refused": sim.refused})
    return s


def _stdin_control(sim: SimVehicle, out) -> None:
    """Read run-time commands from stdin: ``fault SPEC``, ``clear NAME``, ``status``,
    ``quit``. Replies are one line each (``status`` answers JSON).

    Reads the file descriptor directly (not ``sys.stdin``) and polls the stop flag, so
    the thread never holds the interpreter's stdin lock at exit."""
    for line in _stdin_lines(sim):
        words = line.split()
        if not words:
            continue
        try:
            if words[0] == "fault" and len(words) == 2:
                sim.inject(words[1])
            elif words[0] == "clear" and len(words) == 2:
                sim.clear(words[1])
            elif words[0] == "status":
                s = sim.state()
                out(
                    json.dumps(
                        {
                            "time": round(s.time, 3),
                            "position_enu": [round(v, 3) for v in s.position_enu],
                            "mode": s.mode,
                            "armed": s.armed,
                            "in_air": s.in_air,
                            "cell": list(s.cell),
                            "battery": round(s.battery, 3),
                            "tether_length": s.tether_length,
                            "tether_contacts": s.tether_contacts,
                            "tether_at_limit": s.tether_at_limit,
                            "collisions": [{"time": round(c.time, 3), "cell": list(c.cell)} for c in s.collisions],
                            "faults": list(s.faults),
                        }
                    )
                )
            elif words[0] == "state" and len(words) <= 2:
                sim.sync()  # after the fault commands before it
                out("state " + json.dumps(dict(state_to_dict(sim), id=words[1] if len(words) == 2 else None)))
            elif words[0] == "quit":
                sim.stop()
                return
            else:
                out("error: commands are 'fault NAME[=V][@T]', 'clear NAME|all', 'status', 'state [ID]', 'quit'")
        except ValueError as e:
            out(f"error: {e}")


def run_cli(scene: Scene, args: argparse.Namespace) -> int:
    """Run the simulator in the foreground until interrupted, ``--duration`` or
    ``quit`` on stdin; print events on stdout. Returns the exit code."""
    import signal

    lock = threading.Lock()

    def out(text: str) -> None:  # from the vehicle's thread and the control thread: whole lines
        with lock:
            sys.stdout.write(text + "\n")
            sys.stdout.flush()

    sim = sim_from_args(scene, args, echo=lambda t: out(f"[{time.strftime('%H:%M:%S')}] {t}"))
    home = ", ".join(f"{v:.2f}" for v in sim.home_enu)
    banner = (
        f"simulated vehicle {sim.system_id} on {', '.join(sim.urls)}: home (map ENU) {home}, "
        f"cell {list(sim.cell)}, speed-up {sim.speedup:g}"
        + (f", commands only from system {sim.gcs_sysid}" if sim.gcs_sysid is not None else "")
        + (", MAVLink signing on" if key_set(args) else "")
    )

    def announce() -> None:  # once the port is open and the starting faults are in force
        if sim.wait_ready():
            out(banner)

    threading.Thread(target=announce, daemon=True).start()
    previous = (
        signal.signal(signal.SIGTERM, lambda *_: sim.stop())
        if threading.current_thread() is threading.main_thread()
        else None
    )
    threading.Thread(target=_stdin_control, args=(sim, out), daemon=True).start()
    try:
        sim.run(args.duration)
    except KeyboardInterrupt:
        sim.stop()
    except OSError as e:
        raise UrlError("sim", f"cannot open {', '.join(sim.urls)}: {e}") from None
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    s = sim.state()
    out(f"stopped after {s.time:.1f} simulated s; collisions: {len(s.collisions)}")
    return 0


def main(argv=None) -> int:
    """``python -m vehicle.sim SCENE.json --url URL ...`` (a scene file; the
    ``vantage sim`` command also takes bundled scene names)."""
    from planner.errors import VantageError
    from planner.scene import scene_from_dict

    description = sys.modules[__package__].__doc__.split("\n\n")[0]
    parser = argparse.ArgumentParser(prog="python -m vehicle.sim", description=description)
    parser.add_argument("scene", help="scene file (vantage.scene/1 JSON)")
    add_sim_arguments(parser)
    args = parser.parse_args(argv)
    try:
        with open(args.scene) as f:
            scene = scene_from_dict(json.load(f))
        return run_cli(scene, args)
    except (OSError, json.JSONDecodeError) as e:
        print(f"{parser.prog}: error: cannot read {args.scene}: {e}", file=sys.stderr)
        return 2
    except VantageError as e:
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return e.exit_code

