"""``vantage console``: the operator console (ui/) attached to a running service."""

from __future__ import annotations

__all__ = ["register"]


def register(sub) -> None:
    p = sub.add_parser("console", help="open the operator console on a running mission service",
                       description="Show the scene, the proposed plan and its risk, approve or reject "
                       "it, and watch and command the flight. Talks to the service over Zenoh only "
                       "(docs/console.md has the keys).")
    p.add_argument("--config", metavar="FILE",
                   help="a client config (e.g. the vantage.toml of `vantage security init`): the service's "
                   "endpoint, the vehicle id and this console's credentials")
    p.add_argument("--connect", "-c", metavar="ENDPOINT", action="append",
                   help="Zenoh endpoint of the service (its zenoh.listen), repeatable "
                   "(default: the config's zenoh.connect, else tcp/127.0.0.1:7447)")
    p.add_argument("--vehicle-id", default=None,
                   help="vehicle id: the prefix is vantage/<id>/ (default: the config's, else vehicle1)")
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

    from .common import client_settings

    connect, prefix, security = client_settings(args)
    console_id = args.console_id or f"console-{os.getpid()}"
    source = ZenohSource(prefix, connect, mode=args.mode, console_id=console_id, lease_ms=args.lease_ms,
                         security=security)
    model = ConsoleModel(clock=time.monotonic, console_id=source.console_id, connected_as=source.connected_as)
    app = ConsoleApp(model, sender=source.command, source=source)
    app.run()
    return 0
