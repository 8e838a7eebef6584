"""What every client command (``console``, ``publish``, ``command``, ``ros``) shares: where
the service is and who this client is, from ``--config FILE`` (a client config such as the
``vantage.toml`` that ``vantage security init`` writes for each identity) and flags."""

from __future__ import annotations

from planner.errors import VantageError

__all__ = ["add_client_args", "client_settings", "UsageError", "check_output_path", "INTERRUPT", "point_option"]

#: A command that said itself what a Ctrl-C left behind sets ``INTERRUPT["said"]``, and the
#: command line then adds no second "interrupted" line.
INTERRUPT = {"said": False}


class UsageError(VantageError):
    """A command-line value is wrong (names the option and the value): exit 2."""

    exit_code = 2


def check_output_path(path, option: str) -> None:
    """Refuse, before any work, an output file that cannot be written: its folder missing
    or not writable, or the file itself a folder or read-only."""
    import os
    from pathlib import Path

    p = Path(path)
    folder = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise UsageError(f"{option} {path}: is a folder, not a file")
    if not folder.is_dir():
        raise UsageError(f"{option} {path}: no such folder {str(folder)!r}")
    if p.exists() and not os.access(p, os.W_OK):
        raise UsageError(f"{option} {path}: the file is not writable")
    if not p.exists() and not os.access(folder, os.W_OK | os.X_OK):
        raise UsageError(f"{option} {path}: the folder {str(folder)!r} is not writable")


def point_option(sizes=(2, 3)):
    """An argparse ``type`` for a point in map metres: ``X,Y`` (or ``X,Y,Z`` when 3 is one
    of ``sizes``), finite numbers; a bad value is argparse's one-line exit 2."""
    import argparse
    import math

    shape = " or ".join(",".join("XYZ"[:n]) for n in sizes)

    def parse(text: str) -> list[float]:
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            values = []
        if len(values) not in sizes or not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected {shape} finite metres, got {text!r}")
        return values

    return parse


DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def add_client_args(p) -> None:
    """``--config``, ``--connect``, ``--prefix``/``--vehicle-id`` and ``--timeout``."""
    p.add_argument("--config", metavar="FILE",
                   help="a client config (e.g. the vantage.toml of `vantage security init`): the service's "
                   "endpoint, the vehicle id and this client's credentials")
    p.add_argument("--connect", metavar="ENDPOINT", action="append",
                   help=f"the service's Zenoh endpoint, repeatable (default: the config's zenoh.connect, "
                   f"else {DEFAULT_CONNECT})")
    p.add_argument("--prefix", default=None, help="key prefix (default vantage/<vehicle id>/)")
    p.add_argument("--vehicle-id", default=None, help="vehicle id (default: the config's, else vehicle1)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the service")


def client_settings(args):
    """``(connect endpoints, prefix, SecurityConfig or None)`` from ``--config`` and the
    flags (a flag wins over the file)."""
    from mission.config import ServiceConfig, check_endpoint, check_key_chunk, load_config

    cfg = load_config(args.config) if getattr(args, "config", None) else ServiceConfig()
    if getattr(args, "vehicle_id", None) is not None:
        cfg.vehicle.id = check_key_chunk(args.vehicle_id, "--vehicle-id")
    connect = list(args.connect) if getattr(args, "connect", None) else list(cfg.zenoh.connect) or [DEFAULT_CONNECT]
    for endpoint in getattr(args, "connect", None) or ():
        check_endpoint(endpoint, "--connect")  # before any session: a typo is bad input (exit 2)
    if getattr(args, "prefix", None):
        for chunk in args.prefix.removesuffix("/").split("/"):
            check_key_chunk(chunk, f"--prefix {args.prefix!r}: a chunk")
    prefix = getattr(args, "prefix", None) or cfg.prefix
    prefix = prefix if prefix.endswith("/") else prefix + "/"
    security = cfg.security if cfg.security.enabled else None
    return connect, prefix, security
