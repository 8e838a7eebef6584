"""``vantage console``: the operator console (ui/) attached to a running service."""

from __future__ import annotations

__all__ = ["register"]


def register(sub) -> None:
    p = sub.add_parser("console", help="open the operator console on a running mission service",
                       description="Show the scene, the proposed plan and its risk, approve or reject "
                       "it, and watch and command the flight. Talks to the service over Zenoh only "
                       "(docs/console.md has the keys).")
    p.add_argument("--connect", "-c", metavar="ENDPOINT", action="append",
                   help="Zenoh endpoint of the service (its zenoh.listen), repeatable "
                   "(default tcp/127.0.0.1:7447)")
    p.add_argument("--vehicle-id", default="vehicle1",
                   help="vehicle id: the prefix is vantage/<id>/ (default vehicle1)")
    p.add_argument("--prefix", help="key prefix instead of vantage/<vehicle-id>/")
    p.add_argument("--mode", choices=("peer", "client"), default="peer",
                   help="Zenoh session mode: peer, or client of a router (default peer)")
    p.add_argument("--console-id", default=None, help="name of this console in commands (default console-<pid>)")
    p.add_argument("--lease-ms", type=int, default=3000, help="Zenoh transport lease, ms (default 3000)")
    p.set_defaults(func=_console)


def _console(args) -> int:
    import os
    import time

    from ui.app import ConsoleApp
    from ui.client import ZenohSource
    from ui.model import ConsoleModel

    prefix = args.prefix or f"vantage/{args.vehicle_id}/"
    console_id = args.console_id or f"console-{os.getpid()}"
    source = ZenohSource(prefix, args.connect or ["tcp/127.0.0.1:7447"], mode=args.mode, console_id=console_id,
                         lease_ms=args.lease_ms)
    app = ConsoleApp(ConsoleModel(clock=time.monotonic, console_id=console_id), sender=source.command, source=source)
    app.run()
    return 0
