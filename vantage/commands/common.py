"""What every client command (``console``, ``publish``, ``command``, ``ros``) shares: where
the service is and who this client is, from ``--config FILE`` (a client config such as the
``vantage.toml`` that ``vantage security init`` writes for each identity) and flags."""

from __future__ import annotations

__all__ = ["add_client_args", "client_settings"]

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def add_client_args(p, *, connect_flag: bool = True) -> None:
    """``--config``, ``--connect``, ``--prefix``/``--vehicle-id`` and ``--timeout``."""
    p.add_argument("--config", metavar="FILE",
                   help="a client config (e.g. the vantage.toml of `vantage security init`): the service's "
                   "endpoint, the vehicle id and this client's credentials")
    if connect_flag:
        p.add_argument("--connect", metavar="ENDPOINT", action="append",
                       help=f"the service's Zenoh endpoint, repeatable (default: the config's zenoh.connect, "
                       f"else {DEFAULT_CONNECT})")
    p.add_argument("--prefix", default=None, help="key prefix (default vantage/<vehicle id>/)")
    p.add_argument("--vehicle-id", default=None, help="vehicle id (default: the config's, else vehicle1)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the service")


def client_settings(args):
    """``(connect endpoints, prefix, SecurityConfig or None)`` from ``--config`` and the
    flags (a flag wins over the file)."""
    from mission.config import ServiceConfig, load_config

    cfg = load_config(args.config) if getattr(args, "config", None) else ServiceConfig()
    if getattr(args, "vehicle_id", None):
        cfg.vehicle.id = args.vehicle_id
    connect = list(args.connect) if getattr(args, "connect", None) else list(cfg.zenoh.connect) or [DEFAULT_CONNECT]
    if isinstance(connect, str):
        connect = [connect]
    prefix = getattr(args, "prefix", None) or cfg.prefix
    prefix = prefix if prefix.endswith("/") else prefix + "/"
    security = cfg.security if cfg.security.enabled else None
    return connect, prefix, security
